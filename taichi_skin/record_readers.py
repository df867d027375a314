"""Reading a run's record back from its output folder: timeseries.csv (a torn last line left
out and named, any other fault one RecordError line), summary.json, lattice.npz, snapshots."""
from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from .outdir import LATTICE_NPZ, SNAPSHOT_DIR, SUMMARY, TIMESERIES


class RecordError(ValueError):
    """A record file that cannot be read (one line: file, line, problem, what is allowed)."""


def _timeseries_rows(path: Path):
    """(header, [(line, fields)], torn line number or None) of timeseries.csv."""
    if not path.is_file():
        raise RecordError(f"{path}: missing; allowed: the {TIMESERIES} that a run writes")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise RecordError(f"{path}: byte 0x{e.object[e.start]:02x} is not UTF-8 text; "
                          f"allowed: the {TIMESERIES} that a run writes") from None
    lines = text.split("\n")
    if not text.strip():
        raise RecordError(f"{path}: empty (0 bytes or blank); allowed: a header line and "
                          "rows, as a run writes them")
    torn = len(lines) if lines[-1] != "" else None   # no newline at the end: cut mid-write
    body = lines[:-1]                                # the torn part is left out
    header = next(csv.reader([body[0]])) if body else None
    if header is None or "time_s" not in header:
        raise RecordError(f"{path}:1: header: {'cut before its end' if not body else 'no time_s'}"
                          "; allowed: the header line that a run writes")
    rows = []
    for n, line in enumerate(body[1:], start=2):
        fields = next(csv.reader([line])) if line else []
        if len(fields) != len(header):
            raise RecordError(f"{path}:{n}: row: {len(fields)} fields, header has "
                              f"{len(header)}; allowed: rows as a run writes them")
        rows.append((n, fields))
    return header, rows, torn


def _column(path: Path, col: str, rows, j: int) -> np.ndarray:
    """Column j as numbers (dr_iterations as integers), a bad value named with its line."""
    kind = int if col == "dr_iterations" else float
    out = np.empty(len(rows), dtype=np.int64 if kind is int else float)
    for i, (n, fields) in enumerate(rows):
        try:
            out[i] = kind(fields[j])
        except ValueError:
            raise RecordError(f"{path}:{n}: column '{col}': {fields[j]!r} is not a number; "
                              "allowed: numbers as a run writes them") from None
    return out


def read_timeseries(outdir) -> dict:
    """``timeseries.csv`` as ``{column: float array}`` plus ``"phase"``: list of str and
    ``"probe_names"``: list of str (in column order). A torn last line (a run killed or a disk
    full mid-write) is left out and named in ``"torn_line"``; any other fault is a RecordError.

    Parameters
    ----------
    outdir : str or Path
        The output folder.

    Returns
    -------
    dict
    """
    path = Path(outdir) / TIMESERIES
    header, rows, torn = _timeseries_rows(path)
    out: dict[str, Any] = {"torn_line": torn}
    for j, col in enumerate(header):
        vals = [r[j] for _, r in rows]
        if col == "phase":
            out[col] = vals
        else:
            out[col] = _column(path, col, rows, j)
    out["probe_names"] = [c[len("uz_"):-len("_mm")] for c in header
                          if c.startswith("uz_") and c.endswith("_mm")]
    return out


def read_summary(outdir) -> dict:
    """``summary.json`` as a dict.

    Parameters
    ----------
    outdir : str or Path
        The output folder.

    Returns
    -------
    dict
    """
    with open(Path(outdir) / SUMMARY, encoding="utf-8") as f:
        return json.load(f)


def read_lattice(outdir) -> dict:
    """``lattice.npz`` as a dict of arrays (str metadata as Python str / lists).

    Parameters
    ----------
    outdir : str or Path
        The output folder.

    Returns
    -------
    dict
    """
    with np.load(Path(outdir) / LATTICE_NPZ, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    for k in ("scene_name",):
        if k in out:
            out[k] = str(out[k])
    for k in ("layer_names", "probe_names"):
        if k in out:
            out[k] = [str(s) for s in out[k]]
    return out


def read_snapshots(outdir) -> list[dict]:
    """Every ``snapshots/*.npz``, sorted by time.

    Parameters
    ----------
    outdir : str or Path
        The output folder.

    Returns
    -------
    list of dict
        label, t_s, u_m, cauchy_Pa, file, stem of each.
    """
    sdir = Path(outdir) / SNAPSHOT_DIR
    snaps = []
    for p in sorted(sdir.glob("*.npz")) if sdir.is_dir() else []:
        with np.load(p, allow_pickle=False) as z:
            snaps.append({"label": str(z["label"]), "t_s": float(z["t_s"]), "u_m": z["u_m"],
                          "cauchy_Pa": z["cauchy_Pa"], "file": p.name, "stem": p.stem})
    snaps.sort(key=lambda s: s["t_s"])
    return snaps

"""cohort.csv: one line per row and measurement (docs/cohort.md, "Outputs").

Columns: row_id, subject, the group columns, measurement, status, message, tasks; per fitted
parameter its value (`HY.E_inf_MPa`) and standard error (`se_HY.E_inf_MPa`); the misfit of
the fitted model (else of the scene as given: compare) against that measurement, rmse_um,
noise_um, rmse_over_noise, e_rel, verdict, and the compare stage's compare_rmse_um and
compare_verdict when both ran; reduced_chi2; the diagnosis's diagnosis_code,
diagnosed_effect and effect_params (`NAME=value` pairs, units in the names); key, worker,
wall_s.
"""
from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path

from .manifest import Manifest
from .results import RowRecord


def parameter_names(records: list[RowRecord]) -> list[str]:
    """The fitted parameters of the cohort, in the order they first appear.

    Parameters
    ----------
    records : list of RowRecord
        The cohort's rows (those with a summary).

    Returns
    -------
    list of str
    """
    names: dict[str, None] = {}
    for r in records:
        if r.summary:
            names.update((e.name, None) for e in r.summary.estimates)
    return list(names)


def _g(x: float, digits: int = 6) -> str:
    return "" if x is None or (isinstance(x, float) and not math.isfinite(x)) else \
        f"{x:.{digits}g}"


def _lines(rec: RowRecord, groups, params) -> list[dict]:
    base = {"row_id": rec.row_id, "subject": rec.subject,
            **{g: rec.groups.get(g, "") for g in groups},
            "status": rec.status, "message": rec.message, "tasks": ";".join(rec.tasks),
            "key": rec.key, "worker": rec.worker, "wall_s": f"{rec.wall_s:.2f}"}
    s = rec.summary
    if s is None:
        return [{**base, "measurement": m} for m in rec.data or ("",)]
    est = {e.name: e for e in s.estimates}
    common = dict(base)
    for p in params:
        common[p] = _g(est[p].value, 8) if p in est else ""
        common[f"se_{p}"] = _g(est[p].std_error) if p in est else ""
    d = s.diagnosis
    common.update(reduced_chi2=_g(s.reduced_chi2),
                  diagnosis_code=d.code if d else "",
                  diagnosed_effect=(d.effect or "") if d else "",
                  effect_params=" ".join(f"{k}={v:.6g}" for k, v in d.effect_values.items())
                  if d else "")
    fits = {c.measurement: c for c in s.fit}
    comps = {c.measurement: c for c in s.compare}
    out = []
    for name in rec.data:
        c = fits.get(name) or comps.get(name)
        line = {**common, "measurement": name}
        if c is not None:
            line.update(rmse_um=_g(c.rmse_m * 1e6), noise_um=_g(c.noise_m * 1e6),
                        rmse_over_noise=_g(c.rmse_m / c.noise_m if c.noise_m else math.nan),
                        e_rel=_g(c.e_rel), verdict=c.verdict)
        if name in fits and name in comps:
            line.update(compare_rmse_um=_g(comps[name].rmse_m * 1e6),
                        compare_verdict=comps[name].verdict)
        out.append(line)
    return out


def columns(manifest: Manifest, params: list[str]) -> list[str]:
    """The header of cohort.csv.

    Parameters
    ----------
    manifest : Manifest
        Its group columns follow subject.
    params : list of str
        The fitted parameters, each with its se_ column.

    Returns
    -------
    list of str
    """
    return (["row_id", "subject", *manifest.group_columns, "measurement", "status", "message",
             "tasks"] + [c for p in params for c in (p, f"se_{p}")]
            + ["rmse_um", "noise_um", "rmse_over_noise", "e_rel", "verdict", "compare_rmse_um",
               "compare_verdict", "reduced_chi2", "diagnosis_code", "diagnosed_effect",
               "effect_params", "key", "worker", "wall_s"])


def write_table(path, manifest: Manifest, records: list[RowRecord]) -> Path:
    """Write cohort.csv (atomically: a temporary file renamed into place).

    Parameters
    ----------
    path : str or Path
    manifest : Manifest
        Its group columns head the table.
    records : list of RowRecord
        In manifest order.

    Returns
    -------
    Path
    """
    path = Path(path)
    params = parameter_names(records)
    cols = columns(manifest, params)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for rec in records:
        for line in _lines(rec, manifest.group_columns, params):
            w.writerow(line)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(buf.getvalue(), encoding="utf-8")
    os.replace(tmp, path)
    return path

"""The record of a run, written into ``outputs/<scene>/`` as it goes (probes, cycles, fields),
so that whatever was computed survives a crash or a kill, and the summary's numbers.

Nothing here runs a solve, imports taichi or draws a picture (``render/`` draws from these
files alone). The folder's lock and atomic writes are ``outdir.py``'s, the XDMF series
``xdmf.py``'s, reading the files back ``record_readers.py``'s.

Files written by :class:`Recorder` (see ``outputs/README.md`` for every column):

- ``timeseries.csv``   one row per time step, flushed at once
- ``lattice.npz``      the structured lattice (points, hexes, cell_layer_id, x_m, y_m, z_m, ...)
- ``lattice.vtu``      the same mesh for ParaView (with ``layer_id`` cell data)
- ``fields.xdmf``      meshio XDMF time series of the field snapshots (``fields.h5`` beside it
  when h5py is installed; otherwise the arrays are inline XML in ``fields.xdmf``); on the
  axisymmetric lattice the r-z section (quads; displacement (u_r, 0, u_z), stress in the
  (r, theta, z) frame), and ``fields_3d.xdmf`` the same fields revolved over the quarter
  0 <= theta <= 90 deg (x, y, z components), to lay beside the quarter's pictures
- ``snapshots/<label>.npz``  each snapshot again, compressed numpy (t_s, u_m, cauchy_Pa)
- ``summary.json``     written atomically by :meth:`Recorder.close`

Sign conventions (docs/physics.md section 7, paper Table 2):

- ``u_z`` is the signed vertical displacement (z up); the *deflection* is ``d = -u_z``,
  positive into the skin.
- ``szz`` in the CSV is the signed Cauchy stress sigma_zz (tension positive). The hysteresis
  cycles use the compressive-positive stress ``s = -sigma_zz``.
- The hysteresis area is the loop integral ``A = closed-integral of s dd``: positive for a creep
  cycle under compressive load, whose (d, s) path runs clockwise (load up, creep to the right
  at constant load, unload down, recover to the left at zero load). Unit Pa*m = J/m^2
  (numerically equal to kPa*mm).
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import re
import signal
import threading
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from . import jsonio
from .outdir import (LATTICE_NPZ, LATTICE_VTU, SNAPSHOT_DIR, SUMMARY, TIMESERIES, atomic_savez,
                     write_summary)
from .record_readers import read_summary
from .xdmf import FieldSeries, cell_layer_ids, have_h5py, lattice_to_meshio

__all__ = [
    "hysteresis_area",
    "cycle_gap",
    "Recorder",
    "summarize_rows",
    "DEFAULT_PROBE_NAMES",
    "RecordWriteError",
]

DEFAULT_PROBE_NAMES = ["top_SC", "mid_SC", "SC_VE", "VE_DE", "mid_DE", "DE_HY", "mid_HY"]
DEFAULT_PROBE_DEPTH_MM = [0.0, 0.005, 0.01, 0.11, 0.61, 1.11, 6.11]


class RecordWriteError(OSError):
    """A write of the record that failed during the run (a full disk, an I/O error)."""


# --------------------------------------------------------------------------- cycles

def hysteresis_area(u_m: Sequence[float], s_Pa: Sequence[float]) -> float:
    """Loop integral of the stress over the deflection, ``A = closed-integral of s du`` [Pa*m].

    Trapezoidal rule over consecutive points, the loop closed by the segment from the last
    point back to the first. A creep cycle (deflection lagging the load, clockwise in the (u, s)
    plane) gives a positive area; an elastic (in-phase) path gives zero. For ``u = A sin(wt)``,
    ``s = B sin(wt + lag)`` over one period the value is ``pi A B sin(lag)``.

    Parameters
    ----------
    u_m : sequence of float
        Deflection positive into the skin (``-u_z``), m, one value per recorded time.
    s_Pa : sequence of float
        Compressive-positive stress (``-sigma_zz``), Pa, as many.

    Returns
    -------
    float
        The area (Pa*m = J/m^2); 0 with fewer than 2 finite points.
    """
    u = np.asarray(u_m, dtype=float).ravel()
    s = np.asarray(s_Pa, dtype=float).ravel()
    if u.shape != s.shape:
        raise ValueError(f"hysteresis_area: u has {u.size} points, s has {s.size}")
    ok = np.isfinite(u) & np.isfinite(s)
    u, s = u[ok], s[ok]
    if u.size < 2:
        return 0.0
    du = np.roll(u, -1) - u                  # includes the closing segment last -> first
    s_mid = 0.5 * (np.roll(s, -1) + s)
    return float(np.sum(s_mid * du))


def cycle_gap(u_m: Sequence[float]) -> float:
    """Does the cycle close? ``|u_end - u_start| / max |u|`` (0 = closed; 0 for an all-zero u).

    Parameters
    ----------
    u_m : sequence of float
        The deflection, one value per recorded time.

    Returns
    -------
    float
        The gap (nan without a finite value).
    """
    u = np.asarray(u_m, dtype=float).ravel()
    u = u[np.isfinite(u)]
    if u.size == 0:
        return float("nan")
    umax = float(np.max(np.abs(u)))
    if umax == 0.0:
        return 0.0
    return float(abs(u[-1] - u[0]) / umax)


# --------------------------------------------------------------------------- helpers

def _safe_label(label: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_.+-]+", "_", str(label)).strip("._")
    return s or "snapshot"


def _fmt(x: float) -> str:
    x = float(x)
    if not math.isfinite(x):
        return "nan"
    return format(x, ".12g")


def _scene_meta(scene: Any) -> dict:
    """What records and render need from a scene, read duck-typed with defaults."""
    name = str(getattr(scene, "name", "scene"))
    probes = getattr(scene, "probes", None)
    names = list(getattr(probes, "names", None) or DEFAULT_PROBE_NAMES)
    depth = getattr(probes, "depth_mm", None)
    if depth is None or len(depth) != len(names):
        depth = DEFAULT_PROBE_DEPTH_MM if len(names) == len(DEFAULT_PROBE_DEPTH_MM) \
            else [float("nan")] * len(names)
    layers = [{"name": str(getattr(l, "name", f"layer{i}")),
               "thickness_mm": float(getattr(l, "thickness_mm", float("nan")))}
              for i, l in enumerate(getattr(scene, "layers", None) or [])]
    sch = getattr(scene, "schedule", None)
    schedule = {k: float(getattr(sch, k)) for k in ("ramp_s", "dwell_s", "return_s")
                if sch is not None and getattr(sch, k, None) is not None}
    return {"scene": name, "probe_names": [str(n) for n in names],
            "probe_depth_mm": [float(d) for d in depth], "layers": layers,
            "schedule": schedule}


# --------------------------------------------------------------------------- Recorder

class Recorder:
    """Writes the record of one run into ``outdir`` as it goes.

    ``Recorder(outdir, scene, lattice, formats=("csv", "json", "xdmf", "png"))`` creates
    ``outdir`` and writes ``lattice.npz`` / ``lattice.vtu``. Then ``step(...)`` once per time step,
    ``snapshot(...)`` for field states, ``close(extra)`` at the end. As a context manager an
    exception inside the block closes the record with ``status = "failed: <message>"`` and
    re-raises. Formats: ``csv`` timeseries.csv, ``json`` summary.json, ``xdmf`` fields.xdmf;
    ``png`` is for the caller (``render.render_outputs(outdir)``; records draws nothing).
    lattice.npz and snapshots/*.npz are always written: render reads them.
    """

    write_error: str | None = None     # why summary.json could not be written, if it could not

    def __init__(self, outdir, scene, lattice, formats: Iterable[str] = ("csv", "json", "xdmf", "png"),
                 xdmf_data_format: str | None = None):
        self.outdir = Path(outdir)
        self.outdir.mkdir(parents=True, exist_ok=True)
        self.formats = tuple(formats)
        self.scene = scene
        self.lattice = lattice
        self.meta = _scene_meta(scene)
        self.probe_names = self.meta["probe_names"]
        self.n_probes = len(self.probe_names)
        self._rows: list[tuple] = []           # (t, phase, p0, uz[7], szz[7], iters, res)
        self._snapshots: list[dict] = []
        self._fields: FieldSeries | None = None
        self._closed = False
        self._csv_file = None
        self._csv = None
        # XDMF heavy data: "HDF" (fields.h5, needs h5py) when h5py is importable, else "XML"
        # (arrays inline in fields.xdmf; fine for coarse and standard lattices)
        self.xdmf_format = xdmf_data_format or ("HDF" if have_h5py() else "XML")
        if self.xdmf_format not in ("HDF", "XML"):
            raise ValueError(f"Recorder: xdmf_data_format {self.xdmf_format!r}; allowed: HDF, XML")
        if "csv" in self.formats:
            self._open_csv()
        self.save_lattice(lattice)

    # -- context manager
    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if not self._closed:
            if exc_type is None:
                self.close()
            else:
                msg = f"{exc_type.__name__}: {exc}" if str(exc) else exc_type.__name__
                self.close(status=f"failed: {msg}")
        return False

    # -- header / csv
    def header(self) -> list[str]:
        cols = ["time_s", "phase", "peak_pressure_Pa"]
        for n in self.probe_names:
            cols += [f"uz_{n}_mm", f"deflection_{n}_mm", f"szz_{n}_Pa"]
        return cols + ["dr_iterations", "relative_residual"]

    def _open_csv(self):
        path = self.outdir / TIMESERIES
        self._csv_file = open(path, "w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._csv_file)
        self._csv.writerow(self.header())
        self._csv_file.flush()

    # -- lattice
    def save_lattice(self, lattice) -> None:
        """``lattice.npz`` (points, hexes, cell_layer_id, x_m, y_m, z_m + scene metadata) and
        ``lattice.vtu`` (meshio)."""
        points = np.asarray(lattice.points, dtype=float)
        hexes = np.asarray(lattice.hexes, dtype=np.int64)
        layer = cell_layer_ids(lattice)
        m = self.meta
        atomic_savez(
            self.outdir / LATTICE_NPZ,
            points=points, hexes=hexes, cell_layer_id=layer,
            x_m=np.asarray(lattice.x_m, dtype=float), y_m=np.asarray(lattice.y_m, dtype=float),
            z_m=np.asarray(lattice.z_m, dtype=float),
            geometry=np.array(getattr(lattice, "geometry", "quarter")),
            scene_name=np.array(m["scene"]),
            layer_names=np.array([l["name"] for l in m["layers"]], dtype=str),
            layer_thickness_mm=np.array([l["thickness_mm"] for l in m["layers"]], dtype=float),
            probe_names=np.array(m["probe_names"], dtype=str),
            probe_depth_mm=np.array(m["probe_depth_mm"], dtype=float),
        )
        lattice_to_meshio(lattice).write(self.outdir / LATTICE_VTU)

    # -- rows
    def step(self, t_s, phase, p0_Pa, probe_uz_m, probe_szz_Pa, iterations, residual) -> None:
        """Append one time step (probe u_z in m, probe sigma_zz in Pa, signed) and flush."""
        uz = np.asarray(probe_uz_m, dtype=float).ravel()
        szz = np.asarray(probe_szz_Pa, dtype=float).ravel()
        if uz.size != self.n_probes or szz.size != self.n_probes:
            raise ValueError(f"Recorder.step: expected {self.n_probes} probe values, got "
                             f"u_z {uz.size}, sigma_zz {szz.size}")
        row = (float(t_s), str(phase), float(p0_Pa), uz.copy(), szz.copy(),
               int(iterations), float(residual))
        out = None
        if self._csv is not None:
            out = [_fmt(t_s), str(phase), _fmt(p0_Pa)]
            for a, b in zip(uz, szz):
                out += [_fmt(a * 1e3), _fmt(-a * 1e3), _fmt(b)]
            out += [str(int(iterations)), _fmt(residual)]
        with _whole_row():          # summary.json and timeseries.csv then hold the same rows
            self._rows.append(row)
            if out is not None:
                self._csv.writerow(out)
                self._csv_file.flush()

    # -- fields
    def snapshot(self, t_s, label, u_m, cauchy_Pa) -> Path:
        """One field state: u (n_nodes, 3) m, Cauchy (n_cells, 6: xx,yy,zz,yz,xz,xy) Pa.

        Appended to ``fields.xdmf`` (point data ``displacement_m``; cell data ``cauchy_Pa`` as a
        full 3x3 tensor of 9 components, ``sigma_zz_Pa``, ``mean_stress_Pa``, ``layer_id``) and
        saved as ``snapshots/<label>.npz``. Returns the npz path."""
        u = np.asarray(u_m, dtype=float).reshape(-1, 3)
        c6 = np.asarray(cauchy_Pa, dtype=float).reshape(-1, 6)
        n_nodes = len(np.asarray(self.lattice.points))
        n_cells = len(np.asarray(self.lattice.hexes))
        if u.shape[0] != n_nodes or c6.shape[0] != n_cells:
            raise ValueError(f"Recorder.snapshot: u has {u.shape[0]} rows for {n_nodes} nodes, "
                             f"cauchy {c6.shape[0]} rows for {n_cells} cells")
        mean = c6[:, :3].mean(axis=1)
        sdir = self.outdir / SNAPSHOT_DIR
        sdir.mkdir(exist_ok=True)
        stem = _safe_label(label)
        used = {s["file"] for s in self._snapshots}
        path, n = sdir / f"{stem}.npz", 1
        while str(path.relative_to(self.outdir)) in used:
            n += 1
            path = sdir / f"{stem}_{n}.npz"
        atomic_savez(path, t_s=np.float64(t_s), label=np.array(str(label)), u_m=u, cauchy_Pa=c6)
        self._snapshots.append({"label": str(label), "t_s": float(t_s),
                                "file": str(path.relative_to(self.outdir))})
        if "xdmf" in self.formats:
            if self._fields is None:
                self._fields = FieldSeries(self.outdir, self.lattice, self.xdmf_format)
            self._fields.write(float(t_s), u, c6, mean)
        return path

    # -- summary
    def summary(self) -> dict:
        """The numbers of the record so far (what ``close`` writes, less status and extra)."""
        return summarize_rows(self._rows, self.meta, self._snapshots)

    def close(self, extra: dict | None = None, status: str = "ok") -> dict:
        """Close the CSV and the XDMF series, write ``summary.json`` atomically; return it.
        Keys of ``extra`` (wall time, lattice size, versions...) are added at top level and win."""
        if self._closed:
            return read_summary(self.outdir) if (self.outdir / SUMMARY).exists() else {}
        self._closed = True
        errors = []
        try:
            if self._csv_file is not None:
                self._csv_file.close()
        except Exception as e:  # pragma: no cover
            errors.append(f"csv: {e}")
        if self._fields is not None:
            errors += self._fields.close()
            self._fields = None
        try:
            summ = self.summary()
        except Exception as e:  # pragma: no cover
            summ = {"scene": self.meta["scene"], "summary_error": str(e)}
        summ["status"] = str(status)
        if errors:
            summ["close_errors"] = errors
        summ["xdmf_data_format"] = self.xdmf_format if "xdmf" in self.formats else None
        for k, v in (extra or {}).items():
            summ[str(k)] = v
        summ = jsonio.clean(summ)
        if "json" in self.formats:
            self.write_error = write_summary(
                self.outdir / SUMMARY, json.dumps(summ, indent=2, allow_nan=False) + "\n")
        return summ


def summarize_rows(rows, meta: dict, snapshots: list | None = None) -> dict:
    """Summary numbers from recorded rows ``(t, phase, p0, uz[n], szz[n], iters, residual)``.

    Parameters
    ----------
    rows : list of tuple
        The Recorder's rows.
    meta : dict
        The scene's names: scene, probe_names, probe_depth_mm, layers, schedule.
    snapshots : list of dict, optional
        The snapshots written (label, t_s, file).

    Returns
    -------
    dict
        What summary.json holds: maximum deflection, end of dwell and return, hysteresis areas
        and gaps per probe, DR iterations per phase.
    """
    names = meta["probe_names"]
    depth = meta["probe_depth_mm"]
    out: dict[str, Any] = {
        "scene": meta["scene"],
        "units": {"deflection": "mm (positive into the skin)", "time": "s",
                  "hysteresis_area": "Pa*m = J/m2 (= kPa*mm), loop integral of -sigma_zz d(-u_z)",
                  "stress": "Pa"},
        "probes": {"names": names, "depth_mm": depth},
        "layers": meta["layers"],
        "schedule": meta["schedule"],
        "n_steps": len(rows),
        "snapshots": list(snapshots or []),
    }
    if not rows:
        return out
    t = np.array([r[0] for r in rows])
    phases = [r[1] for r in rows]
    p0 = np.array([r[2] for r in rows])
    uz = np.array([r[3] for r in rows])            # (n_rows, n_probes) m
    szz = np.array([r[4] for r in rows])
    iters = np.array([r[5] for r in rows], dtype=float)
    res = np.array([r[6] for r in rows])
    d = -uz                                          # deflection, m, into the skin
    d_safe = np.where(np.isfinite(d), d, -np.inf)
    dep = np.asarray(depth, dtype=float)
    top = int(np.nanargmin(dep)) if np.isfinite(dep).any() else 0
    imax = int(np.argmax(d_safe[:, top]))
    out["top_probe"] = names[top]
    out["max_deflection_mm"] = float(d[imax, top] * 1e3)
    out["max_deflection_time_s"] = float(t[imax])
    out["max_deflection_phase"] = phases[imax]
    out["peak_pressure_Pa"] = float(np.nanmax(p0))
    dw = [i for i, ph in enumerate(phases) if ph == "dwell"]
    if dw:
        i = dw[-1]
        out["end_of_dwell"] = {"time_s": float(t[i]), "deflection_mm": float(d[i, top] * 1e3),
                               "deflection_mm_per_probe": dict(zip(names, (d[i] * 1e3).tolist()))}
    else:
        out["end_of_dwell"] = None
    out["end_of_return"] = {"time_s": float(t[-1]), "phase": phases[-1],
                            "deflection_mm": float(d[-1, top] * 1e3),
                            "deflection_mm_per_probe": dict(zip(names, (d[-1] * 1e3).tolist()))}
    areas = [hysteresis_area(d[:, k], -szz[:, k]) for k in range(len(names))]
    gaps = [cycle_gap(d[:, k]) for k in range(len(names))]
    out["hysteresis_area_Pa_m"] = dict(zip(names, areas))
    a_top = areas[top]
    out["hysteresis_area_rel_top"] = dict(zip(
        names, [a / a_top if a_top not in (0.0,) and math.isfinite(a_top) else None for a in areas]))
    out["cycle_gap"] = dict(zip(names, gaps))
    stats = {}
    for ph in dict.fromkeys(phases):                 # order of appearance
        m = np.array([p == ph for p in phases])
        stats[ph] = {"steps": int(m.sum()), "mean_iterations": float(iters[m].mean()),
                     "max_iterations": int(iters[m].max()), "total_iterations": int(iters[m].sum()),
                     "max_relative_residual": float(np.nanmax(res[m])) if np.isfinite(res[m]).any() else None,
                     "t_start_s": float(t[m][0]), "t_end_s": float(t[m][-1])}
    out["dr_iterations"] = stats
    out["dr_iterations_total"] = int(iters.sum())
    return out


@contextlib.contextmanager
def _whole_row():
    """A Ctrl-C that lands while one row is written waits until the row is whole."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    old = signal.signal(signal.SIGINT, lambda *a: caught.append(a))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
        if caught and callable(old):
            old(*caught[0])             # Python's own handler raises KeyboardInterrupt

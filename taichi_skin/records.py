"""Records of a run: what lands in ``outputs/<scene>/`` and how it is read back.

One concept: the *record* of a creep test (probes, cycles, fields), written as the run goes so
that whatever was computed survives a crash or a kill. Nothing here runs a solve, imports taichi
or draws a picture (``render.py`` draws from these files alone).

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
import os
import re
import signal
import socket
import threading
import time
import warnings
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from . import jsonio

__all__ = [
    "hysteresis_area",
    "cycle_gap",
    "Recorder",
    "read_timeseries",
    "read_summary",
    "read_lattice",
    "read_snapshots",
    "lattice_to_meshio",
    "voigt_to_tensor9",
    "cell_layer_ids",
    "summarize_rows",
    "DEFAULT_PROBE_NAMES",
    "RecordError",
    "OutputError",
    "OutputLocked",
    "RecordWriteError",
    "claim_outdir",
    "release_outdir",
    "reserve_summary",
]

DEFAULT_PROBE_NAMES = ["top_SC", "mid_SC", "SC_VE", "VE_DE", "mid_DE", "DE_HY", "mid_HY"]
DEFAULT_PROBE_DEPTH_MM = [0.0, 0.005, 0.01, 0.11, 0.61, 1.11, 6.11]

TIMESERIES = "timeseries.csv"
SUMMARY = "summary.json"
FIELDS_3D = "fields_3d.xdmf"
FIELDS = "fields.xdmf"
LATTICE_NPZ = "lattice.npz"
LATTICE_VTU = "lattice.vtu"
SNAPSHOT_DIR = "snapshots"


# --------------------------------------------------------------------------- cycles

def hysteresis_area(u_m: Sequence[float], s_Pa: Sequence[float]) -> float:
    """Loop integral of the stress over the deflection, ``A = closed-integral of s du`` [Pa*m].

    ``u_m``: deflection positive into the skin (``-u_z``) in metres; ``s_Pa``: compressive-
    positive stress (``-sigma_zz``) in pascals, one value per recorded time. Trapezoidal rule
    over consecutive points, the loop closed by the segment from the last point back to the
    first. A creep cycle (deflection lagging the load, clockwise in the (u, s) plane) gives a
    positive area; an elastic (in-phase) path gives zero. For ``u = A sin(wt)``,
    ``s = B sin(wt + lag)`` over one period the value is ``pi A B sin(lag)``.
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
    """Does the cycle close? ``|u_end - u_start| / max |u|`` (0 = closed; 0 for an all-zero u)."""
    u = np.asarray(u_m, dtype=float).ravel()
    u = u[np.isfinite(u)]
    if u.size == 0:
        return float("nan")
    umax = float(np.max(np.abs(u)))
    if umax == 0.0:
        return 0.0
    return float(abs(u[-1] - u[0]) / umax)


# --------------------------------------------------------------------------- helpers

def voigt_to_tensor9(cauchy6: np.ndarray) -> np.ndarray:
    """(n, 6) in the order xx, yy, zz, yz, xz, xy -> (n, 9) row-major full symmetric tensor."""
    c = np.asarray(cauchy6, dtype=float)
    xx, yy, zz, yz, xz, xy = (c[:, i] for i in range(6))
    return np.stack([xx, xy, xz, xy, yy, yz, xz, yz, zz], axis=1)

    return str(obj)


def _tmp_path(path: Path) -> Path:
    """A temporary name beside ``path`` (same file system, so os.replace is atomic); opened with
    the ordinary umask, unlike tempfile.mkstemp's 0600."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def _atomic_write_text(path: Path, text: str) -> None:
    path = Path(path)
    tmp = _tmp_path(path)
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _atomic_savez(path: Path, **arrays: Any) -> None:
    path = Path(path)
    tmp = _tmp_path(path)
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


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


def cell_layer_ids(lattice: Any) -> np.ndarray:
    """(n_cells,) layer index of each cell (0 = top layer): ``lattice.cell_layer_id``, or, for a
    lattice that only has ``cell_layer`` per cell row k, that table read at each cell's k (the
    lowest node of a VTK hexahedron is its node 0; node id ``(i*(ny+1)+j)*(nz+1)+k``)."""
    ids = getattr(lattice, "cell_layer_id", None)
    if ids is not None:
        return np.asarray(ids, dtype=np.int32)
    rows = getattr(lattice, "cell_layer", None)
    hexes = np.asarray(lattice.hexes, dtype=np.int64)
    if rows is None:
        return np.zeros(len(hexes), dtype=np.int32)
    nz = len(np.asarray(lattice.z_m)) - 1
    return np.asarray(rows, dtype=np.int32)[hexes[:, 0] % (nz + 1)]


def _cell_type(lattice: Any) -> str:
    return getattr(lattice, "cell_type", "hexahedron")


def lattice_to_meshio(lattice: Any):
    """The lattice as a ``meshio.Mesh`` of its cells (hexahedra, or the ring lattice's r-z
    quads), with ``layer_id`` cell data."""
    import meshio

    points = np.asarray(lattice.points, dtype=float)
    hexes = np.asarray(lattice.hexes, dtype=np.int64)
    layer = cell_layer_ids(lattice)
    return meshio.Mesh(points, [(_cell_type(lattice), hexes)], cell_data={"layer_id": [layer]})


REVOLVE_SEGMENTS = 12                      # hexahedra over the quarter turn of fields_3d.xdmf


def revolved_mesh(lattice: Any, segments: int = REVOLVE_SEGMENTS):
    """The ring lattice revolved over 0 <= theta <= pi/2: points (n_theta * n_nodes, 3) and
    hexahedra (segments * n_cells, 8); the axis nodes repeat (degenerate, wedge-like cells)."""
    pts = np.asarray(lattice.points, dtype=float)
    quads = np.asarray(lattice.hexes, dtype=np.int64)
    th = np.linspace(0.0, 0.5 * np.pi, segments + 1)
    n = len(pts)
    P = np.concatenate([np.stack([pts[:, 0] * np.cos(t), pts[:, 0] * np.sin(t), pts[:, 2]], 1)
                        for t in th])
    # VTK hexahedron: bottom face (z low) counter-clockwise, then the top face
    a, b, c, d = (quads[:, i] for i in range(4))       # (r,z) (r+,z) (r+,z+) (r,z+)
    hexes = [np.stack([a + s * n, b + s * n, b + (s + 1) * n, a + (s + 1) * n,
                       d + s * n, c + s * n, c + (s + 1) * n, d + (s + 1) * n], 1)
             for s in range(segments)]
    return P, np.concatenate(hexes), th


def revolve_fields(lattice: Any, u: np.ndarray, c6: np.ndarray, th: np.ndarray):
    """Nodal displacement (u_r, 0, u_z) and cell Cauchy stress in (r, theta, z) (Voigt rr,
    tt, zz, tz, rz, rt) on the revolved mesh: x-y components at each theta (cells at their
    mid-angle)."""
    ux = np.concatenate([np.stack([u[:, 0] * np.cos(t), u[:, 0] * np.sin(t), u[:, 2]], 1)
                         for t in th])
    out = []
    for t in 0.5 * (th[1:] + th[:-1]):
        c, s = np.cos(t), np.sin(t)
        rr, tt, zz, rz = c6[:, 0], c6[:, 1], c6[:, 2], c6[:, 4]
        out.append(np.stack([c * c * rr + s * s * tt, s * s * rr + c * c * tt, zz,
                             s * rz, c * rz, c * s * (rr - tt)], 1))
    return ux, np.concatenate(out)


def _series_writer_class():
    """meshio's XDMF TimeSeriesWriter, with its .h5 beside the .xdmf (meshio puts it in the
    current directory) and a ``flush()`` that rewrites the XML so the file is readable at any
    time, not only after ``__exit__``."""
    import meshio
    from meshio.xdmf import time_series as _ts

    write_xml = _ts.write_xml          # the serializer meshio itself uses at __exit__

    class _SeriesWriter(meshio.xdmf.TimeSeriesWriter):
        def __enter__(self):
            if self.data_format == "HDF":
                import h5py

                self.h5_filename = str(self.filename.with_suffix(".h5"))
                self.h5_file = h5py.File(self.h5_filename, "w")
            return self

        def flush(self):
            if self.data_format == "HDF":
                self.h5_file.flush()
            tmp = _tmp_path(self.filename)
            write_xml(tmp, self.xdmf_file)
            os.replace(tmp, self.filename)

        def __exit__(self, *_):
            self.flush()
            if self.data_format == "HDF":
                self.h5_file.close()

    return _SeriesWriter


def _have_h5py() -> bool:
    try:
        import h5py  # noqa: F401
    except Exception:
        return False
    return True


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
        self._series = None
        self._closed = False
        self._csv_file = None
        self._csv = None
        # XDMF heavy data: "HDF" (fields.h5, needs h5py) when h5py is importable, else "XML"
        # (arrays inline in fields.xdmf; fine for coarse and standard lattices)
        self.xdmf_format = xdmf_data_format or ("HDF" if _have_h5py() else "XML")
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
        _atomic_savez(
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
        _atomic_savez(path, t_s=np.float64(t_s), label=np.array(str(label)), u_m=u, cauchy_Pa=c6)
        self._snapshots.append({"label": str(label), "t_s": float(t_s),
                                "file": str(path.relative_to(self.outdir))})
        if "xdmf" in self.formats:
            self._write_xdmf(float(t_s), u, c6, mean)
        return path

    def _write_xdmf(self, t, u, c6, mean):
        if self._series is None:
            cls = _series_writer_class()
            self._series = cls(self.outdir / FIELDS, data_format=self.xdmf_format)
            self._series.__enter__()
            self._series.write_points_cells(np.asarray(self.lattice.points, dtype=float),
                                            [(_cell_type(self.lattice),
                                              np.asarray(self.lattice.hexes, dtype=np.int64))])
        layer = cell_layer_ids(self.lattice)
        if getattr(self.lattice, "geometry", "quarter") == "axisymmetric":
            self._write_xdmf_3d(t, u, c6, layer)
        self._series.write_data(
            t,
            point_data={"displacement_m": u},
            cell_data={"cauchy_Pa": [voigt_to_tensor9(c6)], "sigma_zz_Pa": [c6[:, 2].copy()],
                       "mean_stress_Pa": [mean], "layer_id": [layer]},
        )
        self._series.flush()

    def _write_xdmf_3d(self, t, u, c6, layer):
        """The ring lattice's snapshot revolved over the quarter turn (fields_3d.xdmf)."""
        if getattr(self, "_series3d", None) is None:
            P, H, self._theta = revolved_mesh(self.lattice)
            self._series3d = _series_writer_class()(self.outdir / FIELDS_3D,
                                                    data_format=self.xdmf_format)
            self._series3d.__enter__()
            self._series3d.write_points_cells(P, [("hexahedron", H)])
        ux, s6 = revolve_fields(self.lattice, u, c6, self._theta)
        seg = len(self._theta) - 1
        self._series3d.write_data(t, point_data={"displacement_m": ux},
                                  cell_data={"cauchy_Pa": [voigt_to_tensor9(s6)],
                                             "sigma_zz_Pa": [s6[:, 2].copy()],
                                             "layer_id": [np.tile(layer, seg)]})
        self._series3d.flush()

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
        for name in ("_series", "_series3d"):
            try:
                if getattr(self, name, None) is not None:
                    getattr(self, name).__exit__(None, None, None)
            except Exception as e:  # pragma: no cover
                errors.append(f"xdmf: {e}")
            setattr(self, name, None)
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
            self.write_error = _write_summary(
                self.outdir / SUMMARY, json.dumps(summ, indent=2, allow_nan=False) + "\n")
        return summ


def summarize_rows(rows, meta: dict, snapshots: list | None = None) -> dict:
    """Summary numbers from recorded rows ``(t, phase, p0, uz[n], szz[n], iters, residual)``."""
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


# --------------------------------------------------------------------------- output folder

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


class RecordError(ValueError):
    """A record file that cannot be read (one line: file, line, problem, what is allowed)."""


class OutputError(OSError):
    """An output folder that cannot be written (one line naming the folder and why)."""


class OutputLocked(OutputError):
    """An output folder that another run holds (its lock names the pid and host)."""


class RecordWriteError(OSError):
    """A write of the record that failed during the run (a full disk, an I/O error)."""


LOCK = ".taichi-skin.lock"
SUMMARY_RESERVE = 64 * 1024   # bytes kept for summary.json so that a full disk cannot stop it


def _file_above(outdir: Path) -> Path | None:
    """outdir itself or the first of its parents that exists as something else than a folder."""
    for p in (outdir, *outdir.parents):
        if p.exists() or p.is_symlink():
            return None if p.is_dir() else p
    return None


def claim_outdir(outdir) -> Path:
    """Create ``outdir`` and take its lock before anything runs; returns the lock's path.

    A folder that is a file, under a file, read-only or locked by a live run raises
    OutputError / OutputLocked with a one-line message; a stale lock (its pid gone on this
    host) is taken over."""
    outdir = Path(outdir)
    blocker = _file_above(outdir)
    if blocker is not None:
        where = "is a file" if blocker == outdir else f"is under the file {blocker}"
        raise OutputError(f"{outdir}: output folder: {where}; allowed: a folder path "
                          "(created if missing)")
    try:
        outdir.mkdir(parents=True, exist_ok=True)
        return _take_lock(outdir / LOCK)
    except OutputError:
        raise
    except OSError as e:
        raise OutputError(f"{outdir}: output folder: cannot write there ({e.strerror}); "
                          "allowed: a writable folder") from None


def _lock_text() -> str:
    return json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                       "since": time.strftime("%Y-%m-%d %H:%M:%S")}) + "\n"


def _holder(lock: Path) -> dict:
    try:
        return json.loads(lock.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _alive(pid) -> bool:
    """Whether pid runs on this host (a pid we may not signal runs too)."""
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, ValueError, TypeError, OverflowError):
        return True
    return True


def _take_lock(lock: Path, retry: bool = True) -> Path:
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        h = _holder(lock)
        here = h.get("host") == socket.gethostname()
        if retry and here and "pid" in h and not _alive(h["pid"]):
            lock.unlink(missing_ok=True)           # stale: its run is gone
            warnings.warn(f"{lock.parent}: output folder: took over the lock of pid {h['pid']} "
                          f"on {h['host']} (that process is gone)", stacklevel=3)
            return _take_lock(lock, retry=False)
        who = (f"pid {h.get('pid', '?')} on {h.get('host', '?')} since {h.get('since', '?')}"
               if h else "an unreadable lock")
        raise OutputLocked(f"{lock.parent}: output folder: in use by {who}; allowed: another "
                           f"--out, or wait for that run (remove {lock} if it is gone)") from None
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(_lock_text())
    return lock


def release_outdir(lock: Path | None) -> None:
    """Remove the lock that claim_outdir took (only if it is still this process's)."""
    if lock is not None and _holder(Path(lock)).get("pid") == os.getpid():
        Path(lock).unlink(missing_ok=True)


def reserve_summary(outdir) -> None:
    """A summary.json saying "running", padded so that the final one fits in its place even
    on a full disk (Recorder.close rewrites it in place when the atomic write fails)."""
    head = json.dumps({"status": "running (or killed before it could say how it ended)"})
    _atomic_write_text(Path(outdir) / SUMMARY, head + " " * (SUMMARY_RESERVE - len(head) - 1)
                       + "\n")


def _write_summary(path: Path, text: str) -> str | None:
    """Write summary.json atomically, else in place over its reserve; the reason if neither."""
    try:
        _atomic_write_text(path, text)
        return None
    except OSError as e:
        first = e
    data = text.encode("utf-8")
    try:
        if not path.is_file() or path.stat().st_size < len(data):
            raise first
        with open(path, "r+b") as f:
            f.write(data)
            f.truncate(len(data))
            f.flush()
            os.fsync(f.fileno())
        return None
    except OSError as e:
        return f"{path}: not written ({e.strerror or e})"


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


# --------------------------------------------------------------------------- readers

def read_timeseries(outdir) -> dict:
    """``timeseries.csv`` as ``{column: float array}`` plus ``"phase"``: list of str and
    ``"probe_names"``: list of str (in column order). A torn last line (a run killed or a disk
    full mid-write) is left out and named in ``"torn_line"``; any other fault is a RecordError."""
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
    with open(Path(outdir) / SUMMARY, encoding="utf-8") as f:
        return json.load(f)


def read_lattice(outdir) -> dict:
    """``lattice.npz`` as a dict of arrays (str metadata as Python str / lists)."""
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
    """Every ``snapshots/*.npz``, sorted by time: dicts with label, t_s, u_m, cauchy_Pa, file."""
    sdir = Path(outdir) / SNAPSHOT_DIR
    snaps = []
    for p in sorted(sdir.glob("*.npz")) if sdir.is_dir() else []:
        with np.load(p, allow_pickle=False) as z:
            snaps.append({"label": str(z["label"]), "t_s": float(z["t_s"]), "u_m": z["u_m"],
                          "cauchy_Pa": z["cauchy_Pa"], "file": p.name, "stem": p.stem})
    snaps.sort(key=lambda s: s["t_s"])
    return snaps

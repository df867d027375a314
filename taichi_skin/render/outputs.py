"""Pictures of a run, drawn off-screen from the files of ``outputs/<scene>/`` alone.

``render_outputs(outdir)`` reads ``timeseries.csv``, ``lattice.npz``, ``snapshots/*.npz`` and
``summary.json`` (whichever exist: a run still going or one that failed renders too) and writes:

- ``load.png``        peak jet pressure p0 against time, phases shaded
- ``deflection.png``  deflection (positive into the skin) of the probes against time
- ``cycles.png``      compressive stress -sigma_zz against deflection at each probe, with the
                      hysteresis area (records.hysteresis_area)
- per snapshot ``<label>``: ``uz_section_<label>.png`` (u_z on the symmetry section y = 0, zoom
  on the loaded zone and full depth), ``uz_top_<label>.png`` (u_z on the top surface, mirrored
  to the full disc by the two symmetry planes), ``mean_stress_section_<label>.png`` (mean Cauchy
  stress, cell values, on the first cell row along y).

Fields are drawn on the undeformed (reference) coordinates; the deformed top surface is drawn
as a dashed line on the sections. Nothing here runs a solve.
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ..outdir import LATTICE_NPZ, SNAPSHOT_DIR, SUMMARY, TIMESERIES  # noqa: E402
from ..record_readers import (RecordError, read_lattice, read_snapshots, read_summary,  # noqa: E402
                              read_timeseries)
from .sections import Grid, plot_mean_stress_section, plot_uz_section  # noqa: E402
from .style import STYLE  # noqa: E402
from .surface import plot_uz_top  # noqa: E402
from .time_plots import plot_cycles, plot_deflection, plot_load  # noqa: E402


def _load(outdir: Path) -> dict:
    data: dict[str, Any] = {"ts": None, "lat": None, "summary": None, "snaps": []}
    data["ts"], data["ts_note"] = _timeseries_or_note(outdir)
    if (outdir / LATTICE_NPZ).exists():
        data["lat"] = _readable(read_lattice, outdir, LATTICE_NPZ)
    if (outdir / SUMMARY).exists():
        data["summary"] = _readable(read_summary, outdir, SUMMARY)
    data["snaps"] = _readable(read_snapshots, outdir, SNAPSHOT_DIR) or []
    summ, lat = data["summary"] or {}, data["lat"] or {}
    data["scene"] = (summ.get("scene") or lat.get("scene_name") or outdir.name) + _ending(summ)
    probes = summ.get("probes") or {}
    names = probes.get("names") or lat.get("probe_names") or (data["ts"] or {}).get("probe_names") or []
    depth = probes.get("depth_mm")
    if depth is None and "probe_depth_mm" in lat:
        depth = [float(x) for x in lat["probe_depth_mm"]]
    if depth is None or len(depth) != len(names):
        depth = [float("nan")] * len(names)
    data["probe_names"], data["probe_depth_mm"] = list(names), [
        float("nan") if d is None else float(d) for d in depth]
    layers = summ.get("layers") or [{"name": n, "thickness_mm": t} for n, t in zip(
        lat.get("layer_names", []), lat.get("layer_thickness_mm", []))]
    data["layer_names"] = [l["name"] for l in layers]
    return data


def _readable(read, outdir: Path, name: str):
    """read(outdir), or None and a warning naming the file when it cannot be read."""
    try:
        return read(outdir)
    except Exception as e:          # a damaged file spares the pictures that do not need it
        what = " ".join(str(e).split())
        warnings.warn(f"render: {outdir / name}: unreadable ({type(e).__name__}: {what}); the "
                      "pictures that need it are left out", RuntimeWarning, stacklevel=3)
        return None


def _timeseries_or_note(outdir: Path):
    """(time series or None, why the time-series pictures are left out or what was dropped)."""
    try:
        ts = read_timeseries(outdir)
    except RecordError as e:
        return None, str(e)
    path = outdir / TIMESERIES
    if not len(ts.get("time_s", [])):
        return None, f"{path}: header only, no rows; allowed: rows as a run writes them"
    if not ts["probe_names"]:
        return None, f"{path}:1: header: no uz_<probe>_mm column; allowed: the header of a run"
    torn = ts.get("torn_line")
    return ts, (f"{path}:{torn}: torn last line dropped (cut mid-write)" if torn else None)


def _ending(summ: dict) -> str:
    """A title tag for a run that did not end well (interrupted, failed), else ""."""
    status = str(summ.get("status", "ok"))
    if status == "ok":
        return ""
    return " [" + (status if len(status) <= 60 else status[:57] + "...") + "]"


def render_outputs(outdir, zoom_mm: tuple[float, float] = (4.0, 3.0), top_extent_mm: float = 5.0,
                   ) -> list[Path]:
    """Draw every PNG that the files in ``outdir`` allow; return the paths written.

    A picture that cannot be drawn (a damaged file, a diverged field) is left out with a
    warning; the others are drawn. Reads only files in ``outdir``.

    Parameters
    ----------
    outdir : str or Path
        The output folder of a run.
    zoom_mm : tuple of float
        (x extent, depth) of the loaded-zone panel of the sections (mm).
    top_extent_mm : float
        Half width of the top-surface view (mm).

    Returns
    -------
    list of Path
        The pictures written.
    """
    outdir = Path(outdir)
    if not outdir.is_dir():
        raise FileNotFoundError(f"{outdir}: no such output directory")
    data = _load(outdir)
    written: list[Path] = []

    def draw(fn, *args):
        try:
            written.append(fn(outdir, data, *args))
        except Exception as e:  # one bad picture (e.g. a diverged, NaN field) spares the rest
            plt.close("all")
            snap = next((a for a in args if isinstance(a, dict)), None)
            what = fn.__name__.lstrip("_") + (f" [{snap['label']}]" if snap else "")
            warnings.warn(f"render: {what} failed: {type(e).__name__}: {e}", RuntimeWarning,
                          stacklevel=2)

    if data["ts_note"]:
        left = "" if data["ts"] is not None else "load, deflection and cycles left out: "
        warnings.warn(f"render: {left}{data['ts_note']}", RuntimeWarning, stacklevel=2)
    with plt.rc_context(STYLE):
        if data["ts"] is not None:
            draw(plot_load)
            draw(plot_deflection)
            draw(plot_cycles)
        if data["lat"] is not None and data["snaps"]:
            grid = Grid(data["lat"])
            for snap in data["snaps"]:
                draw(plot_uz_section, grid, snap, zoom_mm)
                draw(plot_uz_top, grid, snap, top_extent_mm)
                draw(plot_mean_stress_section, grid, snap, zoom_mm)
    return written

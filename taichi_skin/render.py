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

import math
import warnings
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.colors import BoundaryNorm  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from . import outdir as od  # noqa: E402
from . import record_readers as rr  # noqa: E402
from . import records  # noqa: E402

__all__ = ["render_outputs"]

STYLE = {
    "font.size": 9,
    "axes.titlesize": 9.5,
    "axes.labelsize": 9.5,
    "xtick.labelsize": 8.5,
    "ytick.labelsize": 8.5,
    "legend.fontsize": 8,
    "figure.titlesize": 10.5,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "savefig.dpi": 200,
    "savefig.bbox": "tight",
    "savefig.pad_inches": 0.05,
    "mathtext.default": "regular",
}

PHASE_COLOURS = {"ramp": "#cfe0f3", "loading": "#cfe0f3", "dwell": "#fbd9b0", "hold": "#fbd9b0",
                 "unload": "#e8d3ee", "return": "#d3ecd0", "recovery": "#d3ecd0"}
PHASE_LINE_COLOURS = {"ramp": "#2166ac", "loading": "#2166ac", "dwell": "#e08214",
                      "hold": "#e08214", "unload": "#8e44ad", "return": "#1b7837",
                      "recovery": "#1b7837"}
_EXTRA = ["#eeeeee", "#f6e8c3", "#c7eae5", "#fde0ef"]
_EXTRA_LINE = ["#555555", "#8c510a", "#01665e", "#c51b7d"]
PROBE_COLOURS = ["#000000", "#d62728", "#ff7f0e", "#2ca02c", "#1f77b4", "#9467bd", "#8c564b"]


# --------------------------------------------------------------------------- loading

def _load(outdir: Path) -> dict:
    data: dict[str, Any] = {"ts": None, "lat": None, "summary": None, "snaps": []}
    data["ts"], data["ts_note"] = _timeseries_or_note(outdir)
    if (outdir / od.LATTICE_NPZ).exists():
        data["lat"] = _readable(rr.read_lattice, outdir, od.LATTICE_NPZ)
    if (outdir / od.SUMMARY).exists():
        data["summary"] = _readable(rr.read_summary, outdir, od.SUMMARY)
    data["snaps"] = _readable(rr.read_snapshots, outdir, od.SNAPSHOT_DIR) or []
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
        ts = rr.read_timeseries(outdir)
    except rr.RecordError as e:
        return None, str(e)
    path = outdir / od.TIMESERIES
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


def _phase_colour(phase: str, fill: bool = True) -> str:
    table = PHASE_COLOURS if fill else PHASE_LINE_COLOURS
    if phase in table:
        return table[phase]
    extra = _EXTRA if fill else _EXTRA_LINE
    return extra[sum(map(ord, phase)) % len(extra)]


def _phase_spans(t: np.ndarray, phases: list[str]) -> list[tuple[str, float, float]]:
    """Contiguous runs of a phase as (phase, t_start, t_end); a step's row is at its end time,
    so a run starts at the previous row's time (0 for the first row)."""
    spans = []
    if len(t) == 0:
        return spans
    start_t = min(0.0, float(t[0]))
    cur = phases[0]
    for i in range(1, len(t)):
        if phases[i] != cur:
            spans.append((cur, start_t, float(t[i - 1])))
            cur, start_t = phases[i], float(t[i - 1])
    spans.append((cur, start_t, float(t[-1])))
    return spans


def _shade(ax, spans, label_phases: bool = True):
    seen = set()
    for ph, a, b in spans:
        if b <= a:
            continue
        ax.axvspan(a, b, color=_phase_colour(ph), alpha=0.75, lw=0, zorder=0)
        if label_phases and ph not in seen:
            seen.add(ph)
    return seen


def _phase_legend_handles(spans):
    out, seen = [], set()
    for ph, a, b in spans:
        if ph in seen:
            continue
        seen.add(ph)
        out.append(Patch(facecolor=_phase_colour(ph), edgecolor="none", label=ph))
    return out


def _time_windows(t: np.ndarray, phases: list[str]) -> tuple[float, float] | None:
    """(t_left_end, t_end) when the record is long against its loaded part (so a second,
    symmetric-log panel shows the long return), else None."""
    if len(t) < 2:
        return None
    loaded = [i for i, ph in enumerate(phases) if ph in ("ramp", "loading", "dwell", "hold")]
    t_unload = float(t[loaded[-1]]) if loaded else float(t[len(t) // 4])
    t_end = float(t[-1])
    if t_unload <= 0 or t_end < 6.0 * t_unload:
        return None
    return min(t_end, 2.0 * t_unload + 5.0), t_end


def _time_axes(fig_w: float, fig_h: float, windows):
    if windows is None:
        fig, ax = plt.subplots(figsize=(fig_w, fig_h), constrained_layout=True)
        return fig, [ax]
    fig, axs = plt.subplots(1, 2, figsize=(fig_w * 1.55, fig_h), constrained_layout=True,
                            gridspec_kw={"width_ratios": [1.0, 1.0]})
    return fig, list(axs)


def _finish_time_axes(axs, windows, t):
    if windows is None:
        axs[0].set_xlim(min(0.0, float(t[0])), float(t[-1]))
        axs[0].set_xlabel("Time (s)")
        return
    left, t_end = windows
    axs[0].set_xlim(0.0, left)
    axs[0].set_xlabel("Time (s)")
    axs[0].set_title("Loading and early recovery", loc="left")
    axs[1].set_xscale("symlog", linthresh=10.0, linscale=0.6)
    axs[1].set_xlim(0.0, t_end)
    axs[1].set_xlabel("Time (s), linear to 10 s then logarithmic")
    axs[1].set_title("Whole record", loc="left")


# --------------------------------------------------------------------------- time plots

def _plot_load(outdir, data) -> Path:
    ts = data["ts"]
    t, ph = ts["time_s"], ts["phase"]
    spans, win = _phase_spans(t, ph), _time_windows(t, ph)
    fig, axs = _time_axes(4.6, 2.9, win)
    for ax in axs:
        _shade(ax, spans)
        ax.plot(t, ts["peak_pressure_Pa"] / 1e3, color="k", lw=1.4)
        ax.set_ylabel("Peak jet pressure $p_0$ (kPa)")
        ax.set_ylim(bottom=0.0)
        ax.grid(alpha=0.25, lw=0.5)
    _finish_time_axes(axs, win, t)
    axs[-1].legend(handles=_phase_legend_handles(spans), loc="upper right", frameon=False)
    pmax = float(np.nanmax(ts["peak_pressure_Pa"])) if len(t) else float("nan")
    fig.suptitle(f"{data['scene']}: air-jet load (max p$_0$ = {pmax:.0f} Pa)")
    path = outdir / "load.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def _top_name(data) -> str:
    """The shallowest probe among the CSV's probes (the first one when depths are unknown)."""
    names = data["ts"]["probe_names"]
    depth = dict(zip(data["probe_names"], data["probe_depth_mm"]))
    dep = np.array([depth.get(n, float("nan")) for n in names], dtype=float)
    return names[int(np.nanargmin(dep))] if np.isfinite(dep).any() else names[0]


def _probe_label(name, depth):
    return f"{name} ({depth:g} mm)" if math.isfinite(depth) else name


def _plot_deflection(outdir, data) -> Path:
    ts = data["ts"]
    t, ph = ts["time_s"], ts["phase"]
    names = ts["probe_names"]
    depth = dict(zip(data["probe_names"], data["probe_depth_mm"]))
    top = _top_name(data)
    spans, win = _phase_spans(t, ph), _time_windows(t, ph)
    fig, axs = _time_axes(5.0, 3.3, win)
    for ax in axs:
        _shade(ax, spans)
        for k, n in enumerate(names):
            if n == top:
                continue
            ax.plot(t, ts[f"deflection_{n}_mm"], lw=0.8, color=PROBE_COLOURS[k % 7], alpha=0.85,
                    label=_probe_label(n, depth.get(n, float("nan"))))
        d_top = ts[f"deflection_{top}_mm"]
        ax.plot(t, d_top, lw=2.0, color="k", label=_probe_label(top, depth.get(top, float("nan"))),
                zorder=5)
        ax.set_ylabel("Deflection (mm), positive into the skin")
        ax.grid(alpha=0.25, lw=0.5)
        ax.axhline(0.0, color="0.4", lw=0.5)
    d_top = ts[f"deflection_{top}_mm"]
    title = f"{data['scene']}: deflection on the jet axis"
    if np.isfinite(d_top).any():
        i = int(np.nanargmax(d_top))
        for ax in axs:
            ax.plot([t[i]], [d_top[i]], "o", ms=4.5, mfc="w", mec="k", zorder=6)
        peak = f"max {d_top[i]:.3f} mm at t = {t[i]:.4g} s"
    else:
        peak = ""
    _finish_time_axes(axs, win, t)
    if peak:
        title += f"\n{top}: {peak}"
    h, l = axs[-1].get_legend_handles_labels()
    order = [j for j, x in enumerate(l) if x.startswith(top)] + \
            [j for j, x in enumerate(l) if not x.startswith(top)]
    ph_h = _phase_legend_handles(spans)
    fig.legend([h[j] for j in order], [l[j] for j in order], loc="outside right upper",
               frameon=False, title="Probe (depth below top)", title_fontsize=8, alignment="left")
    fig.legend(handles=ph_h, loc="outside right lower", frameon=False, title="Phase",
               title_fontsize=8, alignment="left")
    fig.suptitle(title, x=0.02, ha="left")      # left: clear of the legends on the right
    path = outdir / "deflection.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def _coloured_path(ax, x, y, phases):
    pts = np.column_stack([x, y])
    segs = np.stack([pts[:-1], pts[1:]], axis=1)
    cols = [_phase_colour(p, fill=False) for p in phases[1:]]
    ax.add_collection(LineCollection(segs, colors=cols, linewidths=1.3))
    # closing segment, dotted: the integral closes the loop from the last point to the first
    ax.plot([x[-1], x[0]], [y[-1], y[0]], ls=":", color="0.45", lw=0.9)


def _arrow_on_path(ax, x, y, frac):
    """A direction arrow at a fraction of the path's length (in axes-normalised units)."""
    n = len(x)
    if n < 3:
        return
    sx, sy = (np.ptp(x) or 1.0), (np.ptp(y) or 1.0)
    seg = np.hypot(np.diff(x) / sx, np.diff(y) / sy)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return
    i = int(np.clip(np.searchsorted(s, frac * s[-1]), 1, n - 1))
    j = i - 1
    while j > 0 and s[i] - s[j] < 0.02 * s[-1]:
        j -= 1
    if (x[j], y[j]) == (x[i], y[i]):
        return
    ax.annotate("", xy=(x[i], y[i]), xytext=(x[j], y[j]),
                arrowprops=dict(arrowstyle="-|>", color="0.15", lw=0.8, mutation_scale=10))


def _plot_cycles(outdir, data) -> Path:
    ts = data["ts"]
    ph = ts["phase"]
    names = ts["probe_names"]
    depth = dict(zip(data["probe_names"], data["probe_depth_mm"]))
    top = _top_name(data)
    n = len(names)
    ncol = 4 if n > 4 else n
    nrow = int(math.ceil((n + 1) / ncol)) if n > 4 else 1
    fig, axs = plt.subplots(nrow, ncol, figsize=(1.95 * ncol + 0.4, 1.9 * nrow + 0.5),
                            constrained_layout=True, squeeze=False)
    axs = axs.ravel()
    areas = {}
    for k, name in enumerate(names):
        d_mm = ts[f"deflection_{name}_mm"]
        s_kPa = -ts[f"szz_{name}_Pa"] / 1e3
        areas[name] = records.hysteresis_area(d_mm * 1e-3, s_kPa * 1e3)
    a_top = areas.get(top, float("nan"))
    for k, name in enumerate(names):
        ax = axs[k]
        d_mm = ts[f"deflection_{name}_mm"]
        s_kPa = -ts[f"szz_{name}_Pa"] / 1e3
        ok = np.isfinite(d_mm) & np.isfinite(s_kPa)
        x, y, p = d_mm[ok], s_kPa[ok], [q for q, o in zip(ph, ok) if o]
        if len(x) >= 2:
            _coloured_path(ax, x, y, p)
            for frac in (0.18, 0.62):
                _arrow_on_path(ax, x, y, frac)
            ax.autoscale_view()
            xm, ym = np.ptp(x) or 1e-6, np.ptp(y) or 1e-6
            ax.set_xlim(min(x.min(), 0) - 0.04 * xm, x.max() + 0.06 * xm)
            ax.set_ylim(min(y.min(), 0) - 0.05 * ym, y.max() + 0.12 * ym)
        a = areas[name]
        rel = a / a_top if a_top and math.isfinite(a_top) and a_top != 0 else float("nan")
        gap = records.cycle_gap(d_mm)
        ax.set_title(_probe_label(name, depth.get(name, float("nan"))), loc="left")
        txt = f"A = {a:.3g} J/m$^2$"
        if math.isfinite(rel) and name != top:
            txt += f"\nA/A$_{{top}}$ = {rel:.3g}"
        if math.isfinite(gap):
            txt += f"\ngap = {100 * gap:.2g} %"
        ax.text(0.03, 0.97, txt, transform=ax.transAxes, ha="left", va="top", fontsize=7.5,
                bbox=dict(facecolor="white", edgecolor="none", alpha=0.8, pad=1.5))
        ax.grid(alpha=0.25, lw=0.5)
        if k % ncol == 0:
            ax.set_ylabel(r"$-\sigma_{zz}$ (kPa)")
        if k >= n - ncol:
            ax.set_xlabel("Deflection (mm)")
    for ax in axs[n:]:
        ax.axis("off")
    leg_ax = axs[n] if len(axs) > n else axs[-1]
    spans = _phase_spans(ts["time_s"], ph)
    handles, seen = [], set()
    for q, _, _ in spans:
        if q not in seen:
            seen.add(q)
            handles.append(Line2D([], [], color=_phase_colour(q, fill=False), lw=1.6, label=q))
    handles.append(Line2D([], [], color="0.45", ls=":", lw=0.9, label="loop closure"))
    leg_ax.legend(handles=handles, loc="center left", frameon=False, title="Phase", alignment="left")
    fig.text(0.005, -0.005, "A: loop integral of $-\\sigma_{zz}$ over the deflection, closed from the "
             "last point to the first (dotted); 1 J/m$^2$ = 1 kPa$\\cdot$mm.  "
             "gap: |d$_{end}$ - d$_{start}$| / max d.", fontsize=7.5, color="0.25", ha="left", va="top")
    fig.suptitle(f"{data['scene']}: $\\sigma_{{zz}}$-deflection cycles on the jet axis")
    path = outdir / "cycles.png"
    fig.savefig(path)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- fields

class _Grid:
    """Structured-grid indices of the lattice nodes and cells, found from coordinates."""

    def __init__(self, lat: dict):
        self.x, self.y, self.z = (np.asarray(lat[k], dtype=float) for k in ("x_m", "y_m", "z_m"))
        self.points = np.asarray(lat["points"], dtype=float)
        self.hexes = np.asarray(lat["hexes"], dtype=np.int64)
        self.layer = np.asarray(lat["cell_layer_id"], dtype=np.int64)
        self.axisymmetric = str(lat.get("geometry", "quarter")) == "axisymmetric"
        self.ix = self._nearest(self.x, self.points[:, 0])
        self.iz = self._nearest(self.z, self.points[:, 2])
        c = self.points[self.hexes].mean(axis=1)
        self.cx = np.searchsorted(self.x, c[:, 0]) - 1
        self.cz = np.searchsorted(self.z, c[:, 2]) - 1
        if self.axisymmetric:             # one r-z section: every node and cell on it
            self.iy = np.zeros(len(self.points), dtype=np.int64)
            self.cy = np.zeros(len(self.hexes), dtype=np.int64)
        else:
            self.iy = self._nearest(self.y, self.points[:, 1])
            self.cy = np.searchsorted(self.y, c[:, 1]) - 1
        self.z_top = float(self.z[-1])
        self.nx, self.ny, self.nz = len(self.x) - 1, len(self.y) - 1, len(self.z) - 1
        self.section = "the r-z section" if self.axisymmetric else "the section y = 0"

    @staticmethod
    def _nearest(axis, v):
        i = np.clip(np.searchsorted(axis, v), 1, len(axis) - 1)
        left = axis[i - 1]
        return np.where(np.abs(v - left) <= np.abs(axis[i] - v), i - 1, i)

    def node_plane_xz(self, values, j=0):
        """(nx+1, nz+1) array of a nodal value on the node plane j."""
        out = np.full((self.nx + 1, self.nz + 1), np.nan)
        m = self.iy == j
        out[self.ix[m], self.iz[m]] = values[m]
        return out

    def node_plane_xy(self, values, k=None):
        k = self.nz if k is None else k
        out = np.full((self.nx + 1, self.ny + 1), np.nan)
        m = self.iz == k
        out[self.ix[m], self.iy[m]] = values[m]
        return out

    def cell_plane_xz(self, values, j=0):
        out = np.full((self.nx, self.nz), np.nan)
        m = self.cy == j
        out[self.cx[m], self.cz[m]] = values[m]
        return out

    def layer_bounds_depth_mm(self):
        """{layer_id: (depth_top_mm, depth_bottom_mm)} from the cells' node coordinates."""
        zc = self.points[self.hexes, 2]
        zmin, zmax = zc.min(axis=1), zc.max(axis=1)
        out = {}
        for lid in np.unique(self.layer):
            m = self.layer == lid
            out[int(lid)] = ((self.z_top - zmax[m].max()) * 1e3, (self.z_top - zmin[m].min()) * 1e3)
        return out


def _levels(vmin, vmax, n=16, symmetric=False):
    """Round contour levels covering [vmin, vmax] (about n bands)."""
    if not (math.isfinite(vmin) and math.isfinite(vmax)):
        vmin, vmax = 0.0, 1.0
    if vmax - vmin <= 1e-12 * max(1.0, abs(vmin), abs(vmax)):
        pad = max(1e-9, 1e-3 * abs(vmax))
        vmin, vmax = vmin - pad, vmax + pad
    if symmetric:
        vmax = max(abs(vmin), abs(vmax))
        v = MaxNLocator(nbins=max(2, n // 2), steps=[1, 2, 2.5, 5, 10]).tick_values(0.0, vmax)
        v = v[v >= 0.0]
        return np.concatenate([-v[:0:-1], v])
    lv = MaxNLocator(nbins=n, steps=[1, 2, 2.5, 5, 10]).tick_values(vmin, vmax)
    return lv


def _layer_labels(ax, bounds, names, view_top, view_bot):
    """Interface lines and layer names (with thickness) at the right of a section panel."""
    xr = ax.get_xlim()
    h = view_bot - view_top
    items = []
    for lid, (a, b) in sorted(bounds.items(), key=lambda kv: kv[1][0]):
        if b > view_top and b < view_bot - 1e-9:
            ax.axhline(b, color="k", lw=1.3, alpha=0.6, zorder=3)
            ax.axhline(b, color="w", lw=0.7, zorder=4)
        lo, hi = max(a, view_top), min(b, view_bot)
        if hi <= lo:
            continue
        name = names[lid] if lid < len(names) else f"layer {lid}"
        items.append([0.5 * (lo + hi), 0.5 * (lo + hi), f"{name} {b - a:.3g} mm"])
    gap = 0.075 * h
    for i in range(1, len(items)):            # push labels apart, downwards
        items[i][1] = max(items[i][1], items[i - 1][1] + gap)
    over = items[-1][1] - (view_bot - 0.02 * h) if items else 0
    if over > 0:                              # then shift the stack up if it left the panel
        for it in items:
            it[1] -= over
        for i in range(len(items) - 2, -1, -1):
            items[i][1] = min(items[i][1], items[i + 1][1] - gap)
    for true, pos, txt in items:
        ax.annotate(txt, xy=(xr[1], true), xycoords="data", xytext=(6, 0),
                    textcoords="offset points", va="center", ha="left", fontsize=7.5,
                    annotation_clip=False)
        if abs(pos - true) > 1e-12:
            ax.texts[-1].remove()
            ax.annotate(txt, xy=(xr[1], true), xytext=(1.03, 1.0 - (pos - view_top) / h),
                        textcoords="axes fraction", va="center", ha="left", fontsize=7.5,
                        annotation_clip=False,
                        arrowprops=dict(arrowstyle="-", lw=0.5, color="0.3", shrinkA=0, shrinkB=0))


def _section_figure(data, grid, X, D, V, levels, cmap, cbar_label, title, surf, zoom, cell_edges=None,
                    extend="neither", note=None):
    fig, axs = plt.subplots(1, 2, figsize=(7.4, 3.5), constrained_layout=True,
                            gridspec_kw={"width_ratios": [1.0, 1.0], "wspace": 0.12})
    bounds = grid.layer_bounds_depth_mm()
    names = data["layer_names"]
    full = ((0.0, float(grid.x[-1] * 1e3)), (0.0, (grid.z_top - float(grid.z[0])) * 1e3))
    zx = (0.0, min(zoom[0], full[0][1]))
    zd = (0.0, min(zoom[1], full[1][1]))
    mappable = None
    for ax, (xl, dl), sub in ((axs[0], (zx, zd), "loaded zone"), (axs[1], full, "full depth")):
        if cell_edges is None:
            mappable = ax.contourf(X, D, V, levels=levels, cmap=cmap, extend=extend)
            ax.contour(X, D, V, levels=levels[::2], colors="k", linewidths=0.35, alpha=0.55)
        else:
            xe, de = cell_edges
            norm = BoundaryNorm(levels, ncolors=plt.get_cmap(cmap).N, extend=extend)
            mappable = ax.pcolormesh(xe, de, V.T, cmap=cmap, norm=norm, shading="flat")
        if surf is not None:
            ax.plot(surf[0], surf[1], color="#d62728", ls="--", lw=1.3, label="deformed top surface",
                    zorder=5)
        ax.set_xlim(*xl)
        ax.set_ylim(dl[1], min(dl[0], float(np.nanmin(surf[1])) if surf is not None else dl[0]))
        ax.set_xlabel(("r" if grid.axisymmetric else "x") + ", distance from the jet axis (mm)")
        ax.set_ylabel("Depth below the undeformed top (mm)")
        ax.set_title(sub, loc="left")
        ax.spines["right"].set_visible(True)
        ax.spines["top"].set_visible(True)
        y0, y1 = ax.get_ylim()
        _layer_labels(ax, bounds, names, min(y0, y1), max(y0, y1))
    if surf is not None:
        axs[0].legend(loc="lower left", frameon=True, framealpha=0.85, edgecolor="none", fontsize=7.5)
    cb = fig.colorbar(mappable, ax=list(axs), orientation="horizontal", shrink=0.6, aspect=40,
                      pad=0.02)
    cb.ax.xaxis.set_major_locator(MaxNLocator(9))
    cb.set_label(cbar_label)
    fig.suptitle(title)
    if note:
        fig.text(0.005, -0.01, note, fontsize=7, color="0.3", ha="left", va="top")
    return fig


def _weighted_quantile(v, w, q):
    o = np.argsort(v)
    v, w = v[o], w[o]
    c = np.cumsum(w)
    return float(v[min(np.searchsorted(c, q * c[-1]), len(v) - 1)])


def _snapshot_title(data, what, snap):
    return f"{data['scene']}: {what}, {snap['label']} (t = {snap['t_s']:.4g} s)"


def _plot_uz_section(outdir, data, grid, snap, zoom) -> Path:
    uz = grid.node_plane_xz(snap["u_m"][:, 2]) * 1e3
    X = np.repeat(grid.x[:, None], grid.nz + 1, axis=1) * 1e3
    D = np.repeat(((grid.z_top - grid.z) * 1e3)[None, :], grid.nx + 1, axis=0)
    top = uz[:, -1]
    surf = (grid.x * 1e3, -top)
    lv = _levels(float(np.nanmin(uz)), float(np.nanmax(uz)))
    fig = _section_figure(data, grid, X, D, uz, lv, "viridis", "$u_z$ (mm), z up",
                          _snapshot_title(data, f"vertical displacement on {grid.section}", snap),
                          surf, zoom, note="Fields on the undeformed coordinates; red dashed line: "
                          "deformed top surface (depth = -u_z); white lines: layer interfaces.")
    path = outdir / f"uz_section_{snap['stem']}.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def _plot_mean_stress_section(outdir, data, grid, snap, zoom) -> Path:
    c6 = np.asarray(snap["cauchy_Pa"], dtype=float)
    mean = c6[:, :3].mean(axis=1) / 1e3
    V = grid.cell_plane_xz(mean)
    xe = grid.x * 1e3
    de = (grid.z_top - grid.z) * 1e3
    # colour limit: area-weighted 99th percentile of |value| over the loaded-zone window, so
    # that the few, very thin, stiff SC/VE cells do not set the scale of the whole section
    xc, dc = 0.5 * (xe[1:] + xe[:-1]), 0.5 * (de[1:] + de[:-1])
    area = np.abs(np.diff(xe))[:, None] * np.abs(np.diff(de))[None, :]
    win = (xc[:, None] <= zoom[0]) & (dc[None, :] <= zoom[1]) & np.isfinite(V)
    if not win.any():
        win = np.isfinite(V)
    vals = V[np.isfinite(V)]
    vmax = _weighted_quantile(np.abs(V[win]), area[win], 0.99) if win.any() else 1.0
    vabs = float(np.max(np.abs(vals))) if vals.size else 1.0
    vmax = vmax if vmax > 0 else (vabs if vabs > 0 else 1.0)
    extend = "both" if vabs > vmax * (1 + 1e-9) else "neither"
    lv = _levels(-vmax, vmax, 16, symmetric=True)
    y_row = 0.5 * (grid.y[0] + grid.y[1]) * 1e3 if len(grid.y) > 1 else 0.0
    fig = _section_figure(data, grid, None, None, V, lv, "RdBu_r",
                          "Mean Cauchy stress $(\\sigma_{xx}+\\sigma_{yy}+\\sigma_{zz})/3$ (kPa), "
                          "compression < 0",
                          _snapshot_title(data, f"mean stress on {grid.section}", snap),
                          None, zoom, cell_edges=(xe, de), extend=extend,
                          note=f"Cell values of the first cell row along y (centre y = {y_row:.3g} mm), "
                               "undeformed coordinates; colour scale: area-weighted 99th percentile "
                               "of |value| in the loaded zone.")
    path = outdir / f"mean_stress_section_{snap['stem']}.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def _top_map_revolved(grid, uz_top):
    """The axisymmetric top-surface u_z(r) drawn on a square grid by revolution."""
    r = grid.x * 1e3
    xf = np.concatenate([-r[:0:-1], r])
    X, Y = np.meshgrid(xf, xf, indexing="ij")
    uf = np.interp(np.hypot(X, Y), r, uz_top, right=np.nan)
    return X, Y, uf, "axisymmetric r-z solution\nrevolved about the jet axis"


def _top_map_mirrored(grid, uz):
    """The quarter's top-surface u_z mirrored about x = 0 and y = 0."""
    x, y = grid.x * 1e3, grid.y * 1e3
    xf = np.concatenate([-x[:0:-1], x]) if x[0] == 0 else np.concatenate([-x[::-1], x])
    yf = np.concatenate([-y[:0:-1], y]) if y[0] == 0 else np.concatenate([-y[::-1], y])
    ux = np.concatenate([uz[:0:-1], uz], axis=0) if x[0] == 0 else np.concatenate([uz[::-1], uz], axis=0)
    uf = np.concatenate([ux[:, :0:-1], ux], axis=1) if y[0] == 0 else np.concatenate([ux[:, ::-1], ux], axis=1)
    X, Y = np.meshgrid(xf, yf, indexing="ij")
    return X, Y, uf, "computed quarter: x, y ≥ 0\nmirrored by symmetry"


def _plot_uz_top(outdir, data, grid, snap, extent_mm) -> Path:
    uz = grid.node_plane_xy(snap["u_m"][:, 2]) * 1e3          # (nx+1, ny+1), x >= 0, y >= 0
    if grid.axisymmetric:
        X, Y, uf, how = _top_map_revolved(grid, uz[:, 0])
        y = grid.x * 1e3
    else:
        X, Y, uf, how = _top_map_mirrored(grid, uz)
        y = grid.y * 1e3
    x = grid.x * 1e3
    lv = _levels(float(np.nanmin(uz)), float(np.nanmax(uz)))
    fig, ax = plt.subplots(figsize=(4.4, 4.0), constrained_layout=True)
    cs = ax.contourf(X, Y, uf, levels=lv, cmap="viridis")
    ax.contour(X, Y, uf, levels=lv[::2], colors="k", linewidths=0.35, alpha=0.55)
    e = min(extent_mm, float(x[-1]), float(y[-1]))
    ax.set_xlim(-e, e)
    ax.set_ylim(-e, e)
    ax.set_aspect("equal")
    ax.axhline(0, color="w", lw=0.6, ls=":")
    ax.axvline(0, color="w", lw=0.6, ls=":")
    ax.text(0.98, 0.02, how, transform=ax.transAxes,
            ha="right", va="bottom", fontsize=7, color="w")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.spines["right"].set_visible(True)
    ax.spines["top"].set_visible(True)
    cb = fig.colorbar(cs, ax=ax, shrink=0.85)
    cb.ax.yaxis.set_major_locator(MaxNLocator(9))
    cb.set_label("$u_z$ (mm), z up")
    ax.set_title(f"{data['scene']}: $u_z$ on the top surface\n{snap['label']} "
                 f"(t = {snap['t_s']:.4g} s), min {np.nanmin(uz):.3f} mm")
    path = outdir / f"uz_top_{snap['stem']}.png"
    fig.savefig(path)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- door

def render_outputs(outdir, zoom_mm: tuple[float, float] = (4.0, 3.0), top_extent_mm: float = 5.0,
                   ) -> list[Path]:
    """Draw every PNG that the files in ``outdir`` allow; return the paths written.

    ``zoom_mm``: (x extent, depth) of the loaded-zone panel of the sections; ``top_extent_mm``:
    half width of the top-surface view. Reads only files in ``outdir``."""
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
            draw(_plot_load)
            draw(_plot_deflection)
            draw(_plot_cycles)
        if data["lat"] is not None and data["snaps"]:
            grid = _Grid(data["lat"])
            for snap in data["snaps"]:
                draw(_plot_uz_section, grid, snap, zoom_mm)
                draw(_plot_uz_top, grid, snap, top_extent_mm)
                draw(_plot_mean_stress_section, grid, snap, zoom_mm)
    return written

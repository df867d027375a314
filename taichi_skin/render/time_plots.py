"""Time-series pictures of a run: the jet's load, the probes' deflection, and the
sigma_zz-deflection cycles with their hysteresis areas (records.hysteresis_area)."""
from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from ..records import cycle_gap, hysteresis_area  # noqa: E402
from .style import (PROBE_COLOURS, finish_time_axes, phase_colour, phase_legend_handles,  # noqa: E402
                    phase_spans, shade, time_axes, time_windows)


def plot_load(outdir, data) -> Path:
    """load.png: the peak jet pressure p0 against time, phases shaded.

    Parameters
    ----------
    outdir : Path
        The output folder, where the PNG goes.
    data : dict
        The record as render_outputs reads it (time series, probes, layers, scene name).

    Returns
    -------
    Path
        The picture written.
    """
    ts = data["ts"]
    t, ph = ts["time_s"], ts["phase"]
    spans, win = phase_spans(t, ph), time_windows(t, ph)
    fig, axs = time_axes(4.6, 2.9, win)
    for ax in axs:
        shade(ax, spans)
        ax.plot(t, ts["peak_pressure_Pa"] / 1e3, color="k", lw=1.4)
        ax.set_ylabel("Peak jet pressure $p_0$ (kPa)")
        ax.set_ylim(bottom=0.0)
        ax.grid(alpha=0.25, lw=0.5)
    finish_time_axes(axs, win, t)
    axs[-1].legend(handles=phase_legend_handles(spans), loc="upper right", frameon=False)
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


def plot_deflection(outdir, data) -> Path:
    """deflection.png: the probes' deflection (positive into the skin) against time, the
    shallowest probe bold with its maximum marked.

    Parameters
    ----------
    outdir : Path
        The output folder, where the PNG goes.
    data : dict
        The record as render_outputs reads it (time series, probes, layers, scene name).

    Returns
    -------
    Path
        The picture written.
    """
    ts = data["ts"]
    t, ph = ts["time_s"], ts["phase"]
    names = ts["probe_names"]
    depth = dict(zip(data["probe_names"], data["probe_depth_mm"]))
    top = _top_name(data)
    spans, win = phase_spans(t, ph), time_windows(t, ph)
    fig, axs = time_axes(5.0, 3.3, win)
    for ax in axs:
        shade(ax, spans)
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
    finish_time_axes(axs, win, t)
    if peak:
        title += f"\n{top}: {peak}"
    h, l = axs[-1].get_legend_handles_labels()
    order = [j for j, x in enumerate(l) if x.startswith(top)] + \
            [j for j, x in enumerate(l) if not x.startswith(top)]
    ph_h = phase_legend_handles(spans)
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
    cols = [phase_colour(p, fill=False) for p in phases[1:]]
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


def _cycles_legend(ax, t, ph):
    """The phases' line colours and the dotted loop closure, as a legend in ax."""
    handles, seen = [], set()
    for q, _, _ in phase_spans(t, ph):
        if q not in seen:
            seen.add(q)
            handles.append(Line2D([], [], color=phase_colour(q, fill=False), lw=1.6, label=q))
    handles.append(Line2D([], [], color="0.45", ls=":", lw=0.9, label="loop closure"))
    ax.legend(handles=handles, loc="center left", frameon=False, title="Phase", alignment="left")


def plot_cycles(outdir, data) -> Path:
    """cycles.png: -sigma_zz against the deflection at each probe, coloured by phase, with
    the hysteresis area, its ratio to the top probe's and the cycle's gap.

    Parameters
    ----------
    outdir : Path
        The output folder, where the PNG goes.
    data : dict
        The record as render_outputs reads it (time series, probes, layers, scene name).

    Returns
    -------
    Path
        The picture written.
    """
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
        areas[name] = hysteresis_area(d_mm * 1e-3, s_kPa * 1e3)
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
        gap = cycle_gap(d_mm)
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
    _cycles_legend(axs[n] if len(axs) > n else axs[-1], ts["time_s"], ph)
    fig.text(0.005, -0.005, "A: loop integral of $-\\sigma_{zz}$ over the deflection, closed from the "
             "last point to the first (dotted); 1 J/m$^2$ = 1 kPa$\\cdot$mm.  "
             "gap: |d$_{end}$ - d$_{start}$| / max d.", fontsize=7.5, color="0.25", ha="left", va="top")
    fig.suptitle(f"{data['scene']}: $\\sigma_{{zz}}$-deflection cycles on the jet axis")
    path = outdir / "cycles.png"
    fig.savefig(path)
    plt.close(fig)
    return path

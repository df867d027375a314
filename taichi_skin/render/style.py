"""The pictures' look, shared by every plot of a run and by the study's report: the rc style,
phase and probe colours, phase spans and their shading, and the time axes (one panel, or two
with a symmetric-log one when the return is long against the loaded part)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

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


def phase_colour(phase: str, fill: bool = True) -> str:
    """The colour of a phase: its fill (shading) or its line colour; an unknown phase gets one
    of a few spare colours, always the same for the same name.

    Parameters
    ----------
    phase : str
        The phase name.
    fill : bool
        The fill colour (True) or the line colour.

    Returns
    -------
    str
        A matplotlib colour.
    """
    table = PHASE_COLOURS if fill else PHASE_LINE_COLOURS
    if phase in table:
        return table[phase]
    extra = _EXTRA if fill else _EXTRA_LINE
    return extra[sum(map(ord, phase)) % len(extra)]


def phase_spans(t: np.ndarray, phases: list[str]) -> list[tuple[str, float, float]]:
    """Contiguous runs of a phase as (phase, t_start, t_end); a step's row is at its end time,
    so a run starts at the previous row's time (0 for the first row).

    Parameters
    ----------
    t : ndarray
        The rows' times (s).
    phases : list of str
        The rows' phases.

    Returns
    -------
    list of (str, float, float)
    """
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


def shade(ax, spans, label_phases: bool = True):
    """Shade each phase span of the axes in its colour.

    Parameters
    ----------
    ax : matplotlib Axes
        The axes.
    spans : list of (str, float, float)
        phase_spans.
    label_phases : bool
        Collect the phases shaded.

    Returns
    -------
    set of str
        The phases shaded (empty unless label_phases).
    """
    seen = set()
    for ph, a, b in spans:
        if b <= a:
            continue
        ax.axvspan(a, b, color=phase_colour(ph), alpha=0.75, lw=0, zorder=0)
        if label_phases and ph not in seen:
            seen.add(ph)
    return seen


def phase_legend_handles(spans):
    """One legend patch per phase, in order of appearance.

    Parameters
    ----------
    spans : list of (str, float, float)
        phase_spans.

    Returns
    -------
    list of matplotlib Patch
    """
    out, seen = [], set()
    for ph, a, b in spans:
        if ph in seen:
            continue
        seen.add(ph)
        out.append(Patch(facecolor=phase_colour(ph), edgecolor="none", label=ph))
    return out


def time_windows(t: np.ndarray, phases: list[str]) -> tuple[float, float] | None:
    """(t_left_end, t_end) when the record is long against its loaded part (so a second,
    symmetric-log panel shows the long return), else None.

    Parameters
    ----------
    t : ndarray
        The rows' times (s).
    phases : list of str
        The rows' phases.

    Returns
    -------
    tuple of float or None
    """
    if len(t) < 2:
        return None
    loaded = [i for i, ph in enumerate(phases) if ph in ("ramp", "loading", "dwell", "hold")]
    t_unload = float(t[loaded[-1]]) if loaded else float(t[len(t) // 4])
    t_end = float(t[-1])
    if t_unload <= 0 or t_end < 6.0 * t_unload:
        return None
    return min(t_end, 2.0 * t_unload + 5.0), t_end


def time_axes(fig_w: float, fig_h: float, windows):
    """A figure with one time panel, or two side by side when windows is given.

    Parameters
    ----------
    fig_w, fig_h : float
        The size of one panel's figure (inches); two panels widen it.
    windows : tuple of float or None
        time_windows.

    Returns
    -------
    fig : matplotlib Figure
    axs : list of matplotlib Axes
    """
    if windows is None:
        fig, ax = plt.subplots(figsize=(fig_w, fig_h), constrained_layout=True)
        return fig, [ax]
    fig, axs = plt.subplots(1, 2, figsize=(fig_w * 1.55, fig_h), constrained_layout=True,
                            gridspec_kw={"width_ratios": [1.0, 1.0]})
    return fig, list(axs)


def finish_time_axes(axs, windows, t):
    """Time limits, labels and titles of the time panels (the second one symmetric-log).

    Parameters
    ----------
    axs : list of matplotlib Axes
        time_axes' panels.
    windows : tuple of float or None
        time_windows.
    t : ndarray
        The rows' times (s).
    """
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

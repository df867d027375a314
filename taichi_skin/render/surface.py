"""The surface map of a field snapshot: u_z on the top surface, the quarter mirrored by its
two symmetry planes (or the ring lattice's u_z(r) revolved) to the full disc."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from .sections import contour_levels  # noqa: E402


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


def plot_uz_top(outdir, data, grid, snap, extent_mm) -> Path:
    """uz_top_<label>.png: u_z on the top surface over the full disc.

    Parameters
    ----------
    outdir : Path
        The output folder, where the PNG goes.
    data : dict
        The record as render_outputs reads it (time series, probes, layers, scene name).
    grid : Grid
        The lattice's structured indices.
    snap : dict
        One snapshot (record_readers.read_snapshots).
    extent_mm : float
        Half width of the view (mm).

    Returns
    -------
    Path
        The picture written.
    """
    uz = grid.node_plane_xy(snap["u_m"][:, 2]) * 1e3          # (nx+1, ny+1), x >= 0, y >= 0
    if grid.axisymmetric:
        X, Y, uf, how = _top_map_revolved(grid, uz[:, 0])
        y = grid.x * 1e3
    else:
        X, Y, uf, how = _top_map_mirrored(grid, uz)
        y = grid.y * 1e3
    x = grid.x * 1e3
    lv = contour_levels(float(np.nanmin(uz)), float(np.nanmax(uz)))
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

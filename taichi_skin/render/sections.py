"""Isovalue sections of a field snapshot: u_z on the symmetry section (or the ring lattice's
r-z section) and the mean Cauchy stress in the cells of the first row, each as a zoom on the
loaded zone beside the full depth, the layer interfaces and names at the side."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import BoundaryNorm  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402


class Grid:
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


def contour_levels(vmin, vmax, n=16, symmetric=False):
    """Round contour levels covering [vmin, vmax] (about n bands).

    Parameters
    ----------
    vmin, vmax : float
        The range (non-finite: 0 to 1).
    n : int
        About how many bands.
    symmetric : bool
        Levels symmetric about 0 (a signed stress).

    Returns
    -------
    ndarray
    """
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


@dataclass
class _Field:
    """What a section draws: V on the node grid (X, D) as filled isovalues, or, given
    cell_edges (x edges, depth edges), as cell values; surf: the deformed top (x, depth)."""
    V: np.ndarray
    levels: np.ndarray
    cmap: str
    label: str
    title: str
    X: np.ndarray | None = None
    D: np.ndarray | None = None
    surf: tuple | None = None
    cell_edges: tuple | None = None
    extend: str = "neither"
    note: str | None = None


def _section_figure(data, grid, field, zoom):
    """The field beside its loaded-zone zoom (zoom: x extent, depth in mm), layers labelled."""
    X, D, V, levels, cmap = field.X, field.D, field.V, field.levels, field.cmap
    surf, cell_edges, extend = field.surf, field.cell_edges, field.extend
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
    cb.set_label(field.label)
    fig.suptitle(field.title)
    if field.note:
        fig.text(0.005, -0.01, field.note, fontsize=7, color="0.3", ha="left", va="top")
    return fig


def _weighted_quantile(v, w, q):
    o = np.argsort(v)
    v, w = v[o], w[o]
    c = np.cumsum(w)
    return float(v[min(np.searchsorted(c, q * c[-1]), len(v) - 1)])


def _snapshot_title(data, what, snap):
    return f"{data['scene']}: {what}, {snap['label']} (t = {snap['t_s']:.4g} s)"


def plot_uz_section(outdir, data, grid, snap, zoom) -> Path:
    """uz_section_<label>.png: u_z on the section, the loaded zone beside the full depth,
    the deformed top surface dashed.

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
    zoom : tuple of float
        (x extent, depth) of the loaded-zone panel (mm).

    Returns
    -------
    Path
        The picture written.
    """
    uz = grid.node_plane_xz(snap["u_m"][:, 2]) * 1e3
    X = np.repeat(grid.x[:, None], grid.nz + 1, axis=1) * 1e3
    D = np.repeat(((grid.z_top - grid.z) * 1e3)[None, :], grid.nx + 1, axis=0)
    top = uz[:, -1]
    surf = (grid.x * 1e3, -top)
    lv = contour_levels(float(np.nanmin(uz)), float(np.nanmax(uz)))
    field = _Field(uz, lv, "viridis", "$u_z$ (mm), z up",
                   _snapshot_title(data, f"vertical displacement on {grid.section}", snap),
                   X=X, D=D, surf=surf, note="Fields on the undeformed coordinates; red dashed "
                   "line: deformed top surface (depth = -u_z); white lines: layer interfaces.")
    fig = _section_figure(data, grid, field, zoom)
    path = outdir / f"uz_section_{snap['stem']}.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_mean_stress_section(outdir, data, grid, snap, zoom) -> Path:
    """mean_stress_section_<label>.png: the mean Cauchy stress of the first cell row, the
    colour scale the area-weighted 99th percentile of |value| in the loaded zone.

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
    zoom : tuple of float
        (x extent, depth) of the loaded-zone panel (mm).

    Returns
    -------
    Path
        The picture written.
    """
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
    lv = contour_levels(-vmax, vmax, 16, symmetric=True)
    y_row = 0.5 * (grid.y[0] + grid.y[1]) * 1e3 if len(grid.y) > 1 else 0.0
    field = _Field(V, lv, "RdBu_r",
                   "Mean Cauchy stress $(\\sigma_{xx}+\\sigma_{yy}+\\sigma_{zz})/3$ (kPa), "
                   "compression < 0",
                   _snapshot_title(data, f"mean stress on {grid.section}", snap),
                   cell_edges=(xe, de), extend=extend,
                   note=f"Cell values of the first cell row along y (centre y = {y_row:.3g} mm), "
                        "undeformed coordinates; colour scale: area-weighted 99th percentile "
                        "of |value| in the loaded zone.")
    fig = _section_figure(data, grid, field, zoom)
    path = outdir / f"mean_stress_section_{snap['stem']}.png"
    fig.savefig(path)
    plt.close(fig)
    return path

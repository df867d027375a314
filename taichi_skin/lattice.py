"""Structured hexahedral lattice of the quarter REV (PHYSICS.md section 3).

Nodes sit on a tensor grid x_m (i) x y_m (j) x z_m (k); node id n = (i*(ny+1) + j)*(nz+1) + k,
so every vertical column of nodes is contiguous (the line preconditioner relies on it) and the
dof index is 3*n + d. The grid is layer-conforming in z, with nodes exactly at the probe depths,
and graded geometrically in x and y from fine cells at the jet axis to coarse ones far away.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# VTK hexahedron order of the 8 corners as (di, dj, dk) offsets
HEX_CORNERS = np.array([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0),
                        (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)], dtype=np.int64)


def geometric_spacing(length: float, n: int, first: float) -> np.ndarray:
    """Node coordinates 0..length with n cells, the first of size `first`, growing geometrically."""
    if n * first >= length:            # cannot grow: uniform cells
        return np.linspace(0.0, length, n + 1)
    lo, hi = 1.0 + 1e-12, 2.0
    while first * (hi ** n - 1) / (hi - 1) < length:
        hi *= 2.0
    for _ in range(200):               # bisection on the growth ratio q
        q = 0.5 * (lo + hi)
        if first * (q ** n - 1) / (q - 1) < length:
            lo = q
        else:
            hi = q
    sizes = first * q ** np.arange(n)
    x = np.concatenate([[0.0], np.cumsum(sizes)])
    x *= length / x[-1]
    return x


@dataclass
class Lattice:
    x_m: np.ndarray
    y_m: np.ndarray
    z_m: np.ndarray                    # increasing, bottom at 0, top surface at z_m[-1]
    cell_layer: np.ndarray             # layer index of each cell row k (0 = top layer)
    layer_names: list[str]
    probe_depth_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    probe_names: list[str] = field(default_factory=list)
    points_override: np.ndarray | None = None   # distorted reference coordinates (tests)

    # ---- sizes -------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        return len(self.x_m) - 1, len(self.y_m) - 1, len(self.z_m) - 1

    @property
    def node_shape(self) -> tuple[int, int, int]:
        nx, ny, nz = self.shape
        return nx + 1, ny + 1, nz + 1

    @property
    def n_nodes(self) -> int:
        return int(np.prod(self.node_shape))

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape))

    @property
    def n_dofs(self) -> int:
        return 3 * self.n_nodes

    @property
    def height_m(self) -> float:
        return float(self.z_m[-1])

    def node_id(self, i, j, k):
        _, ny1, nz1 = self.node_shape
        return (np.asarray(i) * ny1 + np.asarray(j)) * nz1 + np.asarray(k)

    # ---- geometry ----------------------------------------------------------------------
    @property
    def points(self) -> np.ndarray:
        if self.points_override is not None:
            return self.points_override
        X, Y, Z = np.meshgrid(self.x_m, self.y_m, self.z_m, indexing="ij")
        return np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)

    @property
    def hexes(self) -> np.ndarray:
        nx, ny, nz = self.shape
        I, J, K = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
        I, J, K = I.ravel(), J.ravel(), K.ravel()
        return np.stack([self.node_id(I + di, J + dj, K + dk) for di, dj, dk in HEX_CORNERS],
                        axis=1).astype(np.int64)

    @property
    def cell_layer_id(self) -> np.ndarray:
        nx, ny, nz = self.shape
        return np.tile(self.cell_layer, nx * ny)

    @property
    def top_faces(self) -> np.ndarray:
        """Quads of the top surface (n_faces, 4), counter-clockwise seen from above (+z)."""
        nx, ny, nz = self.shape
        I, J = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        I, J = I.ravel(), J.ravel()
        return np.stack([self.node_id(I, J, nz), self.node_id(I + 1, J, nz),
                         self.node_id(I + 1, J + 1, nz), self.node_id(I, J + 1, nz)], axis=1)

    @property
    def axis_nodes(self) -> np.ndarray:
        """Nodes on the jet axis x = y = 0, bottom to top."""
        return self.node_id(0, 0, np.arange(len(self.z_m)))

    @property
    def probe_nodes(self) -> np.ndarray:
        k = [int(np.argmin(np.abs((self.height_m - self.z_m) - d))) for d in self.probe_depth_m]
        return self.node_id(0, 0, np.array(k, dtype=np.int64))

    @property
    def top_node(self) -> int:
        return int(self.node_id(0, 0, len(self.z_m) - 1))

    def fixed_mask(self) -> np.ndarray:
        """(n_nodes, 3) bool: PHYSICS.md section 3 boundary conditions.

        Bottom fixed; symmetry planes x = 0 (u_x = 0) and y = 0 (u_y = 0); outer faces
        x = L and y = L carry zero horizontal displacement (u_x = u_y = 0)."""
        nx1, ny1, nz1 = self.node_shape
        m = np.zeros((nx1, ny1, nz1, 3), dtype=bool)
        m[:, :, 0, :] = True
        m[0, :, :, 0] = True
        m[:, 0, :, 1] = True
        m[-1, :, :, 0:2] = True
        m[:, -1, :, 0:2] = True
        return m.reshape(-1, 3)

    def to_meshio(self, point_data=None, cell_data=None):
        import meshio
        cd = {"layer_id": [self.cell_layer_id]}
        if cell_data:
            cd.update({k: [v] for k, v in cell_data.items()})
        return meshio.Mesh(self.points, [("hexahedron", self.hexes)],
                           point_data=point_data or {}, cell_data=cd)

    def describe(self) -> str:
        nx, ny, nz = self.shape
        return f"{nx}x{ny}x{nz} cells ({self.n_cells}), {self.n_nodes} nodes, {self.n_dofs} dofs"


def z_nodes_from_layers(thickness_m, cells_z, hy_growth=1.0) -> tuple[np.ndarray, np.ndarray]:
    """z coordinates (bottom = 0) and cell-row layer ids for layers listed top to bottom.

    Layers are uniform except the last (hypodermis) whose two halves are graded geometrically
    with ratio hy_growth away from its top interface, so that its mid-depth is a node."""
    depths = [0.0]
    layer_of_cell = []
    n_layers = len(thickness_m)
    for li, (h, n) in enumerate(zip(thickness_m, cells_z)):
        top = depths[-1]
        if li == n_layers - 1 and hy_growth != 1.0 and n >= 2:
            half = n // 2
            upper = geometric_spacing(h / 2, half, _first_cell(h / 2, half, hy_growth))
            lower = geometric_spacing(h / 2, n - half, _first_cell(h / 2, n - half, hy_growth) *
                                      hy_growth ** half)
            local = np.concatenate([upper, h / 2 + lower[1:]])
        else:
            local = np.linspace(0.0, h, n + 1)
        depths.extend(top + local[1:])
        layer_of_cell.extend([li] * n)
    depths = np.array(depths)
    z = depths[-1] - depths[::-1]               # bottom = 0, increasing upward
    cell_layer = np.array(layer_of_cell[::-1], dtype=np.int64)   # cell row k from the bottom
    return z, cell_layer


def _first_cell(length, n, q):
    return length * (q - 1) / (q ** n - 1) if q != 1.0 else length / n


def build_lattice(scene) -> Lattice:
    """The lattice of a scene (uses the scene's own z node depths so probes sit on nodes)."""
    from .scene import z_node_depths_m
    spec = scene.lattice
    Lx, Ly = scene.size_mm[0] * 1e-3, scene.size_mm[1] * 1e-3
    x = geometric_spacing(Lx, spec.nx, spec.dx0_mm * 1e-3)
    y = geometric_spacing(Ly, spec.ny, spec.dx0_mm * 1e-3)
    depth = np.asarray(z_node_depths_m(scene))
    z = depth[-1] - depth[::-1]
    cells = [lay.cells for lay in scene.layers]
    bounds = np.cumsum([0] + cells)
    layer_of_row_from_top = np.concatenate([[li] * n for li, n in enumerate(cells)])
    cell_layer = layer_of_row_from_top[::-1].astype(np.int64)
    assert bounds[-1] == len(z) - 1
    return Lattice(x, y, z, cell_layer, [lay.name for lay in scene.layers],
                   np.asarray(scene.probes.depth_mm) * 1e-3, list(scene.probes.names))

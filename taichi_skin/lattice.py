"""The lattices of the REV (docs/physics.md section 3): the 3-D quarter and the axisymmetric ring.

`Lattice` (geometry "quarter"): hexahedra on a tensor grid x_m (i) x y_m (j) x z_m (k); node id
n = (i*(ny+1) + j)*(nz+1) + k, so every vertical column of nodes is contiguous (the line
preconditioner relies on it) and the dof index is 3*n + d.
`RingLattice` (geometry "axisymmetric"): quadrilateral ring cells in (r, z) on r_m (i) x z_m (k);
node id n = i*(nz+1) + k; the dofs stay 3 per node, (u_r, u_theta, u_z) with u_theta = 0 held
fixed, so the solver, the multigrid (node shape (nr+1, 1, nz+1)) and the records see the same
layout as on the quarter.
Both are layer-conforming in z, with nodes exactly at the probe depths, and graded
geometrically from fine cells at the jet axis to coarse ones far away.

Elements talk to the solver through `element_nodes` (C, 8) and `element_gradients()`: 8 rows of
gradients per point. A ring cell has 4 real nodes; rows 4-7 are its hoop rows, (0, N_a / r, 0)
acting on the virtual displacement (0, u_r,a, 0), so that grad u + hoop = sum_a u_a (x) n_a
covers F_theta_theta = 1 + u_r / r with the hexahedron's algebra (`element_dofs` maps the hoop
rows' theta dof to the node's u_r and their other dofs to the fixed u_theta).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# VTK hexahedron order of the 8 corners as (di, dj, dk) offsets
HEX_CORNERS = np.array([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0),
                        (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)], dtype=np.int64)

# Gauss points of the 2x2x2 rule, then the centre point (index 8)
_G = 1.0 / np.sqrt(3.0)
XI = np.array([[(2 * di - 1) * _G, (2 * dj - 1) * _G, (2 * dk - 1) * _G]
               for di, dj, dk in HEX_CORNERS] + [[0.0, 0.0, 0.0]])


def shape_gradients_ref() -> np.ndarray:
    """dN_a/dxi at the 9 points: (9, 8, 3)."""
    s = 2.0 * HEX_CORNERS - 1.0                       # corner signs (8, 3)
    out = np.zeros((9, 8, 3))
    for g, (x, y, z) in enumerate(XI):
        for a in range(8):
            sx, sy, sz = s[a]
            out[g, a] = 0.125 * np.array([sx * (1 + sy * y) * (1 + sz * z),
                                          sy * (1 + sx * x) * (1 + sz * z),
                                          sz * (1 + sx * x) * (1 + sy * y)])
    return out


def geometric_spacing(length: float, n: int, first: float) -> np.ndarray:
    """Node coordinates 0..length with n cells, the first of size `first`, growing geometrically.

    Parameters
    ----------
    length : float
        Total length (m).
    n : int
        Number of cells.
    first : float
        Size of the first cell (m); uniform cells when n * first >= length.

    Returns
    -------
    numpy.ndarray
        n + 1 increasing coordinates (m), from 0 to `length`.
    """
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
    geometry = "quarter"
    cell_type = "hexahedron"
    points_per_cell = 8                          # Gauss points of the element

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
    def cells(self) -> np.ndarray:
        """The cells as meshio/VTK connectivity (here the hexahedra)."""
        return self.hexes

    @property
    def element_nodes(self) -> np.ndarray:
        """(C, 8) nodes whose displacements enter each element (the kernels' gather)."""
        return self.hexes

    def element_dofs(self) -> np.ndarray:
        """(C, 24) global dof of each element row and component (the tangent's scatter)."""
        return (3 * self.hexes[:, :, None] + np.arange(3)[None, None, :]).reshape(-1, 24)

    def element_displacements(self, u) -> np.ndarray:
        """(C, 8, 3) the displacements of the element rows, u (n_nodes, 3)."""
        return np.asarray(u)[self.hexes]

    def element_gradients(self, centre: bool = False):
        """grad_X N of the 8 rows at the 8 Gauss points, (C, 8, 8, 3), and the integration
        weights det(dX/dxi) there, (C, 8); centre=True: at the cell centre, (C, 8, 3)."""
        dN = shape_gradients_ref()
        Xe = self.points[self.hexes]                                 # (C, 8, 3)
        if centre:
            J = np.einsum("cai,aj->cij", Xe, dN[8])
            return np.einsum("aj,cji->cai", dN[8], np.linalg.inv(J))
        J = np.einsum("cai,gaj->cgij", Xe, dN[:8])                  # dX_i / dxi_j
        G = np.einsum("gaj,cgji->cgai", dN[:8], np.linalg.inv(J))   # dN/dX_i
        return G, np.linalg.det(J)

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
        """(n_nodes, 3) bool: docs/physics.md section 3 boundary conditions.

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
        return to_meshio(self, point_data, cell_data)

    def describe(self) -> str:
        nx, ny, nz = self.shape
        return f"{nx}x{ny}x{nz} cells ({self.n_cells}), {self.n_nodes} nodes, {self.n_dofs} dofs"


# corners of a ring cell in (r, z), counter-clockwise: (di, dk) offsets
QUAD_CORNERS = np.array([(0, 0), (1, 0), (1, 1), (0, 1)], dtype=np.int64)
_GQ = 1.0 / np.sqrt(3.0)
QUAD_GAUSS = np.array([(-_GQ, -_GQ), (_GQ, -_GQ), (_GQ, _GQ), (-_GQ, _GQ)])


@dataclass
class RingLattice:
    """Axisymmetric lattice: quadrilateral ring cells in (r, z) (module docstring). Forces,
    volumes and stiffness are per radian of revolution."""
    r_m: np.ndarray                    # radial node coordinates, 0 (the jet axis) .. radius
    z_m: np.ndarray
    cell_layer: np.ndarray
    layer_names: list[str]
    probe_depth_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    probe_names: list[str] = field(default_factory=list)
    points_override: np.ndarray | None = None   # distorted reference (r, 0, z) (tests)
    geometry = "axisymmetric"
    cell_type = "quad"
    points_per_cell = 4

    # ---- sizes (the quarter's names: x is r, y is the one ring) --------------------------
    @property
    def x_m(self) -> np.ndarray:
        return self.r_m

    @property
    def y_m(self) -> np.ndarray:
        return np.zeros(1)

    @property
    def shape(self) -> tuple[int, int, int]:
        return len(self.r_m) - 1, 1, len(self.z_m) - 1

    @property
    def node_shape(self) -> tuple[int, int, int]:
        return len(self.r_m), 1, len(self.z_m)

    @property
    def n_nodes(self) -> int:
        return len(self.r_m) * len(self.z_m)

    @property
    def n_cells(self) -> int:
        return (len(self.r_m) - 1) * (len(self.z_m) - 1)

    @property
    def n_dofs(self) -> int:
        return 3 * self.n_nodes

    @property
    def height_m(self) -> float:
        return float(self.z_m[-1])

    def node_id(self, i, k):
        return np.asarray(i) * len(self.z_m) + np.asarray(k)

    # ---- geometry ----------------------------------------------------------------------
    @property
    def points(self) -> np.ndarray:
        """(n_nodes, 3) reference coordinates (r, 0, z)."""
        if self.points_override is not None:
            return self.points_override
        R, Z = np.meshgrid(self.r_m, self.z_m, indexing="ij")
        return np.stack([R.ravel(), np.zeros(R.size), Z.ravel()], axis=1)

    @property
    def cells(self) -> np.ndarray:
        """(C, 4) quads of the r-z section, counter-clockwise; cell id c = i*nz + k."""
        nr, nz = len(self.r_m) - 1, len(self.z_m) - 1
        I, K = np.meshgrid(np.arange(nr), np.arange(nz), indexing="ij")
        I, K = I.ravel(), K.ravel()
        return np.stack([self.node_id(I + di, K + dk) for di, dk in QUAD_CORNERS],
                        axis=1).astype(np.int64)

    hexes = cells                      # the records' and renderers' name for the cells

    @property
    def element_nodes(self) -> np.ndarray:
        """(C, 8): the 4 corners, then the same 4 for the hoop rows."""
        q = self.cells
        return np.concatenate([q, q], axis=1)

    def element_dofs(self) -> np.ndarray:
        """(C, 24): real rows on (u_r, u_theta, u_z); a hoop row's theta component on the
        node's u_r, its r and z components on the node's fixed u_theta (dropped)."""
        q = self.cells
        real = 3 * q[:, :, None] + np.arange(3)[None, None, :]
        hoop = 3 * q[:, :, None] + np.array([1, 0, 1])[None, None, :]
        return np.concatenate([real, hoop], axis=1).reshape(-1, 24)

    def element_displacements(self, u) -> np.ndarray:
        """(C, 8, 3): corner displacements, then the hoop rows' (0, u_r, 0)."""
        ue = np.asarray(u)[self.cells]
        hoop = np.zeros_like(ue)
        hoop[:, :, 1] = ue[:, :, 0]
        return np.concatenate([ue, hoop], axis=1)

    def element_gradients(self, centre: bool = False):
        """The 8 rows (dN/dr, 0, dN/dz) and (0, N/r, 0) at the 4 Gauss points, (C, 4, 8, 3),
        and the weights r det(d(r,z)/dxi) there (per radian), (C, 4); centre=True: the rows
        at the cell centre, (C, 8, 3)."""
        Xe = self.points[self.cells][:, :, [0, 2]]                  # (C, 4, 2) corners (r, z)
        s = 2.0 * QUAD_CORNERS - 1.0
        pts = np.zeros((1, 2)) if centre else QUAD_GAUSS
        C, P = Xe.shape[0], len(pts)
        G = np.zeros((C, P, 8, 3))
        w = np.zeros((C, P))
        for g, (xi, eta) in enumerate(pts):
            N = 0.25 * (1 + s[:, 0] * xi) * (1 + s[:, 1] * eta)
            dN = np.stack([0.25 * s[:, 0] * (1 + s[:, 1] * eta),
                           0.25 * s[:, 1] * (1 + s[:, 0] * xi)], axis=1)   # (4, 2) d/dxi
            J = np.einsum("cai,aj->cij", Xe, dN)                     # d(r,z)_i / dxi_j
            dNx = np.einsum("aj,cji->cai", dN, np.linalg.inv(J))    # (C, 4, 2)
            r = Xe[:, :, 0] @ N                                      # (C,) > 0 off the axis
            G[:, g, :4, 0], G[:, g, :4, 2] = dNx[..., 0], dNx[..., 1]
            G[:, g, 4:, 1] = N[None, :] / r[:, None]
            w[:, g] = r * np.linalg.det(J)
        return G[:, 0] if centre else (G, w)

    @property
    def cell_layer_id(self) -> np.ndarray:
        return np.tile(self.cell_layer, len(self.r_m) - 1)

    @property
    def top_edges(self) -> np.ndarray:
        """(nr, 2) node pairs of the top surface, from the axis outwards."""
        i = np.arange(len(self.r_m) - 1)
        k = len(self.z_m) - 1
        return np.stack([self.node_id(i, k), self.node_id(i + 1, k)], axis=1)

    @property
    def axis_nodes(self) -> np.ndarray:
        return self.node_id(0, np.arange(len(self.z_m)))

    @property
    def probe_nodes(self) -> np.ndarray:
        k = [int(np.argmin(np.abs((self.height_m - self.z_m) - d))) for d in self.probe_depth_m]
        return self.node_id(0, np.array(k, dtype=np.int64))

    @property
    def top_node(self) -> int:
        return int(self.node_id(0, len(self.z_m) - 1))

    def fixed_mask(self) -> np.ndarray:
        """(n_nodes, 3) bool: bottom fixed; u_r = 0 on the axis and on the outer rim (the
        quarter's lateral supports); u_theta = 0 everywhere (no torsion)."""
        m = np.zeros((len(self.r_m), len(self.z_m), 3), dtype=bool)
        m[:, 0, :] = True
        m[0, :, 0] = True
        m[-1, :, 0] = True
        m[:, :, 1] = True
        return m.reshape(-1, 3)

    def to_meshio(self, point_data=None, cell_data=None):
        return to_meshio(self, point_data, cell_data)

    def describe(self) -> str:
        nr, _, nz = self.shape
        return (f"axisymmetric {nr}x{nz} ring cells ({self.n_cells}), {self.n_nodes} nodes, "
                f"{2 * self.n_nodes} dofs (u_r, u_z)")


def to_meshio(lattice, point_data=None, cell_data=None):
    """A lattice as a meshio.Mesh of its cells, with layer_id and any cell_data.

    Parameters
    ----------
    lattice : Lattice or RingLattice
        The mesh (points in m).
    point_data : dict or None
        Arrays per node, by name.
    cell_data : dict or None
        Arrays per cell, by name (layer_id is always added).

    Returns
    -------
    meshio.Mesh
        The mesh of the lattice's cells.
    """
    import meshio
    cd = {"layer_id": [lattice.cell_layer_id]}
    if cell_data:
        cd.update({k: [v] for k, v in cell_data.items()})
    return meshio.Mesh(lattice.points, [(lattice.cell_type, lattice.cells)],
                       point_data=point_data or {}, cell_data=cd)


def build_lattice(scene) -> Lattice | RingLattice:
    """The lattice of a scene (uses the scene's own z node depths so probes sit on nodes):
    the quarter box, or for geometry "axisymmetric" the ring lattice of radius size_mm[0].

    Parameters
    ----------
    scene : Scene
        The scene: size_mm, lattice (nx, ny, dx0_mm), layers (cells per layer), geometry and
        probes (depth_mm, names).

    Returns
    -------
    Lattice or RingLattice
        The mesh, coordinates in m, z up with the top surface at the largest z.
    """
    from .scene_schema import z_node_depths_m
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
    if scene.geometry == "axisymmetric":
        return RingLattice(x, z, cell_layer, [lay.name for lay in scene.layers],
                           np.asarray(scene.probes.depth_mm) * 1e-3, list(scene.probes.names))
    return Lattice(x, y, z, cell_layer, [lay.name for lay in scene.layers],
                   np.asarray(scene.probes.depth_mm) * 1e-3, list(scene.probes.names))

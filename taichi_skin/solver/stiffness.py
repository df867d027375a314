"""Assembled small-strain stiffness of the lattice (docs/physics.md section 6: the preconditioner).

Same element as the kernels, linearised at u = 0: deviatoric 2 G dev(eps) at the 8 Gauss
points, mean-dilatation volumetric K (div u)_bar^2 V. The moduli are the step's effective ones
(G_inf + G1 g(dt/tau_d), K_inf + K1 g(dt/tau_v), g(x) = (1 - e^-x)/x), the tangent of the
exponential integrator at the start of a step.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..zener import step_factors


def element_gradients(lattice):
    """grad_X N of the element rows at the Gauss points (n_cells, n_gp, 8, 3) and the
    integration weights (n_cells, n_gp): the lattice's own (hexahedron or ring cell).

    Parameters
    ----------
    lattice : Lattice or RingLattice
        The mesh (coordinates in m).

    Returns
    -------
    G : numpy.ndarray
        (n_cells, n_gp, 8, 3) shape-function gradients (1/m).
    detJ : numpy.ndarray
        (n_cells, n_gp) integration weights (m^3; per radian on the ring lattice).
    """
    return lattice.element_gradients()


def effective_moduli(G_inf, K_inf, G1, K1, tau_d, tau_v, dt):
    """Per-layer moduli of one implicit step of the exponential integrator (docs/physics.md 5).

    Parameters
    ----------
    G_inf, K_inf : array_like
        Shear and bulk moduli of the elastic branch per layer (Pa).
    G1, K1 : array_like
        Shear and bulk moduli of the Maxwell branch per layer (Pa).
    tau_d, tau_v : array_like
        Deviatoric and volumetric relaxation times per layer (s); inf: no relaxation.
    dt : float
        Step size (s).

    Returns
    -------
    G, K : numpy.ndarray
        Effective shear and bulk moduli per layer (Pa).
    """
    def g(tau):
        return step_factors(dt, tau)[1]
    return np.asarray(G_inf) + np.asarray(G1) * g(tau_d), \
        np.asarray(K_inf) + np.asarray(K1) * g(tau_v)


def _geometry(lattice, cache):
    if "G" not in cache:
        G, detJ = element_gradients(lattice)
        cache["G"], cache["detJ"] = G, detJ
        dofs = lattice.element_dofs()
        cache["rows"] = np.repeat(dofs, 24, axis=1).ravel()
        cache["cols"] = np.tile(dofs, (1, 24)).ravel()
    return cache["G"], cache["detJ"]


def assemble(lattice, G_cell, K_cell, cache=None, u=None, S_cell=None, chunk=2048):
    """Global tangent (n_dofs, n_dofs) CSR for cell moduli G_cell, K_cell (n_cells,).

    With u (n_nodes, 3) the total-Lagrangian tangent at that state: material part on
    delta E = sym(F^T grad delta u), plus the initial-stress part grad N_a . S grad N_b with
    the cell 2nd Piola-Kirchhoff stress S_cell (n_cells, 3, 3). It matters here: the
    stretched stratum corneum is a membrane whose stiffness comes from its tension.
    Cells go in chunks so that the per-cell temporaries stay in cache.

    Parameters
    ----------
    lattice : Lattice or RingLattice
        The mesh (coordinates in m).
    G_cell, K_cell : numpy.ndarray
        (n_cells,) effective shear and bulk moduli (Pa).
    cache : dict or None
        Geometry and CSR pattern kept between calls on the same lattice; None: a new one.
    u : numpy.ndarray or None
        (n_nodes, 3) displacement (m) to linearise at; None: u = 0.
    S_cell : numpy.ndarray or None
        (n_cells, 3, 3) 2nd Piola-Kirchhoff stress (Pa) of the initial-stress part; None: none.
    chunk : int
        Cells per chunk of the numpy path.

    Returns
    -------
    K : scipy.sparse.csr_matrix
        (n_dofs, n_dofs) tangent (N/m).
    cache : dict
        The cache, filled.
    """
    cache = {} if cache is None else cache
    G, detJ = _geometry(lattice, cache)
    C = G.shape[0]
    ue = None if u is None else lattice.element_displacements(u)    # (C, 8, 3)
    data = np.empty((C, 24, 24))
    if _taichi_ready():
        _element_tangents_taichi(G, detJ, G_cell, K_cell, ue, S_cell, data)
    else:
        for c0 in range(0, C, chunk):
            sl = slice(c0, min(c0 + chunk, C))
            data[sl] = _element_tangents(G[sl], detJ[sl], G_cell[sl], K_cell[sl],
                                         None if ue is None else ue[sl],
                                         None if S_cell is None else S_cell[sl])
    n = lattice.n_dofs
    if "csr_of" not in cache:           # the CSR pattern and where each entry goes, once
        rows, cols = cache["rows"], cache["cols"]
        pattern = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
        pattern.sum_duplicates()        # sorted, unique: the entries' keys ascend
        keys = np.repeat(np.arange(n, dtype=np.int64), np.diff(pattern.indptr)) * n \
            + pattern.indices
        cache["csr_of"] = np.searchsorted(keys, rows.astype(np.int64) * n + cols)
        cache["indices"] = pattern.indices.astype(np.int32)
        cache["indptr"] = pattern.indptr.astype(np.int32)
    vals = np.bincount(cache["csr_of"], weights=data.ravel(), minlength=cache["indices"].size)
    K = sp.csr_matrix((vals, cache["indices"].copy(), cache["indptr"].copy()), shape=(n, n))
    return K, cache


def _taichi_ready() -> bool:
    """The Taichi element tangents once the runtime is up (a simulation started it); the
    numpy ones otherwise (standalone use, and the reference in the tests)."""
    from .runtime import info
    return bool(info())


def _element_tangents_taichi(G, detJ, G_cell, K_cell, ue, S_cell, out):
    """The element tangents by the Taichi kernel (stiffness_kernels, ~10x the numpy ones)."""
    from .stiffness_kernels import element_tangents
    f = lambda a: np.ascontiguousarray(a, dtype=np.float64)            # noqa: E731
    dummy = np.zeros((1, 1, 3))
    element_tangents(f(G), f(detJ), f(G_cell), f(K_cell),
                     dummy if ue is None else f(ue), dummy if S_cell is None else f(S_cell),
                     ue is not None, S_cell is not None, out)


def _element_tangents(G, detJ, G_cell, K_cell, ue, S_cell):
    """(C, 24, 24) element tangents of one chunk of cells (see assemble): the numpy
    reference of stiffness_kernels.element_tangents."""
    C = G.shape[0]
    I3 = np.eye(3)
    Kd = np.zeros((C, 24, 24))
    Kg = np.zeros((C, 24, 24))
    bbar = np.zeros((C, 24))
    for g in range(G.shape[1]):
        Bg = G[:, g]                                                # (C, 8, 3)
        w = detJ[:, g]
        F = np.broadcast_to(I3, (C, 3, 3)) if ue is None else \
            I3 + np.einsum("cai,caj->cij", ue, Bg)
        # delta E_kl for a unit displacement of node a along i: 1/2 (F_ik N_a,l + F_il N_a,k)
        FN = F[:, None, :, :, None] * Bg[:, :, None, None, :]
        E = 0.5 * (FN + FN.transpose(0, 1, 2, 4, 3))
        tr = E[..., 0, 0] + E[..., 1, 1] + E[..., 2, 2]
        Edev = E - tr[..., None, None] * I3 / 3.0
        # 2 G Edev : E summed over k, l, as batched (24 x 9) (9 x 24) products
        Kd += 2.0 * np.matmul((Edev * w[:, None, None, None, None]).reshape(C, 24, 9),
                              E.reshape(C, 24, 9).transpose(0, 2, 1))
        bbar += (tr * w[:, None, None]).reshape(C, 24)
        if S_cell is not None:
            gSg = np.matmul(np.matmul(Bg, S_cell), Bg.transpose(0, 2, 1)) * w[:, None, None]
            Kg5 = Kg.reshape(C, 8, 3, 8, 3)
            for i in range(3):
                Kg5[:, :, i, :, i] += gSg
    V = detJ.sum(axis=1)
    Kv = np.einsum("ca,cb,c->cab", bbar, bbar, 1.0 / V)
    return G_cell[:, None, None] * Kd + K_cell[:, None, None] * Kv + Kg


def second_piola(lattice, u, cauchy6, cache):
    """Tensile part of the cell 2nd Piola-Kirchhoff stress S = J F^-1 sigma F^-T.

    Parameters
    ----------
    lattice : Lattice or RingLattice
        The mesh (coordinates in m).
    u : numpy.ndarray
        (n_nodes, 3) displacement (m).
    cauchy6 : numpy.ndarray
        (n_cells, 6) Cauchy stress in Voigt order xx, yy, zz, yz, xz, xy (Pa).
    cache : dict
        The assembly cache (not used here).

    Returns
    -------
    numpy.ndarray
        (n_cells, 3, 3) S with its negative eigenvalues set to 0 (Pa).
    """
    Gc = lattice.element_gradients(centre=True)                     # (C, 8, 3)
    F = np.eye(3) + np.einsum("cai,caj->cij", lattice.element_displacements(u), Gc)
    s = cauchy6
    sig = np.stack([np.stack([s[:, 0], s[:, 5], s[:, 4]], -1),
                    np.stack([s[:, 5], s[:, 1], s[:, 3]], -1),
                    np.stack([s[:, 4], s[:, 3], s[:, 2]], -1)], 1)
    Fi = np.linalg.inv(F)
    S = np.linalg.det(F)[:, None, None] * Fi @ sig @ Fi.transpose(0, 2, 1)
    # keep the tensile part only: the preconditioner must stay SPD (a compressed stratum
    # corneum softens the true tangent; the dynamic relaxation handles that, not M)
    w, V = np.linalg.eigh(0.5 * (S + S.transpose(0, 2, 1)))
    return np.einsum("cij,cj,ckj->cik", V, np.maximum(w, 0.0), V)


def apply_dirichlet(K, fixed):
    """Zero rows and columns of fixed dofs, unit diagonal (homogeneous Dirichlet).

    Parameters
    ----------
    K : scipy.sparse matrix
        (n_dofs, n_dofs) stiffness.
    fixed : numpy.ndarray of bool
        Fixed dofs, any shape with n_dofs entries.

    Returns
    -------
    scipy.sparse.csr_matrix
        The constrained matrix.
    """
    free = (~fixed.ravel()).astype(float)
    D = sp.diags(free)
    return (D @ K @ D + sp.diags(1.0 - free)).tocsr()

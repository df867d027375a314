"""Fictitious-mass preconditioners of the dynamic relaxation (PHYSICS.md section 6).

Each is one replaceable object with `apply(R) -> Z` (R, Z: (n_dofs, m), m ensemble members):
- `Diagonal`: per-dof (Jacobi) masses, the classical DR choice; does not converge on skin.
- `ZLine`: one block per vertical column of nodes (the lattice keeps them contiguous), solved
  exactly: the "line mass" that removes the 10 um stratum-corneum stiffness from the spectrum.
- `Multigrid`: one symmetric V-cycle with 4-colour z-line Gauss-Seidel smoothing and x-y
  semi-coarsening (coarsen x and y by 2, keep every z plane), Galerkin coarse operators and a
  direct solve on the coarsest level. Nearly mesh-independent iteration counts.
All three are symmetric positive definite for an SPD stiffness, as the momentum method needs.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

NAMES = ("diagonal", "line", "multigrid")


class Diagonal:
    name = "diagonal"

    def __init__(self, A, **_):
        self.inv = 1.0 / A.diagonal()

    def apply(self, R):
        return R * self.inv[:, None]


def _column_blocks(A, line_dofs):
    """Block-diagonal part of A over consecutive blocks of `line_dofs` dofs."""
    A = A.tocoo()
    keep = (A.row // line_dofs) == (A.col // line_dofs)
    return sp.csc_matrix((A.data[keep], (A.row[keep], A.col[keep])), shape=A.shape)


class _BandedSPD:
    """Cholesky of a symmetric banded matrix (the z-lines: 3 dofs per node, neighbours k +- 1,
    so half-bandwidth 5), solved by LAPACK's banded routines: O(n) per solve."""

    def __init__(self, M):
        import scipy.linalg as sla
        M = sp.triu(sp.csr_matrix(M)).tocoo()
        u = int((M.col - M.row).max()) if M.nnz else 0
        ab = np.zeros((u + 1, M.shape[0]))
        ab[u + M.row - M.col, M.col] = M.data
        self._solve = sla.cho_solve_banded
        self.cb = (sla.cholesky_banded(ab, lower=False, check_finite=False), False)

    def solve(self, b):
        return self._solve(self.cb, b, check_finite=False)


def _lu(M):
    return _BandedSPD(M)


class ZLine:
    """Exact z-column block Jacobi (the 'line mass')."""
    name = "line"

    def __init__(self, A, node_shape, **_):
        nz1 = node_shape[2]
        self.lu = _lu(_column_blocks(A, 3 * nz1))

    def apply(self, R):
        return self.lu.solve(np.asfortranarray(R))


class _Level:
    """One multigrid level: operator and its 4-colour z-line Gauss-Seidel smoother."""

    def __init__(self, A, node_shape):
        self.A = A.tocsr()
        nx1, ny1, nz1 = node_shape
        line = 3 * nz1
        I, J = np.meshgrid(np.arange(nx1), np.arange(ny1), indexing="ij")
        colour_of_line = ((I % 2) * 2 + (J % 2)).ravel()
        dof_line = np.arange(A.shape[0]) // line
        self.sets, self.rows, self.lus = [], [], []
        for c in range(4):
            S = np.flatnonzero(colour_of_line[dof_line] == c)
            if S.size == 0:
                continue
            self.sets.append(S)
            self.rows.append(self.A[S])
            self.lus.append(_lu(self.A[S][:, S]))     # block diagonal: same-colour lines
                                                      # share no cell

    def smooth(self, x, b, order):
        for c in order:
            S = self.sets[c]
            x[S] += self.lus[c].solve(np.asfortranarray(b[S] - self.rows[c] @ x))
        return x


def _interpolation_1d(coords):
    """Linear interpolation from every other node (plus the last) to all nodes."""
    n = len(coords)
    keep = sorted(set(range(0, n, 2)) | {n - 1})
    rows, cols, vals = [], [], []
    for ci, fi in enumerate(keep):
        rows.append(fi); cols.append(ci); vals.append(1.0)
    for fi in range(n):
        if fi in keep:
            continue
        cr = np.searchsorted(keep, fi)
        l, r = keep[cr - 1], keep[cr]
        w = (coords[fi] - coords[l]) / (coords[r] - coords[l])
        rows += [fi, fi]; cols += [cr - 1, cr]; vals += [1.0 - w, w]
    return sp.csr_matrix((vals, (rows, cols)), shape=(n, len(keep))), np.array(keep)


class Multigrid:
    """Symmetric V-cycle, z-line smoothing, x-y semi-coarsening (PHYSICS.md section 6)."""
    name = "multigrid"

    def __init__(self, A, node_shape, coords_xy, fixed, coarse_dofs=6000, sweeps=1, **_):
        self.sweeps = sweeps
        self.levels, self.P = [], []
        xs, ys = coords_xy
        fixed = fixed.reshape(node_shape + (3,))
        A = A.tocsr()
        while True:
            self.levels.append(_Level(A, node_shape))
            nx1, ny1, nz1 = node_shape
            if A.shape[0] <= coarse_dofs or (nx1 <= 3 and ny1 <= 3):
                break
            Px, kx = _interpolation_1d(xs)
            Py, ky = _interpolation_1d(ys)
            P = sp.kron(Px, sp.kron(Py, sp.identity(3 * nz1))).tocsr()
            fixed_c = fixed[np.ix_(kx, ky)]
            Df = sp.diags((~fixed.ravel()).astype(float))
            Dc = sp.diags((~fixed_c.ravel()).astype(float))
            P = (Df @ P @ Dc).tocsr()                 # no interpolation into fixed dofs
            Ac = (P.T @ A @ P).tocsr()
            Ac = Ac + sp.diags(fixed_c.ravel().astype(float))   # unit rows for fixed coarse dofs
            self.P.append(P)
            A, fixed, xs, ys = Ac, fixed_c, xs[kx], ys[ky]
            node_shape = (len(kx), len(ky), nz1)
        self.coarse = spla.splu(sp.csc_matrix(self.levels[-1].A), permc_spec="MMD_AT_PLUS_A")

    def _vcycle(self, l, b):
        if l == len(self.levels) - 1:
            return self.coarse.solve(np.asfortranarray(b))
        lev = self.levels[l]
        x = np.zeros_like(b)
        for _ in range(self.sweeps):
            lev.smooth(x, b, range(len(lev.sets)))
        r = b - lev.A @ x
        x += self.P[l] @ self._vcycle(l + 1, self.P[l].T @ r)
        for _ in range(self.sweeps):
            lev.smooth(x, b, reversed(range(len(lev.sets))))
        return x

    def apply(self, R):
        return self._vcycle(0, np.ascontiguousarray(R))

    def describe(self):
        return " -> ".join(str(lev.A.shape[0]) for lev in self.levels) + " dofs"


class PerMember:
    """One preconditioner per group of ensemble members whose moduli differ too much to share
    one (a homogeneous slab beside a layered skin); `apply_members(R, idx)` routes the columns
    of the members idx to their group's preconditioner."""
    name = "per-member"

    def __init__(self, precs, group_of):
        self.precs, self.group_of = precs, np.asarray(group_of)

    def apply_members(self, R, idx):
        Z = np.empty_like(R)
        groups = self.group_of[idx]
        for g in np.unique(groups):
            cols = np.flatnonzero(groups == g)
            Z[:, cols] = self.precs[g].apply(R[:, cols])
        return Z

    def apply(self, R):
        if R.shape[1] != self.group_of.size:
            raise ValueError("PerMember.apply: one column per member expected")
        return self.apply_members(R, np.arange(R.shape[1]))

    def describe(self):
        return f"{len(self.precs)} groups: " + "; ".join(
            getattr(M, "describe", lambda: M.name)() for M in self.precs)


def build(name, A, lattice, fixed):
    if name == "diagonal":
        return Diagonal(A)
    if name == "line":
        return ZLine(A, lattice.node_shape)
    if name == "multigrid":
        return Multigrid(A, lattice.node_shape, (lattice.x_m, lattice.y_m), fixed)
    raise ValueError(f"solver.preconditioner: unknown {name!r}; allowed: {', '.join(NAMES)}")


def lanczos_extremes(A, M, b, iters=30):
    """Extreme eigenvalues of M^-1 A from the Lanczos tridiagonal of preconditioned CG on
    A x = b (b: (n, m) -> one estimate per column)."""
    m = b.shape[1]
    x = np.zeros_like(b)
    r = b.copy()
    z = M.apply(r)
    p = z.copy()
    rz = np.einsum("ij,ij->j", r, z)
    alphas, betas = [], []
    for _ in range(iters):
        Ap = A @ p
        pAp = np.einsum("ij,ij->j", p, Ap)
        alpha = rz / pAp
        x += alpha * p
        r -= alpha * Ap
        z = M.apply(r)
        rz_new = np.einsum("ij,ij->j", r, z)
        beta = rz_new / rz
        alphas.append(alpha); betas.append(beta)
        rz = rz_new
        p = z + beta * p
        if np.all(np.sqrt(np.abs(rz)) < 1e-14 * np.sqrt(np.abs(np.einsum("ij,ij->j", b, b)))):
            break
    lo, hi = np.zeros(m), np.zeros(m)
    for j in range(m):
        k = len(alphas)
        T = np.zeros((k, k))
        for i in range(k):
            T[i, i] = 1.0 / alphas[i][j] + (betas[i - 1][j] / alphas[i - 1][j] if i else 0.0)
            if i + 1 < k:
                T[i, i + 1] = T[i + 1, i] = np.sqrt(abs(betas[i][j])) / alphas[i][j]
        ev = np.linalg.eigvalsh(T)
        lo[j], hi[j] = ev[0], ev[-1]
    return lo, hi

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
    so half-bandwidth 5), solved by LAPACK's banded routines: O(n) per solve (dpbtrs called
    directly: the scipy wrapper's checks cost more than the solve on these sizes)."""

    def __init__(self, M):
        import scipy.linalg as sla
        from scipy.linalg import lapack
        M = sp.triu(sp.csr_matrix(M)).tocoo()
        u = int((M.col - M.row).max()) if M.nnz else 0
        ab = np.zeros((u + 1, M.shape[0]))
        ab[u + M.row - M.col, M.col] = M.data
        self.cb = np.asfortranarray(sla.cholesky_banded(ab, lower=False, check_finite=False))
        self._pbtrs = lapack.dpbtrs

    def solve(self, b, overwrite=False):
        b = np.asarray(b, dtype=np.float64)
        vec = b.ndim == 1
        x, info = self._pbtrs(self.cb, b[:, None] if vec else b, overwrite_b=int(overwrite))
        if info != 0:
            raise np.linalg.LinAlgError(f"banded line solve failed (info {info})")
        return x[:, 0] if vec else x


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
        self.A, self.node_shape = A.tocsr(), node_shape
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
            x[S] += self.lus[c].solve(np.asfortranarray(b[S] - self.rows[c] @ x), True)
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
    """Symmetric V-cycle, z-line smoothing, x-y semi-coarsening (PHYSICS.md section 6).

    backend "taichi" runs the cycle as Taichi kernels (mg_kernels: parallel over lines and
    members, on the CPU threads or the GPU, no host round trip); "host" runs it with scipy
    (single-threaded sparse products, LAPACK banded line solves). Both coarsen x-y down to at
    most `coarse_dofs` (default 1200) or 3 x 3 lines; the coarsest level is solved exactly
    with its precomputed inverse (sparse LU on the host if it has over 3000 dofs)."""
    name = "multigrid"

    def __init__(self, A, node_shape, coords_xy, fixed, coarse_dofs=None, sweeps=1,
                 backend="taichi", **_):
        if backend not in ("taichi", "host"):
            raise ValueError(f"multigrid backend {backend!r}; allowed: taichi, host")
        self.sweeps, self.backend = sweeps, backend
        coarse_dofs = coarse_dofs or 1200
        self.levels, self.P = [], []
        xs, ys = coords_xy
        fixed = fixed.reshape(node_shape + (3,))
        A = A.tocsr()
        self.line_dofs = 3 * node_shape[2]
        while True:
            self.levels.append(_Level(A, node_shape) if backend == "host" else
                               _LineColours(A, node_shape))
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
        coarsest = sp.csc_matrix(self.levels[-1].A)
        if backend == "taichi" and coarsest.shape[0] <= 3000:
            self.device = _DeviceCycle(self)
        else:
            self.device = None
            # a few hundred dofs: the inverse (one BLAS product, fast for many members);
            # larger (a very tall lattice): sparse LU
            self.coarse_inv = (np.linalg.inv(coarsest.toarray())
                               if coarsest.shape[0] <= 3000 else None)
            if self.coarse_inv is None:
                self.coarse = spla.splu(coarsest, permc_spec="MMD_AT_PLUS_A")
            if backend == "taichi":                   # a very tall lattice: host fallback
                self.levels = [_Level(lev.A, lev.node_shape) for lev in self.levels]

    def _vcycle(self, l, b):
        if l == len(self.levels) - 1:
            if self.coarse_inv is not None:
                return self.coarse_inv @ b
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
        if self.device is not None:
            return self.device.apply(R)
        return self._vcycle(0, np.ascontiguousarray(R))

    def describe(self):
        where = "Taichi" if self.device is not None else "host"
        return " -> ".join(str(lev.A.shape[0]) for lev in self.levels) + f" dofs ({where})"


class _LineColours:
    """A level of the Taichi cycle: operator, node shape and the lines of each colour."""

    def __init__(self, A, node_shape):
        self.A, self.node_shape = A, node_shape
        nx1, ny1, _ = node_shape
        I, J = np.meshgrid(np.arange(nx1), np.arange(ny1), indexing="ij")
        colour = ((I % 2) * 2 + (J % 2)).ravel()
        self.colour_lines = [np.flatnonzero(colour == c).astype(np.int32) for c in range(4)
                             if np.any(colour == c)]


def _band_factor(A, line_dofs):
    """Banded Cholesky factors of all z-line blocks of A at once (the block-diagonal part
    factors block by block), as ub[d, s] = U[d - s, d]."""
    import scipy.linalg as sla
    from .mg_kernels import BAND
    M = sp.triu(_column_blocks(A, line_dofs)).tocoo()
    if M.nnz and int((M.col - M.row).max()) > BAND:
        raise ValueError("z-line blocks wider than the kernel band")
    n = A.shape[0]
    ab = np.zeros((BAND + 1, n))
    ab[BAND + M.row - M.col, M.col] = M.data
    U = sla.cholesky_banded(ab, lower=False, check_finite=False)
    return np.ascontiguousarray(U[::-1].T)            # ub[d, s] = ab[BAND - s, d]


class _DeviceCycle:
    """The V-cycle of a Multigrid hierarchy on Taichi ndarrays (mg_kernels)."""

    def __init__(self, mg):
        import taichi as ti
        self.ti, self.mg = ti, mg
        nd = lambda arr, dt: self._nd(np.ascontiguousarray(arr), dt)
        csr = lambda M: (nd(M.indptr.astype(np.int32), ti.i32),
                         nd(M.indices.astype(np.int32), ti.i32), nd(M.data, ti.f64))
        self.A = [csr(lev.A) for lev in mg.levels]
        self.ub = [nd(_band_factor(lev.A, mg.line_dofs), ti.f64) for lev in mg.levels[:-1]]
        self.lines, self.cuts = [], []
        for lev in mg.levels[:-1]:                    # lines sorted by colour, colour k in
            cl = (lev.colour_lines + [np.zeros(0, np.int32)] * 4)[:4]      # cuts[k]:cuts[k+1]
            self.lines.append(nd(np.concatenate(cl).astype(np.int32), ti.i32))
            self.cuts.append(tuple(int(c) for c in np.cumsum([0] + [len(c) for c in cl])))
        self.P = [csr(P) for P in mg.P]
        self.PT = [csr(P.T.tocsr()) for P in mg.P]
        self.Ainv = nd(np.linalg.inv(mg.levels[-1].A.toarray()), ti.f64)
        self.n = [lev.A.shape[0] for lev in mg.levels]
        self.work = {}

    def _nd(self, arr, dt):
        out = self.ti.ndarray(dt, arr.shape)
        out.from_numpy(arr)
        return out

    def vectors(self, m):
        if m not in self.work:
            mk = lambda n: self.ti.ndarray(self.ti.f64, (m, n))
            self.work[m] = [(mk(n), mk(n), mk(n)) for n in self.n]     # x, b, t per level
        return self.work[m]

    def apply(self, R):
        W = self.vectors(R.shape[1])
        W[0][1].from_numpy(np.ascontiguousarray(R.T, dtype=np.float64))
        self.cycle(R.shape[1])
        return W[0][0].to_numpy().T

    def all_rows(self, m):
        if ("act", m) not in self.work:
            self.work[("act", m)] = self._nd(np.ones(m, np.int32), self.ti.i32)
        return self.work[("act", m)]

    def cycle(self, m, act=None):
        """z = M^-1 r on the device: r in vectors(m)[0][1], z out in vectors(m)[0][0]; rows with
        act[j] = 0 untouched (act: an i32 ndarray of m, default all)."""
        from . import mg_kernels as mk
        W = self.vectors(m)
        act = self.all_rows(m) if act is None else act
        L = len(self.n) - 1
        for l in range(L):                                # down: smooth, restrict
            mk.down(*self.A[l], self.ub[l], self.lines[l], *self.cuts[l], self.mg.line_dofs,
                    *W[l], *self.PT[l], W[l + 1][1], self.mg.sweeps, act)
        mk.dense_solve(self.Ainv, W[L][1], W[L][0], act)
        for l in reversed(range(L)):                      # up: prolong, smooth
            mk.up(*self.A[l], self.ub[l], self.lines[l], *self.cuts[l], self.mg.line_dofs,
                  *W[l], *self.P[l], W[l + 1][0], self.mg.sweeps, act)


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


def build(name, A, lattice, fixed, backend="taichi", sweeps=1):
    if name == "diagonal":
        return Diagonal(A)
    if name == "line":
        return ZLine(A, lattice.node_shape)
    if name == "multigrid":
        return Multigrid(A, lattice.node_shape, (lattice.x_m, lattice.y_m), fixed,
                         backend=backend, sweeps=sweeps)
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

"""Fictitious-mass preconditioners of the dynamic relaxation (docs/physics.md section 6).

Each is one replaceable object with `apply(R) -> Z` (R, Z: (n_dofs, m), m ensemble members):
- `Diagonal`: per-dof (Jacobi) masses, the classical DR choice; does not converge on skin.
- `ZLine`: one block per vertical column of nodes (the lattice keeps them contiguous), solved
  exactly: the "line mass" that removes the 10 um stratum-corneum stiffness from the spectrum.
- `Direct`: the exact inverse (banded Cholesky), for the 2-D axisymmetric lattice;
- `Multigrid`: one symmetric V-cycle with 4-colour z-line Gauss-Seidel smoothing and x-y
  semi-coarsening (coarsen x and y by 2, keep every z plane), Galerkin coarse operators and a
  direct solve on the coarsest level. Nearly mesh-independent iteration counts.
All three are symmetric positive definite for an SPD stiffness, as the momentum method needs.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .runtime import on_cpu

NAMES = ("auto", "diagonal", "line", "multigrid", "direct")
# From this many members the host V-cycle runs as Taichi kernels on 4-member chunks
# (_ChunkCycle; measured on the coarse lattice, 2 cores: 8 members 25 ms against 47 ms
# with scipy, one member 24 ms against 8 ms)
CHUNK_MIN_MEMBERS = 2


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


try:                                      # scipy's C kernels for y += A x, called directly: the
    from scipy.sparse import _sparsetools as _spt   # operator's dispatch costs as much as a
except ImportError:                       # product on the small per-colour blocks
    _spt = None


class _Rows:
    """Rows r0:r1 of a CSR matrix as views of its arrays (no copy), for y += M x."""

    def __init__(self, M, r0, r1):
        p = M.indptr
        self.shape = (r1 - r0, M.shape[1])
        self.indptr = (p[r0:r1 + 1] - p[r0]).astype(p.dtype)
        self.indices, self.data = M.indices[p[r0]:p[r1]], M.data[p[r0]:p[r1]]

    def matvec_add(self, x, y):
        """y += M x (x, y C-contiguous, (n, m) or (n,): the C routine writes through ravel)."""
        if not (x.flags.c_contiguous and y.flags.c_contiguous):
            raise ValueError("_Rows.matvec_add: C-contiguous vectors expected")
        n, k = self.shape
        if _spt is None:
            y += sp.csr_matrix((self.data, self.indices, self.indptr), shape=self.shape) @ x
        elif x.ndim == 1 or x.shape[1] == 1:
            _spt.csr_matvec(n, k, self.indptr, self.indices, self.data, x.ravel(), y.ravel())
        else:
            _spt.csr_matvecs(n, k, x.shape[1], self.indptr, self.indices, self.data,
                             x.ravel(), y.ravel())


class _Level:
    """One multigrid level of the host cycle: operator and its 4-colour z-line Gauss-Seidel
    smoother. The dofs are renumbered colour by colour (`perm`), so that a colour is a slice
    of the level's vectors and its rows a slice of the operator: no gathers in the sweeps."""

    def __init__(self, A, node_shape):
        A = A.tocsr()
        self.node_shape, self.n = node_shape, A.shape[0]
        nx1, ny1, nz1 = node_shape
        I, J = np.meshgrid(np.arange(nx1), np.arange(ny1), indexing="ij")
        colour_of_line = ((I % 2) * 2 + (J % 2)).ravel()
        dof_colour = colour_of_line[np.arange(self.n) // (3 * nz1)]
        self.perm = np.argsort(dof_colour, kind="stable")       # lines keep their order
        cuts = np.searchsorted(dof_colour[self.perm], np.arange(5))
        self.line_cuts = tuple(int(c) // (3 * nz1) for c in cuts)   # colour k: lines k:k+1
        Ap = A[self.perm][:, self.perm].tocsr()
        Ap.sort_indices()
        self.negA = -Ap                                         # r = b + (-A) x
        self.all_rows = _Rows(self.negA, 0, self.n)
        self.slices, self.rows, self.lus = [], [], []
        for c in range(4):
            r0, r1 = int(cuts[c]), int(cuts[c + 1])
            if r1 == r0:
                continue
            self.slices.append(slice(r0, r1))
            self.rows.append(_Rows(self.negA, r0, r1))
            self.lus.append(_lu(Ap[r0:r1, r0:r1]))   # block diagonal: same-colour lines
                                                     # share no cell

    def residual(self, x, b):
        r = b.copy()
        self.all_rows.matvec_add(x, r)
        return r

    def smooth(self, x, b, order, x_is_zero=False):
        """Colour-by-colour block Gauss-Seidel on A x = b, x updated in place."""
        for c in order:
            sl = self.slices[c]
            y = b[sl].copy()
            if not x_is_zero:
                self.rows[c].matvec_add(x, y)
            x_is_zero = False
            y = self.lus[c].solve(y if y.shape[1] == 1 else np.asfortranarray(y), True)
            x[sl] += y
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
    """Symmetric V-cycle, z-line smoothing, x-y semi-coarsening (docs/physics.md section 6).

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
        self.chunk_min_members = CHUNK_MIN_MEMBERS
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
        coarsest = sp.csc_matrix(A)
        if backend == "taichi" and coarsest.shape[0] <= 3000:
            self.device = _DeviceCycle(self)
            return
        self.device = None
        if backend == "taichi":                       # a very tall lattice: host fallback
            self.levels = [_Level(lev.A, lev.node_shape) for lev in self.levels]
        # the host cycle works in each level's colour order (_Level.perm)
        perm = [lev.perm for lev in self.levels]
        self.Pp = [P[perm[l]][:, perm[l + 1]].tocsr() for l, P in enumerate(self.P)]
        self.PTp = [P.T.tocsr() for P in self.Pp]
        coarsest = coarsest[perm[-1]][:, perm[-1]].tocsc()
        # a few hundred dofs: the inverse (one BLAS product, fast for many members);
        # larger (a very tall lattice): sparse LU
        self.coarse_inv = (np.linalg.inv(coarsest.toarray())
                           if coarsest.shape[0] <= 3000 else None)
        if self.coarse_inv is None:
            self.coarse = spla.splu(coarsest, permc_spec="MMD_AT_PLUS_A")

    def _vcycle(self, l, b):
        """x = M^-1 b on level l, b (n_l, m) C-ordered in the level's colour order."""
        if l == len(self.levels) - 1:
            if self.coarse_inv is not None:
                return self.coarse_inv @ b
            return self.coarse.solve(np.asfortranarray(b))
        lev = self.levels[l]
        colours = range(len(lev.slices))
        x = np.zeros_like(b)
        for k in range(self.sweeps):
            lev.smooth(x, b, colours, x_is_zero=(k == 0))
        r = lev.residual(x, b)
        x += self.Pp[l] @ self._vcycle(l + 1, self.PTp[l] @ r)
        for _ in range(self.sweeps):
            lev.smooth(x, b, reversed(colours))
        return x

    def apply(self, R):
        if self.device is not None:
            return self.device.apply(R)
        p = self.levels[0].perm
        Z = np.empty_like(R, dtype=np.float64)
        # the chunk kernels take the host's numpy arrays: only with Taichi on the CPU (on a
        # GPU the Taichi cycle of the device loop is the fast path)
        if R.shape[1] >= self.chunk_min_members and on_cpu():
            Z[p] = self._chunks().apply(R[p])
        else:
            Z[p] = self._vcycle(0, np.ascontiguousarray(R[p], dtype=np.float64))
        return Z

    def _chunks(self):
        if getattr(self, "_chunk_cycle", None) is None:
            self._chunk_cycle = _ChunkCycle(self)
        return self._chunk_cycle

    def describe(self):
        where = "Taichi" if self.device is not None else "host"
        return " -> ".join(str(lev.n) for lev in self.levels) + f" dofs ({where})"


class _LineColours:
    """A level of the Taichi cycle: operator, node shape and the lines of each colour."""

    def __init__(self, A, node_shape):
        self.A, self.node_shape, self.n = A, node_shape, A.shape[0]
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


class _ChunkCycle:
    """The host V-cycle of a Multigrid for several members as Taichi kernels on numpy arrays
    (mg_kernels.down4/up4: members in chunks of 4, so that one pass over a row of A serves
    4 members; the lines of a colour in parallel; the coarsest level by the BLAS product with
    its inverse). Same hierarchy, colour order and arithmetic as `Multigrid._vcycle`, in
    another summation order."""

    def __init__(self, mg):
        i32 = lambda a: np.ascontiguousarray(a, dtype=np.int32)           # noqa: E731
        csr = lambda M: (i32(M.indptr), i32(M.indices), np.ascontiguousarray(M.data))  # noqa
        self.mg = mg
        self.A = [csr(lev.negA) for lev in mg.levels[:-1]]
        self.ub = [_band_factor(-lev.negA, mg.line_dofs) for lev in mg.levels[:-1]]
        self.P = [csr(P) for P in mg.Pp]
        self.PT = [csr(P) for P in mg.PTp]
        self.n = [lev.n for lev in mg.levels]
        self.work = {}

    def apply(self, R):
        """Z = M^-1 R for R (n, m) in the fine level's colour order."""
        from . import mg_kernels as mk
        m = R.shape[1]
        mc = -(-m // 4)
        if mc not in self.work:                          # x, b, t per level
            self.work[mc] = [tuple(np.zeros((n, mc, 4)) for _ in range(3)) for n in self.n]
        W, mg, L = self.work[mc], self.mg, len(self.n) - 1
        b0 = W[0][1].reshape(self.n[0], 4 * mc)
        b0[:, :m] = R
        b0[:, m:] = 0.0
        for l in range(L):                               # down: smooth, restrict
            mk.down4(*self.A[l], self.ub[l], *mg.levels[l].line_cuts, mg.line_dofs, *W[l],
                     *self.PT[l], W[l + 1][1], mg.sweeps)
        bL = W[L][1].reshape(self.n[L], 4 * mc)
        W[L][0].reshape(self.n[L], 4 * mc)[:] = (mg.coarse_inv @ bL if mg.coarse_inv is not None
                                                 else mg.coarse.solve(np.asfortranarray(bL)))
        for l in reversed(range(L)):                     # up: prolong, smooth
            mk.up4(*self.A[l], self.ub[l], *mg.levels[l].line_cuts, mg.line_dofs, *W[l],
                   *self.P[l], W[l + 1][0], mg.sweeps)
        return W[0][0].reshape(self.n[0], 4 * mc)[:, :m].copy()


class Direct:
    """The exact inverse of the assembled tangent, M^-1 = K^-1 (docs/physics.md 6), for the
    axisymmetric lattice: a banded Cholesky factor of its free dofs (node order i (nz+1) + k
    keeps the half-bandwidth near 2 (nz+1)), so one factorisation per tangent build (~15 ms
    at 7,000 free dofs) makes a DR iteration's preconditioner two banded triangular solves
    (~0.5 ms), leaving only the drift of the tangent for the iterations to remove. A lattice
    whose band would not fit (the 3-D quarter) falls back to a sparse LU."""
    name = "direct"
    MAX_BAND_ENTRIES = 60_000_000          # 480 MB of f64: beyond it the sparse LU

    def __init__(self, A, fixed=None, **_):
        from scipy.linalg import lapack
        A = sp.csr_matrix(A)
        self.n = A.shape[0]
        fixed = np.zeros(self.n, bool) if fixed is None else np.asarray(fixed).ravel()
        self.free = np.flatnonzero(~fixed)
        Aff = A[self.free][:, self.free]
        T = sp.triu(Aff).tocoo()
        band = int((T.col - T.row).max()) if T.nnz else 0
        self.lu = None
        if (band + 1) * len(self.free) <= self.MAX_BAND_ENTRIES:
            ab = np.zeros((band + 1, len(self.free)))
            ab[band + T.row - T.col, T.col] = T.data
            self.cb, info = lapack.dpbtrf(ab)
            if info != 0:
                raise np.linalg.LinAlgError(f"direct preconditioner: tangent not positive "
                                            f"definite (LAPACK info {info})")
            self._pbtrs = lapack.dpbtrs
        else:
            self.lu = spla.splu(sp.csc_matrix(Aff), permc_spec="MMD_AT_PLUS_A")
        self.band = band

    def apply(self, R):
        Z = np.array(R, dtype=np.float64, copy=True)     # fixed dofs: unit rows (Dirichlet)
        Rf = np.asfortranarray(R[self.free], dtype=np.float64)
        if self.lu is not None:
            Z[self.free] = self.lu.solve(Rf)
        else:
            x, info = self._pbtrs(self.cb, Rf, overwrite_b=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"direct preconditioner: solve failed ({info})")
            Z[self.free] = x
        return Z

    def describe(self):
        how = "sparse LU" if self.lu is not None else f"banded Cholesky (band {self.band})"
        return f"{how} of {len(self.free)} free dofs"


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
    """The preconditioner of a name (solver.preconditioner), built for A.

    Parameters
    ----------
    name : str
        "diagonal", "line", "direct", "multigrid" or "auto" (direct on the ring lattice on
        the CPU, else multigrid).
    A : scipy.sparse matrix
        (n_dofs, n_dofs) SPD stiffness with the Dirichlet rows applied.
    lattice : Lattice or RingLattice
        The mesh (node shape and coordinates in m).
    fixed : numpy.ndarray of bool
        Fixed dofs.
    backend : str
        Multigrid backend: "taichi" (Taichi kernels) or "host" (numpy).
    sweeps : int
        Smoothing sweeps per multigrid level.

    Returns
    -------
    Diagonal, ZLine, Direct or Multigrid
        The preconditioner (its apply(R) acts on (n_dofs, m) blocks).

    Raises
    ------
    ValueError
        For an unknown name.
    """
    if name == "diagonal":
        return Diagonal(A)
    if name == "line":
        return ZLine(A, lattice.node_shape)
    if name == "auto":             # exact on the ring lattice on the CPU, else the V-cycle
        # (on a GPU the Taichi V-cycle keeps the device loop; the banded solve is host LAPACK)
        ring = lattice.geometry == "axisymmetric"
        name = "direct" if ring and on_cpu() else "multigrid"
    if name == "direct":
        return Direct(A, fixed)
    if name == "multigrid":
        return Multigrid(A, lattice.node_shape, (lattice.x_m, lattice.y_m), fixed,
                         backend=backend, sweeps=sweeps)
    raise ValueError(f"solver.preconditioner: unknown {name!r}; allowed: {', '.join(NAMES)}")


def lanczos_extremes(A, M, b, iters=30):
    """Extreme eigenvalues of M^-1 A from the Lanczos tridiagonal of preconditioned CG on
    A x = b (b: (n, m) -> one estimate per column).

    Parameters
    ----------
    A : sparse matrix or linear operator
        (n, n) SPD matrix (supports A @ x on (n, m) blocks).
    M : preconditioner
        Any object with apply(R) on (n, m) blocks.
    b : numpy.ndarray
        (n, m) right-hand sides, one estimate per column.
    iters : int
        Most CG iterations.

    Returns
    -------
    lo, hi : numpy.ndarray
        (m,) smallest and largest Ritz values of M^-1 A.
    """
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

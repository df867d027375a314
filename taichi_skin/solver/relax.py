"""Preconditioned dynamic relaxation of one quasi-static step (PHYSICS.md section 6).

Pseudo-transient iteration M dv/dtau = f_ext - f_int(u) - C v, written in its discrete
heavy-ball form with the preconditioner M (the fictitious mass):
    v <- beta v + alpha M^-1 (f_ext - f_int(u)),   u <- u + v,
with alpha = 4 / (sqrt(l_max) + sqrt(l_min))^2 and beta = ((sqrt k - 1) / (sqrt k + 1))^2
(k = l_max / l_min), the optimal stationary momentum for the extreme eigenvalues of M^-1 K
(beta plays the role of the damping C). The eigenvalues come from a Lanczos estimate on the
assembled tangent; if the true tangent proves stiffer (residual growth, an inverted cell) the
member restarts from the step's start with a larger l_max: checked, not assumed.
Every member of the ensemble is tracked on its own; a converged member stops costing work.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import os

import numpy as np

_DEBUG = bool(os.environ.get("TAICHI_SKIN_DEBUG"))
_DEBUG_DR = os.environ.get("TAICHI_SKIN_DEBUG") == "dr"


class ConvergenceError(RuntimeError):
    """A member did not converge; the message names step, time, layer/cell and residual."""


@dataclass
class StepStats:
    iterations: np.ndarray
    residual: np.ndarray
    converged: np.ndarray
    restarts: np.ndarray
    messages: list = field(default_factory=list)


class DynamicRelaxation:
    def __init__(self, kernels, free_mask, precond, spectrum, tol=1e-6, floor=1e-9,
                 max_iterations=3000):
        self.k = kernels
        self.free = free_mask.astype(float)[None]            # (1, n_nodes, 3)
        self.M = precond
        self.lo = np.array(spectrum[0], dtype=float)
        self.hi = np.array(spectrum[1], dtype=float)
        self.tol, self.floor, self.max_it = tol, floor, max_iterations
        self.total_iterations = 0
        self.stall = 60      # iterations without a 1 % fall of the residual: unstable

    def estimate_lmax(self, u, iters=12):
        """Largest eigenvalue of M^-1 J(u) for every member by power iteration, J the true
        tangent of the kernels (finite-difference directional derivatives of f_int). A later
        call starts from the last dominant vector (plus noise) and needs half the iterations."""
        B = u.shape[0]
        rng = np.random.default_rng(0)
        z = rng.standard_normal(u.shape) * self.free
        zlast = getattr(self, "_zmax", None)
        if zlast is not None and zlast.shape == z.shape:
            z = zlast + 0.1 * z / np.sqrt(z[0].size)
            iters = max(iters // 2, 4)
        real = self.k.np_real
        f0 = np.zeros(u.shape, dtype=real)
        f1 = np.zeros_like(f0)
        self.k.internal_force_nd(np.ascontiguousarray(u, dtype=real), f0)
        lam = np.zeros(B)
        for _ in range(iters):
            z /= np.linalg.norm(z.reshape(B, -1), axis=1)[:, None, None]
            scale = 1e-6 * np.maximum(np.abs(u).reshape(B, -1).max(axis=1), 1e-9)
            self.k.internal_force_nd(np.ascontiguousarray(u + scale[:, None, None] * z,
                                                          dtype=real), f1)
            Jz = (f1 - f0) / scale[:, None, None] * self.free
            y = self.M.apply(Jz.reshape(B, -1).T).T.reshape(u.shape) * self.free
            lam = np.einsum("bi,bi->b", y.reshape(B, -1), z.reshape(B, -1))   # Rayleigh
            z = y
        self._zmax = z / np.maximum(np.linalg.norm(z.reshape(B, -1), axis=1), 1e-300)[:, None, None]
        return np.abs(lam)

    def momentum(self, b):
        hi = 1.1 * self.hi[b]                               # margins for the nonlinear tangent
        lo = min(max(0.9 * self.lo[b], 1e-4 * hi), 0.5 * hi)
        sl, sh = np.sqrt(lo), np.sqrt(hi)
        return 4.0 / (sl + sh) ** 2, ((sh - sl) / (sh + sl)) ** 2

    def residual(self, u, fext, members):
        """f_ext - f_int(u) on the free dofs for all members (inactive ones untouched)."""
        f = self._f
        self.k.internal_force_nd(np.ascontiguousarray(u, dtype=self.k.np_real), f)
        with np.errstate(invalid="ignore"):          # a NaN member restarts (solve)
            r = (fext - f) * self.free
        return r

    def solve(self, u0, fext, members=None, load_fn=None):
        """Relax every member in `members` (default all) from u0 to equilibrium with fext."""
        B = u0.shape[0]
        self._f = np.zeros(u0.shape, dtype=self.k.np_real)
        members = np.arange(B) if members is None else np.asarray(members)
        u = u0.copy()
        v = np.zeros_like(u)
        act = np.zeros(B, dtype=bool)
        act[members] = True
        fnorm = np.linalg.norm((fext * self.free).reshape(B, -1), axis=1)
        target = np.maximum(self.tol * fnorm, self.floor)
        it = np.zeros(B, dtype=int)
        res = np.full(B, np.inf)
        best = np.full(B, np.inf)
        since_best = np.zeros(B, dtype=int)     # iterations since the residual last fell 1 %
        restarts = np.zeros(B, dtype=int)
        conv = np.zeros(B, dtype=bool)
        msgs = []
        self.k.bad_cell.fill(0)
        bad = np.zeros(B, dtype=np.int32)
        sent = None
        for _ in range(self.max_it + 1):
            if sent is None or not np.array_equal(sent, act):   # one launch only on change
                sent = act.copy()
                self.k.active.from_numpy(act.astype(np.int32))
            if load_fn is not None:                  # a deflection-dependent load
                fext = load_fn(u)
            r = self.residual(u, fext, act)
            rn = np.linalg.norm(r.reshape(B, -1), axis=1)
            # inverted cells: the flag is read when the residual looks wrong and every 8
            # iterations (each read is a kernel launch)
            if (it.max() % 8 == 0 or not np.all(np.isfinite(rn[act]))
                    or np.any(rn[act] <= target[act]) or np.any(rn[act] > 1e3 * best[act])):
                bad = self.k.bad_cell.to_numpy()
            if _DEBUG and _DEBUG_DR and it[0] % 10 == 0:
                print(f"    DR it {it[0]:5d} rel res {rn[0] / max(fnorm[0], 1e-300):.3e} "
                      f"restarts {restarts[0]} hi {self.hi[0]:.3g}", flush=True)
            skip = np.zeros(B, dtype=bool)
            for b in np.flatnonzero(act):
                res[b] = rn[b]
                # a mode past the stability limit either grows or, the tangent softening with
                # its amplitude, settles into a period-2 limit cycle: the residual stalls
                stalled = since_best[b] > self.stall
                diverged = (not np.isfinite(rn[b]) or bad[b] > 0 or stalled
                            or rn[b] > 1e3 * max(best[b], target[b]))
                if diverged and restarts[b] < 6:
                    restarts[b] += 1
                    self.hi[b] *= 1.5                       # the tangent was stiffer: safer step
                    u[b], v[b] = u0[b], 0.0
                    best[b] = np.inf
                    since_best[b] = 0
                    skip[b] = True
                    continue
                if diverged:
                    act[b] = False
                    why = (f" (inverted cell {bad[b] - 1})" if bad[b] else
                           " (residual stalled: oscillation)" if stalled else "")
                    msgs.append((b, "diverged" + why))
                    continue
                if rn[b] < 0.99 * best[b]:
                    best[b], since_best[b] = rn[b], 0
                else:
                    since_best[b] += 1
                if rn[b] <= target[b]:
                    act[b], conv[b] = False, True
                elif it[b] >= self.max_it:
                    act[b] = False
                    msgs.append((b, f"no convergence in {self.max_it} iterations"))
            if not act.any():
                break
            if bad.any():
                self.k.bad_cell.fill(0)
                bad[:] = 0
            idx = np.flatnonzero(act & ~skip)
            if idx.size == 0:
                continue
            R = r[idx].reshape(idx.size, -1).T
            Z = (self.M.apply_members(R, idx) if hasattr(self.M, "apply_members") else
                 self.M.apply(R)).T.reshape(idx.size, -1, 3)
            for j, b in enumerate(idx):
                alpha, beta = self.momentum(b)
                v[b] = beta * v[b] + alpha * Z[j] * self.free[0]
                u[b] += v[b]
                it[b] += 1
        self.k.active.fill(1)
        self.k.u.from_numpy(u)                 # the fields hold the accepted trial state
        self.total_iterations += int(it.sum())
        rel = res / np.maximum(fnorm, self.floor / self.tol)
        return u, StepStats(it, rel, conv, restarts, msgs)

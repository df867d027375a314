"""Preconditioned dynamic relaxation of one quasi-static step (docs/physics.md section 6).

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

import logging
import os

import numpy as np

log = logging.getLogger(__name__)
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


class _Members:
    """Per-member bookkeeping of one relaxed step, shared by the host and device loops:
    convergence, restarts from the step's start with a larger l_max, stalls."""

    def __init__(self, dr, B, members, fext):
        self.dr = dr
        self.act = np.zeros(B, dtype=bool)
        self.act[members] = True
        self.fnorm = np.linalg.norm((fext * dr.free).reshape(B, -1), axis=1)
        if dr.load_scale is not None:         # the largest load so far (the return: peak)
            self.fnorm = np.maximum(self.fnorm, dr.load_scale)
        self.target = np.maximum(dr.tol * self.fnorm, dr.floor)
        self.it = np.zeros(B, dtype=int)
        self.res = np.full(B, np.inf)
        self.best = np.full(B, np.inf)
        self.since_best = np.zeros(B, dtype=int)   # iterations since the residual fell 1 %
        self.restarts = np.zeros(B, dtype=int)
        self.conv = np.zeros(B, dtype=bool)
        self.msgs = []

    def residual_looks_wrong(self, rn) -> bool:
        """Read the inverted-cell flag now (each read is a kernel launch): every 8
        iterations, and whenever the residual is non-finite, converged or exploding."""
        a = self.act
        return bool(self.it.max() % 8 == 0 or not np.all(np.isfinite(rn[a]))
                    or np.any(rn[a] <= self.target[a]) or np.any(rn[a] > 1e3 * self.best[a]))

    def check(self, rn, bad, step, restart):
        """Update every active member from its residual norm rn[b] and inverted-cell flag;
        `step` iterations since the last check; restart(b) puts member b back at the step's
        start. Returns the members restarted now (not updated this iteration)."""
        dr = self.dr
        skip = np.zeros(self.act.shape, dtype=bool)
        for b in np.flatnonzero(self.act):
            self.res[b] = rn[b]
            # a mode past the stability limit either grows or, the tangent softening with
            # its amplitude, settles into a period-2 limit cycle: the residual stalls
            stalled = self.since_best[b] > dr.stall
            diverged = (not np.isfinite(rn[b]) or bad[b] > 0 or stalled
                        or rn[b] > 1e3 * max(self.best[b], self.target[b]))
            if diverged and self.restarts[b] < 6:
                self.restarts[b] += 1
                dr.hi[b] *= 1.5                             # the tangent was stiffer: safer step
                restart(b)
                self.best[b], self.since_best[b], skip[b] = np.inf, 0, True
                continue
            if diverged:
                self.act[b] = False
                why = (f" (inverted cell {bad[b] - 1})" if bad[b] else
                       " (residual stalled: oscillation)" if stalled else "")
                self.msgs.append((b, "diverged" + why))
                continue
            if rn[b] < 0.99 * self.best[b]:
                self.best[b], self.since_best[b] = rn[b], 0
            else:
                self.since_best[b] += step
            if rn[b] <= self.target[b]:
                self.act[b], self.conv[b] = False, True
            elif self.it[b] >= dr.max_it:
                self.act[b] = False
                self.msgs.append((b, f"no convergence in {dr.max_it} iterations"))
        return skip

    def stats(self) -> StepStats:
        dr = self.dr
        dr.total_iterations += int(self.it.sum())
        rel = self.res / np.maximum(self.fnorm, dr.floor / dr.tol)
        return StepStats(self.it, rel, self.conv, self.restarts, self.msgs)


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
        # force scale of the relative tolerance per member; None: the step's own load. The
        # simulation sets the largest load applied so far, so that a step under a small or
        # vanished load (the free return) is converged as tightly as the loaded ones
        # relative to the forces of the test, not to 1e-6 of nothing.
        self.load_scale = None
        self.adaptive_bounds = True   # refine l_min, l_max from the iterates (refine_spectrum)

    def estimate_lmax(self, u, iters=12, fresh=False, members=None):
        """Largest eigenvalue of M^-1 J(u) for the members listed (default all; the others get
        0) by power iteration, J the true tangent of the kernels (finite-difference directional
        derivatives of f_int). A later call starts from the last dominant vector (plus noise)
        and needs half the iterations, unless `fresh` (the spectrum may have moved to another
        mode: a warm start then stays on the old one)."""
        B = u.shape[0]
        idx = np.arange(B) if members is None else np.asarray(members, dtype=int)
        mask = np.zeros(B, bool)
        mask[idx] = True
        rng = np.random.default_rng(0)
        z = rng.standard_normal(u.shape) * self.free
        zlast = getattr(self, "_zmax", None)
        if zlast is not None and zlast.shape == z.shape and not fresh:
            z = zlast + 0.1 * z / np.sqrt(z[0].size)
            iters = max(iters // 2, 4)
        z[~mask] = 0.0
        real = self.k.np_real
        f0 = np.zeros(u.shape, dtype=real)
        f1 = np.zeros_like(f0)
        self.k.set_active(mask)              # the force kernel computes these members only
        self.k.internal_force_nd(np.ascontiguousarray(u, dtype=real), f0)
        lam = np.zeros(B)
        for _ in range(iters):
            z[idx] /= np.linalg.norm(z[idx].reshape(idx.size, -1), axis=1)[:, None, None]
            scale = 1e-6 * np.maximum(np.abs(u).reshape(B, -1).max(axis=1), 1e-9)
            self.k.internal_force_nd(np.ascontiguousarray(u + scale[:, None, None] * z,
                                                          dtype=real), f1)
            Jz = (f1[idx] - f0[idx]) / scale[idx, None, None] * self.free
            R = Jz.reshape(idx.size, -1).T
            Y = (self.M.apply_members(R, idx) if hasattr(self.M, "apply_members") else
                 self.M.apply(R)).T.reshape(Jz.shape) * self.free
            lam[idx] = np.einsum("bi,bi->b", Y.reshape(idx.size, -1),
                                 z[idx].reshape(idx.size, -1))                 # Rayleigh
            z[idx] = Y
        self.k.set_active(np.ones(B, bool))
        self._zmax = z / np.maximum(np.linalg.norm(z.reshape(B, -1), axis=1), 1e-300)[:, None, None]
        return np.abs(lam)

    @staticmethod
    def rayleigh(num, den):
        """Rayleigh quotient of M^-1 K in the K inner product along the last update v:
        with dr = r_n - r_n-1 ~ -K v and dz = M^-1 dr, (K v)^T M^-1 (K v) / v^T K v =
        (dr . dz) / (-dr . v): it lies in [l_min, l_max] and costs no force evaluation."""
        return num / den if num > 0 and den > 0 else np.inf

    def refine_spectrum(self, b, lam):
        """Section 6, checked not assumed: the iterate's own Rayleigh quotient proves a
        softer mode than l_min (slow convergence) or a stiffer one than l_max (the true
        tangent stiffened past the last build: slow, then unstable); either bound moves to
        it for the rest of the step and until the next build. Applied from the 5th
        iteration (the first updates carry the predictor's transient)."""
        if not (self.adaptive_bounds and np.isfinite(lam)):
            return
        if lam < 0.9 * self.lo[b]:
            self.lo[b] = lam
        elif lam > self.hi[b]:
            self.hi[b] = lam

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
        mb = _Members(self, B, members, fext)
        act, it = mb.act, mb.it
        self.k.bad_cell.fill(0)
        bad = np.zeros(B, dtype=np.int32)

        rp, zp = np.zeros_like(u), np.zeros_like(u)    # last residual and M^-1 r
        have = np.zeros(B, dtype=bool)
        lam = np.full(B, np.inf)                # pending Rayleigh estimate (next iteration)

        def restart(b):                          # back to the step's start, at rest
            u[b], v[b] = u0[b], 0.0
            have[b], lam[b] = False, np.inf

        sent = None
        for _ in range(self.max_it + 1):
            if sent is None or not np.array_equal(sent, act):   # one launch only on change
                sent = act.copy()
                self.k.set_active(act)
            if load_fn is not None:                  # a deflection-dependent load
                fext = load_fn(u)
            r = self.residual(u, fext, act)
            rn = np.linalg.norm(r.reshape(B, -1), axis=1)
            if mb.residual_looks_wrong(rn):
                bad = self.k.bad_cell.to_numpy()
            if _DEBUG and _DEBUG_DR and it[0] % 10 == 0:
                log.debug(f"    DR it {it[0]:5d} rel res {rn[0] / max(mb.fnorm[0], 1e-300):.3e} "
                          f"restarts {mb.restarts[0]} hi {self.hi[0]:.3g}")
            skip = mb.check(rn, bad, 1, restart)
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
                z = Z[j] * self.free[0]
                if it[b] >= 5:
                    self.refine_spectrum(b, lam[b])
                lam[b] = np.inf
                if have[b]:
                    dr_, dz = r[b] - rp[b], z - zp[b]
                    lam[b] = self.rayleigh(float(np.vdot(dr_, dz)), -float(np.vdot(dr_, v[b])))
                rp[b], zp[b], have[b] = r[b], z, True
                alpha, beta = self.momentum(b)
                v[b] = beta * v[b] + alpha * z
                u[b] += v[b]
                it[b] += 1
        self.k.set_active(np.ones(B, bool))
        self.k.u.from_numpy(u)                 # the fields hold the accepted trial state
        return u, mb.stats()


class DeviceRelaxation(DynamicRelaxation):
    """The same iteration with every vector on the device (dr_kernels, the Taichi V-cycle of
    mg_kernels): per iteration a force launch, a residual launch, the V-cycle and an update
    launch; the host reads the members' residual norms (B numbers, with the inverted-cell
    flag) every `check_every` iterations and runs the bookkeeping of the host loop on them
    (convergence, restarts, stalls). With check_every = 1 it takes the host loop's path
    (same iterates to round-off). Needs the Taichi multigrid of one member group and a load
    that does not follow the deflection; otherwise it falls back to the host loop."""

    def __init__(self, *args, check_every=10, **kw):
        super().__init__(*args, **kw)
        self.check_every = max(int(check_every), 1)
        self._dev = {}

    def supported(self, load_fn) -> bool:
        return load_fn is None and getattr(self.M, "device", None) is not None

    def _arrays(self, B, N):
        if self._dev.get("shape") != (B, N):
            import taichi as ti
            f64, real = ti.f64, self.k.real
            vec = lambda dt, shape: ti.Vector.ndarray(3, dt, shape)       # noqa: E731
            d = dict(shape=(B, N), u=vec(f64, (B, N)), v=vec(f64, (B, N)),
                     u0=vec(f64, (B, N)), fext=vec(f64, (B, N)), f=vec(real, (B, N)),
                     free=vec(f64, (N,)), act=ti.ndarray(ti.i32, B),
                     upd=ti.ndarray(ti.i32, B), rn2=ti.ndarray(f64, B),
                     alpha=ti.ndarray(f64, B), beta=ti.ndarray(f64, B),
                     Rp=ti.ndarray(f64, (B, 3 * N)), Zp=ti.ndarray(f64, (B, 3 * N)),
                     have=ti.ndarray(ti.i32, B), num=ti.ndarray(f64, B),
                     den=ti.ndarray(f64, B))
            d["cast"] = real != f64
            d["ur"] = vec(real, (B, N)) if d["cast"] else d["u"]
            d["free"].from_numpy(np.ascontiguousarray(self.free[0], dtype=np.float64))
            self._dev = d
        return self._dev

    def _momenta(self, B, D, last):
        ab = np.array([self.momentum(b) for b in range(B)], dtype=np.float64)
        if last is None or not np.array_equal(ab, last):
            D["alpha"].from_numpy(np.ascontiguousarray(ab[:, 0]))
            D["beta"].from_numpy(np.ascontiguousarray(ab[:, 1]))
        return ab

    def solve(self, u0, fext, members=None, load_fn=None):
        if not self.supported(load_fn):
            return super().solve(u0, fext, members, load_fn)
        from . import dr_kernels as dk
        B, N = u0.shape[:2]
        D = self._arrays(B, N)
        cyc = self.M.device
        W = cyc.vectors(B)
        R, Z = W[0][1], W[0][0]
        u0 = np.ascontiguousarray(u0, dtype=np.float64)
        for key in ("u0", "u"):
            D[key].from_numpy(u0)
        if D["cast"]:
            D["ur"].from_numpy(u0.astype(self.k.np_real))
        D["v"].fill(0.0)
        D["have"].fill(0)
        D["num"].fill(0.0)
        D["fext"].from_numpy(np.ascontiguousarray(fext, dtype=np.float64))
        members = np.arange(B) if members is None else np.asarray(members)
        mb = _Members(self, B, members, fext)
        act, it = mb.act, mb.it
        self.k.bad_cell.fill(0)
        sent = upd_sent = ab = bad = None
        k = self.check_every

        def restart(b):
            dk.restart(int(b), D["u0"], D["u"], D["v"], D["have"], D["num"])
            if D["cast"]:
                dk.restart(int(b), D["u0"], D["ur"], D["v"], D["have"], D["num"])

        for loop in range(self.max_it + 1):
            if sent is None or not np.array_equal(sent, act):
                sent = act.copy()
                self.k.set_active(act)
                D["act"].from_numpy(act.astype(np.int32))
            self.k.internal_force_nd(D["ur"], D["f"])
            dk.residual(D["fext"], D["f"], D["free"], D["act"], R, D["rn2"])
            skip = np.zeros(B, dtype=bool)
            if loop % k == 0 or it[act].max(initial=0) >= self.max_it:
                rn = np.sqrt(D["rn2"].to_numpy())
                # the inverted-cell flag: at every check, or (k = 1) when the host loop reads it
                if k > 1 or mb.residual_looks_wrong(rn):
                    bad = self.k.bad_cell.to_numpy()
                elif bad is None:
                    bad = np.zeros(B, dtype=np.int32)
                skip = mb.check(rn, bad, k, restart)
                if not act.any():
                    break
                if bad.any():
                    self.k.bad_cell.fill(0)
                    bad[:] = 0
                num, den = D["num"].to_numpy(), D["den"].to_numpy()
                for b in np.flatnonzero(act & ~skip & (it >= 5)):
                    self.refine_spectrum(b, self.rayleigh(num[b], den[b]))
                ab = self._momenta(B, D, ab)
            upd = act & ~skip
            if not upd.any():
                continue
            if upd_sent is None or not np.array_equal(upd_sent, upd):
                upd_sent = upd.copy()
                D["upd"].from_numpy(upd.astype(np.int32))
            cyc.cycle(B, D["upd"])
            dk.rayleigh(R, Z, D["free"], D["v"], D["upd"], D["Rp"], D["Zp"], D["have"],
                        D["num"], D["den"])
            dk.heavy_ball(Z, D["free"], D["alpha"], D["beta"], D["upd"], D["v"], D["u"],
                          D["ur"], D["cast"])
            it[upd] += 1
        u = D["u"].to_numpy()
        self.k.set_active(np.ones(B, bool))
        self.k.u.from_numpy(u.astype(self.k.np_real))
        return u, mb.stats()

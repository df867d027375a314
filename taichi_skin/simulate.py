"""Runs a scene's schedule (docs/physics.md sections 1, 5, 6): builds, steps, records.

One `Simulation` holds one lattice and B ensemble members (parameter sets of the same lattice:
material, effect parameters, load amplitude). All members share the time grid; each has its
own state, convergence and failure.
"""
from __future__ import annotations

import logging
import os
import time

import numpy as np

from . import jet as jetmod
from .effects import EffectContext, MaterialArrays, axisymmetric_problems, build_effects
from .lattice import build_lattice
from .member_tangents import assembled_tangent, group_members, lmax_twins, member_bounds
from .run_result import RunHistory
from .scene_overrides import apply_overrides
from .scene_schema import Scene, SceneError
from .solver import kernels as kmod
from .solver import precondition, stiffness
from .solver.relax import ConvergenceError, DeviceRelaxation, DynamicRelaxation
from .solver_choices import (DEVICE_LOOP_DOFS, FEW_SWEEPS_DOFS, check_every, dr_backend,
                             mg_backend, mg_sweeps)
from .stepping import AdaptiveSteps, FixedSteps, Progress, StepPredictor, anchored_solve
from .zener import step_factors

_DEBUG = bool(os.environ.get("TAICHI_SKIN_DEBUG"))   # solver traces (log.debug: --verbose)
log = logging.getLogger(__name__)

# scene keys that change the lattice or the load pattern: equal in every ensemble member
_SHARED = ("size_mm", "lattice", "probes", "schedule")   # one lattice, one time grid
REBUILD_MODULI = 0.25    # rebuild the preconditioner when the step's tangent moduli move more


def _move_term(effect, t_new, t_old):
    """Point a re-built stress effect at the term compiled into the kernels: the new term's
    field values are copied into the compiled term's fields, and the effect refers to it."""
    from taichi.lang.field import Field
    for k, v in vars(t_new).items():
        if isinstance(v, Field):
            getattr(t_old, k).from_numpy(v.to_numpy())
    for k, v in list(vars(effect).items()):
        if v is t_new:
            setattr(effect, k, t_old)


class Simulation:
    """Lattice, kernels and solver of one scene (and its ensemble members)."""

    def __init__(self, scene: Scene, members: list[dict] | None = None, arch=None,
                 precision=None, quiet=False, terms_factory=None, anchor=False):
        self.base = scene
        # members that are small perturbations of the first (a fit's Jacobian, a diagnosis's
        # fingerprints) start each step from its solution: stepping.anchored_solve
        self.anchor = bool(anchor)
        self.scenes = self._member_scenes(members or [None])
        self.B = len(self.scenes)
        self.quiet = quiet
        sv = scene.solver
        self.arch, self.precision = arch or sv.arch, precision or sv.precision
        if self.precision == "f32" and sv.tolerance < 1e-4:
            # f32 round-off of the stiff stratum-corneum forces floors the residual near 3e-5
            raise SceneError(f"{scene.source or scene.name}: solver.tolerance: {sv.tolerance:g} "
                             "is below what f32 reaches on skin lattices (about 3e-5); allowed: "
                             ">= 1e-4 with precision f32, or precision f64")
        self.lattice = build_lattice(scene)
        self.free = ~self.lattice.fixed_mask()
        t0 = time.time()
        from .solver.runtime import init
        self.real = init(self.arch, self.precision)[1]
        try:
            self.ctx, self.effects = self._effects_for(self.scenes)
        except ValueError as exc:
            raise SceneError(f"{scene.source or scene.name}: {exc}") from None
        if self.lattice.geometry == "axisymmetric":
            self._check_axisymmetric(scene)
        terms = [t for t in (e.term() for e in self.effects if e.hook == "stress") if t is not None]
        self.k = kmod.build_kernels(self.lattice, self.B, len(scene.layers), self.arch,
                                    self.precision, small_strain=sv.kinematics == "small",
                                    terms=terms, owner=self)
        self.info = {"lattice": self.lattice.describe(), "geometry": self.lattice.geometry,
                     "lattice_preset": scene.lattice.preset, "cells": self.lattice.n_cells,
                     "dofs": self.lattice.n_dofs, "members": self.B, "arch": self.arch,
                     "precision": self.precision, "preconditioner": sv.preconditioner}
        self._setup_material()
        self._setup_load()
        self.k.internal_force()                  # compile (or load from the offline cache)
        self.k.cauchy()                          # the state kernel likewise
        self.info["compile_s"] = time.time() - t0
        self._stiff_cache = None
        self._built_for = None
        self._stale = False
        self.rebuild_iterations = 120     # a step slower than this rebuilds the tangent
        self.dr = None

    # ---- set-up ------------------------------------------------------------------------
    def _member_scenes(self, members) -> list[Scene]:
        """The members' scenes (base + overrides), checked to share the lattice and schedule."""
        scenes = [apply_overrides(self.base, o) for o in members]
        for s in scenes:
            for key in _SHARED:
                if getattr(s, key) != getattr(self.base, key):
                    raise ValueError(f"ensemble member changes '{key}': members must share "
                                     "the lattice; run them separately")
            for la, lb in zip(s.layers, self.base.layers):     # the lattice's z coordinates
                for key in ("thickness_mm", "cells"):
                    if getattr(la, key) != getattr(lb, key):
                        raise ValueError(f"ensemble member changes 'layers.{la.name}.{key}': "
                                         "members must share the lattice; run them separately")
        return scenes

    def set_members(self, members: list[dict]) -> bool:
        """Give this Simulation new member parameter sets (override dicts, as many as it has
        members) on the same lattice and schedule, keeping its compiled kernels: a new
        Simulation compiles them again (seconds to tens of seconds on 2 cores).

        Stress effects keep their compiled term (the new values go into its fields).
        Returns False, changing nothing the next run depends on, when the members cannot be
        swapped in (another set of effect kinds or terms): build a new Simulation then."""
        if len(members) != self.B:
            raise ValueError(f"set_members: {len(members)} members for a Simulation of {self.B}")
        scenes = self._member_scenes(members)
        ctx, new = self._effects_for(scenes)
        if [type(e) for e in new] != [type(e) for e in self.effects]:
            return False
        compiled = iter(getattr(self.k, "terms", []))     # in the order __init__ built them
        moves = []
        for e in new:
            if e.hook == "stress":
                t_new = e.term()
                t_old = next(compiled, None)
                if t_new is not None:
                    if t_old is None or type(t_old).__name__ != type(t_new).__name__:
                        return False
                    moves.append((e, t_new, t_old))
        self.scenes, self.ctx, self.effects = scenes, ctx, new
        for e, t_new, t_old in moves:
            _move_term(e, t_new, t_old)
        self._setup_material()
        self._setup_load()
        self._built_for, self._stale, self.dr, self._its_after_build = None, False, None, None
        self._bounds_prev = None              # each run estimates its own spectrum
        self.info.pop("preconditioner_builds", None)
        return True

    def _check_axisymmetric(self, scene):
        """Refuse, before any solve, an effect that breaks the symmetry about the jet axis."""
        for why in axisymmetric_problems(self.scenes):
            raise SceneError(f"{scene.source or scene.name}: effects: {why}; allowed: "
                             "axisymmetric effects, or rev.geometry = \"quarter\" "
                             "(lattice.preset standard, coarse, ...)")

    def _effects_for(self, scenes) -> tuple[EffectContext, list]:
        """The members' per-cell Zener parameters, SI, (B, C) each (docs/physics.md section 5),
        the effects' context and the effects, the material effects applied."""
        lay = self.lattice.cell_layer_id
        def arr(attr):
            return np.array([[getattr(l, attr) for l in s.layers] for s in scenes])[:, lay]
        mat = MaterialArrays(arr("G_inf_Pa"), arr("K_inf_Pa"), arr("G1_Pa"), arr("K1_Pa"),
                             arr("tau_d_s"), arr("tau_v_s"))
        pts = self.lattice.points
        top = float(pts[:, 2].max())
        depth = top - pts[self.lattice.cells][:, :, 2].mean(axis=1)
        ctx = EffectContext(len(scenes), self.lattice.n_cells,
                            tuple(l.name for l in self.base.layers), tuple(scenes),
                            np.asarray(lay).copy(), depth, mat, self.real)
        effects = build_effects(scenes, ctx)
        for e in effects:
            if e.hook == "material":
                e.material(mat)
        return ctx, effects

    # the members' per-cell Zener parameters (B, C), SI: the context's (after material effects)
    G_inf = property(lambda self: self.ctx.material.G_inf)
    K_inf = property(lambda self: self.ctx.material.K_inf)
    G1 = property(lambda self: self.ctx.material.G1)
    K1 = property(lambda self: self.ctx.material.K1)
    tau_d = property(lambda self: self.ctx.material.tau_d)
    tau_v = property(lambda self: self.ctx.material.tau_v)

    def _setup_material(self):
        self.k.set_cell_params("G_inf", self.G_inf)
        self.k.set_cell_params("K_inf", self.K_inf)

    def _setup_load(self):
        cache = {}
        self.g = np.zeros((self.B, self.lattice.n_nodes, 3))
        self.p_peak = np.zeros(self.B)
        for b, s in enumerate(self.scenes):
            a = s.jet.a_m
            if a not in cache:
                cache[a] = jetmod.nodal_load(self.lattice, a)
            self.g[b] = cache[a]
            self.p_peak[b] = s.jet.peak_pressure_Pa_effective

    def set_step(self, dt):
        """Exponential-integrator coefficients of every layer for a step dt (docs/physics.md 5),
        the effects told, the preconditioner rebuilt when the tangent moved.

        Parameters
        ----------
        dt : float
            The step (s).
        """
        def coeffs(M1, tau):
            a, g = step_factors(dt, tau)
            return a, M1 * g
        ad, bd = coeffs(2.0 * self.G1, self.tau_d)
        av, bv = coeffs(self.K1, self.tau_v)
        for name, val in (("a_d", ad), ("b_d", bd), ("a_v", av), ("b_v", bv)):
            self.k.set_cell_params(name, val)
        for e in self.effects:
            e.set_step(dt)
        self._ensure_preconditioner(dt)

    def _ensure_preconditioner(self, dt):
        """(Re)build the preconditioner at the current state when the step's tangent moduli
        moved by > 25 %, or when the last step showed that the tangent has drifted from the
        one it was built on (many iterations or a restart): checked, not assumed."""
        Ge, Ke = stiffness.effective_moduli(self.G_inf, self.K_inf, self.G1, self.K1,
                                            self.tau_d, self.tau_v, dt)
        for e in self.effects:                   # the stress terms' declared share
            share = e.tangent_moduli(dt) if e.hook == "stress" else None
            if share is not None:                # its stiffening part: M must stay SPD
                Ge = Ge + _stiffening(share[0])
                Ke = Ke + _stiffening(share[1])
        if self._built_for is not None and not self._stale:
            if np.max(np.abs(Ge / self._built_for - 1.0)) < REBUILD_MODULI:
                return
        t0 = time.time()
        fixed = self.lattice.fixed_mask()
        u = self.k.u.to_numpy() if self._built_for is not None else None
        sig = None
        if u is not None and self.base.solver.kinematics == "large":
            sig = self._last_sig                 # stress of the last accepted state
        # a member that diverged (no longer solved) may hold NaN: eigh fails on its state, so
        # it gets the reference tangent and a zero state; its preconditioner is never used
        finite = (np.ones(self.B, bool) if u is None else
                  np.isfinite(u).reshape(self.B, -1).all(axis=1))
        if u is not None and not finite.all():
            u[~finite] = 0.0
        cache = self._stiff_cache = self._stiff_cache or {}

        def tangent(b):
            state = (u[b], sig[b]) if u is not None and sig is not None and finite[b] else ()
            return assembled_tangent(self.lattice, Ge[b], Ke[b], cache, fixed, *state)

        def build(A0):
            return precondition.build(self.base.solver.preconditioner, A0, self.lattice, fixed,
                                      backend=self._mg_backend(), sweeps=self._mg_sweeps())

        reps, group_of = group_members(Ge, Ke)
        prev = getattr(self, "_bounds_prev", None)
        if prev is not None and prev[0].shape != (self.B,):
            prev = None
        lo, hi, precs = member_bounds(tangent, build,
                                      lambda r: (self.g[r] * self.free).reshape(-1, 1),
                                      Ge, Ke, reps, group_of, prev)
        self._bounds_prev = (lo.copy(), hi.copy(), group_of.copy())
        M = precs[0] if len(precs) == 1 else precondition.PerMember(precs, group_of)
        self._set_relaxation(M, lo, hi)
        if u is not None and self.base.solver.kinematics == "large":
            # the assembled tangent is approximate: measure l_max on the true one; with the
            # exact (direct) inverse the Lanczos bounds are 1 and everything rests on this
            # estimate, so it starts afresh (warm, it can stay on an old mode at the release)
            exact = getattr(M, "name", "") == "direct"
            twin = lmax_twins(Ge, Ke, reps, group_of, [s.effects for s in self.scenes])
            lmax = self.dr.estimate_lmax(u, iters=24 if exact else 12, fresh=exact,
                                         members=np.unique(twin))
            self.dr.hi = np.maximum(hi, 1.15 * lmax[twin])
        self._built_for = Ge
        self._stale = False
        self._its_after_build = None
        self.info.setdefault("preconditioner_builds", []).append(
            {"dt_s": dt, "seconds": round(time.time() - t0, 3), "kappa": float(hi[0] / lo[0]),
             "levels": getattr(M, "describe", lambda: "")()})

    def _set_relaxation(self, M, lo, hi):
        """The DR solver (made on first use, device or host loop) with preconditioner M and
        bounds lo, hi."""
        sv = self.base.solver
        if self.dr is None:
            floor = sv.residual_floor_N
            if self.precision == "f32":   # round-off floor of f32 forces, ~3e-5 of the peak load
                peak = np.linalg.norm((self.g * self.free).reshape(self.B, -1), axis=1) * self.p_peak
                floor = max(floor, 3e-5 * float(peak.max()))
            if self._dr_backend() == "device":
                self.dr = DeviceRelaxation(self.k, self.free, M, (lo, hi), sv.tolerance,
                                           floor, sv.max_iterations,
                                           check_every=self._check_every())
            else:
                self.dr = DynamicRelaxation(self.k, self.free, M, (lo, hi), sv.tolerance,
                                            floor, sv.max_iterations)
        else:
            self.dr.M, self.dr.lo, self.dr.hi = M, lo, hi
        self.dr.adaptive_bounds = sv.adaptive_bounds

    # ---- solver choices (solver_choices.py) -------------------------------------------
    DEVICE_LOOP_DOFS = DEVICE_LOOP_DOFS     # class attributes, so that one may be moved
    FEW_SWEEPS_DOFS = FEW_SWEEPS_DOFS

    def _mg_backend(self):
        return mg_backend(self.base.solver, self.arch, self._dr_backend())

    def _mg_sweeps(self) -> int:
        return mg_sweeps(self.base.solver, self.B, self.lattice.n_dofs, self.FEW_SWEEPS_DOFS)

    def _check_every(self) -> int:
        return check_every(self.base.solver)

    def _dr_backend(self):
        return dr_backend(self.base.solver, self.arch, self.lattice.n_dofs,
                          self.DEVICE_LOOP_DOFS)

    # ---- outputs -----------------------------------------------------------------------
    def _surface_traction(self, szz, fext, u):
        """sigma_zz of a probe on the loaded top surface is its boundary value, minus the jet
        pressure on the axis (docs/physics.md 2-3): the cell mean of the 5 um top cell is a value
        inside the stratum corneum, polluted by its bending stresses on coarse cells."""
        on_top = np.isclose(np.asarray(self.base.probes.depth_mm, float), 0.0)
        if not on_top.any():
            return
        fn = self._load_fn(fext)
        f = fn(u) if fn is not None else fext
        top = self.lattice.top_node
        # the dead Gaussian pattern g carries the pressure shape: axis pressure = amp * p(r=0)
        g = self.g[:, top, 2]
        amp = np.where(g != 0, f[:, top, 2] / np.where(g != 0, g, 1.0), 0.0)
        szz[:, on_top] = -amp[:, None]

    def probe_values(self):
        """u_z and sigma_zz at the probe nodes for every member, from the current state.

        Returns
        -------
        uz, szz : ndarray (B, n_probes)
            m and Pa.
        u : ndarray (B, n_nodes, 3)
            The displacement.
        sig : ndarray (B, n_cells, 6)
            The Cauchy stress.
        """
        self.k.cauchy()
        u = self.k.u.to_numpy()
        sig = self.k.sig.to_numpy()
        lat = self.lattice
        nz = lat.shape[2]
        pn = lat.probe_nodes
        kk = pn % (nz + 1)                                  # node row on the axis
        uz = u[:, pn, 2]
        # nodal sigma_zz = mean of the axis cells above and below (cell id (0,0,k) = k)
        below = np.clip(kk - 1, 0, nz - 1)
        above = np.clip(kk, 0, nz - 1)
        szz = 0.5 * (sig[:, below, 2] + sig[:, above, 2])
        self._last_sig = sig
        return uz, szz, u, sig

    # ---- time loop ---------------------------------------------------------------------
    def run(self, recorders=None, dt_scale=1.0, adaptive=None, max_steps=200000):
        """Run the schedule for all members (numpy's BLAS on one thread meanwhile).

        Parameters
        ----------
        recorders : list of Recorder or None, optional
            One per member (None: that member is not recorded).
        dt_scale : float
            Factor on the fixed steps of the schedule.
        adaptive : bool, optional
            Rate-driven steps; default schedule.adaptive.
        max_steps : int
            A bound on the steps taken.

        Returns
        -------
        list of RunResult
            One per member, in order.
        """
        from .solver.runtime import blas_one_thread
        with blas_one_thread():
            return self._run(recorders, dt_scale, adaptive, max_steps)

    def _run(self, recorders, dt_scale, adaptive, max_steps):
        sched = self.base.schedule
        adaptive = sched.adaptive if adaptive is None else adaptive
        wall0 = time.time()
        B = self.B
        self.k.reset_state()
        for e in self.effects:
            e.reset()
        uz0, szz0, _, _ = self.probe_values()
        hist = RunHistory(uz0, szz0)
        status = ["ok"] * B
        alive = np.ones(B, dtype=bool)
        prog = Progress(self.base.name, sched.total_s, self.quiet)
        snaps = self._snapshot_times()
        for rec in recorders or []:
            if rec is not None:
                rec.step(0.0, "ramp", 0.0, uz0[0] * 0, szz0[0] * 0, 0, 0.0)
        stepper = (AdaptiveSteps(self, sched) if adaptive else
                   FixedSteps(jetmod.time_grid(sched, dt_scale)))
        path = StepPredictor(np.zeros((B, self.lattice.n_nodes, 3)))
        release = sched.ramp_s + sched.dwell_s
        self._fext_prev = None
        load_scale = np.zeros(B)               # the largest load so far: the force scale
        t, n, interrupted = 0.0, 0, False
        try:
            while not stepper.done(t) and n < max_steps:
                dt = stepper.next_dt(t)
                t_new = t + dt
                phase = jetmod.phase_at(t_new, sched)
                self.set_step(dt)
                frac = self.load_fraction(t_new)
                fext = (frac * self.p_peak)[:, None, None] * self.g
                load_scale = np.maximum(load_scale, np.linalg.norm(
                    (fext * self.free[None]).reshape(B, -1), axis=1))
                self._dt_now = dt
                smooth = path.u_prev is not None and stepper.smooth(t, t_new)
                u0, pred, order = path.start(dt, smooth)
                self.dr.load_scale = load_scale
                u_new, st = self._solve_step(path.u, u0, fext, t_new, alive)
                accept, dt_retry = stepper.check(self, t, dt, st, u_new, pred, order)
                if _DEBUG:
                    log.debug(f"  step t={t_new:.5g} dt={dt:.3g} {phase} it={st.iterations.tolist()} "
                              f"restarts={st.restarts.tolist()} res={st.residual.max():.2e}")
                if not accept:
                    stepper.retry(dt_retry)
                    continue
                for b, msg in st.messages:
                    if alive[b]:
                        alive[b] = False
                        status[b] = self._failure(b, n + 1, t_new, phase, st, msg)
                if B == 1 and not alive[0]:
                    raise ConvergenceError(status[0])
                uz, szz, ufull, sig = self.probe_values()      # the accepted (trial) state
                self._surface_traction(szz, fext, u_new)
                self.k.commit()
                self._fext_prev = fext
                self._check_tangent(st, jump=stepper.jumps(t, t_new))
                # the ramp end (a kink) or the release (a jump) starts a new smooth piece;
                # tested here, not by stepper.jumps: a fixed schedule's stepper has no release
                path.accept(t, t_new, dt, u_new, abs(t_new - sched.ramp_s) < 1e-9
                            or t <= release + 1e-9 < t_new)
                t = t_new
                n += 1
                hist.append(t, phase, frac * self.p_peak, uz, szz, st.iterations, st.residual)
                self._record(recorders, snaps, t, phase, frac, st, (uz, szz, ufull, sig))
                prog.update(t, n, phase, int(st.iterations[alive].max() if alive.any() else 0),
                            float(st.residual[alive].max() if alive.any() else 0))
        except KeyboardInterrupt:
            interrupted = True
            status = ["interrupted at t = %.4g s" % t if s == "ok" else s for s in status]
        finally:
            prog.done()
        wall = time.time() - wall0
        return [self._observed(hist.result(b, self.scenes[b], n, status[b], wall, self.info,
                                           interrupted), b) for b in range(B)]

    def _solve_step(self, u, u0, fext, t_new, alive):
        """Relax the step from u0 (anchored when asked), walking the load increment from the
        last state u when a member did not converge."""
        members = np.flatnonzero(alive)
        if self.anchor and alive[0] and members.size > 1:
            u_new, st = anchored_solve(self.dr, u0, fext, members, self._load_fn(fext))
        else:
            u_new, st = self.dr.solve(u0, fext, members, self._load_fn(fext))
        if not st.converged[alive].all() and not getattr(self, "_continuing", False):
            u_new, st = self._continuation(u, fext, t_new, members)
        return u_new, st

    def _record(self, recorders, snaps, t, phase, frac, st, probes):
        """One accepted step to each member's Recorder, and its field snapshots when due;
        probes: (uz, szz, u, sig) as probe_values gives them."""
        uz, szz, ufull, sig = probes
        for b, rec in enumerate(recorders or []):
            if rec is None:
                continue
            rec.step(t, phase, frac[b] * self.p_peak[b], uz[b], szz[b],
                     int(st.iterations[b]), float(st.residual[b]))
            for label in [lab for ts, lab in snaps if abs(ts - t) < 1e-9]:
                rec.snapshot(t, label, ufull[b], sig[b])

    def _observed(self, r, b):
        """r with the deflection as the measurement effects make the laser see it (or None)."""
        obs = -r.probe_uz_m[:, 0]
        for e in self.effects:
            if e.hook == "measurement":
                obs = e.observe(r.time_s, obs, self.base.schedule, b)
        r.observed_m = None if obs is None or np.array_equal(obs, -r.probe_uz_m[:, 0]) else obs
        return r

    def load_fraction(self, t):
        """Per-member p0(t) / p0_peak: the schedule (docs/physics.md 2), then the load effects.

        Parameters
        ----------
        t : float
            The time (s).

        Returns
        -------
        ndarray (B,)
        """
        frac = np.full(self.B, float(jetmod.pressure_fraction(t, self.base.schedule)))
        for e in self.effects:
            if e.hook == "load":
                frac = e.load_fraction(t, frac, self.base.schedule)
        return frac

    def _load_fn(self, fext):
        """f_ext(u) when the load depends on the deformation, else None (jet.load_function)."""
        return jetmod.load_function(fext, self.g, self.lattice, self.scenes, self.effects)

    def _check_tangent(self, st, jump=False):
        """Mark the preconditioner stale when the iterations show that the tangent drifted:
        50 % more iterations than just after the build, any restart, or the hard budget."""
        its = int(st.iterations.max())
        if self._its_after_build is None:
            self._its_after_build = its
        self._its_after_build = min(self._its_after_build, its)
        slow = its > max(1.5 * self._its_after_build, self._its_after_build + 15, 30)
        if slow or its > self.rebuild_iterations or st.restarts.max() > 0 or jump:
            self._stale = True

    def _continuation(self, u, fext, t_new, members, parts=4, min_part=1.0 / 256):
        """Retry a step that failed by walking its load increment in sub-increments (same
        dt and history, so the equilibrium sought is the same; only the start improves),
        from 1/parts of it, halving a sub-increment that fails down to min_part, the
        tangent rebuilt at each converged sub-state. Needed at the release, where the whole
        load vanishes in one instant and the stratum corneum's stress changes sign."""
        f_old = self._fext_prev if self._fext_prev is not None else np.zeros_like(fext)
        uc, lam, part, st = u.copy(), 0.0, 1.0 / parts, None
        while lam < 1.0 - 1e-12:
            self._rebuild_at(uc)
            target = min(1.0, lam + part)
            fl = f_old + target * (fext - f_old)
            un, st = self.dr.solve(uc, fl, members, self._load_fn(fl))
            if st.converged[members].all():
                uc, lam = un, target
                continue
            part *= 0.5
            if part < min_part:
                return un, st
        return uc, st

    def _rebuild_at(self, u):
        """The preconditioner rebuilt at state u (not at a failed solve's last iterate)."""
        self.k.u.from_numpy(np.ascontiguousarray(u, dtype=self.k.np_real))
        self.k.cauchy()
        self._last_sig = self.k.sig.to_numpy()
        self._stale = True
        self._ensure_preconditioner(self._dt_now)

    def _snapshot_times(self):
        s = self.base.schedule
        out = [(s.ramp_s, "end_of_ramp"), (s.ramp_s + s.dwell_s, "end_of_dwell"),
               (s.total_s, "end_of_return")]
        out += [(ts, f"t_{ts:g}s") for ts in self.base.outputs.snapshot_times_s]
        return out

    def _failure(self, b, step, t, phase, st, msg):
        """One line naming step, time, phase, cell/layer and residual (docs/physics.md 6)."""
        bad = int(self.k.bad_cell.to_numpy()[b])
        where = ""
        if bad > 0:
            cell = bad - 1
            layer = self.base.layers[self.lattice.cell_layer_id[cell]].name
            where = f", cell {cell} in layer {layer}"
        else:
            where = self._worst_layer(b)
        return (f"member {b} ({self.scenes[b].name}): {msg} at step {step}, t = {t:.6g} s "
                f"({phase}){where}, relative residual {st.residual[b]:.3e}")

    def _worst_layer(self, b):
        r = (self.k.f.to_numpy()[b] * self.free)
        nz1 = self.lattice.node_shape[2]
        per_row = np.linalg.norm(r.reshape(-1, nz1, 3), axis=(0, 2))
        k = int(np.argmax(per_row))
        lay = self.lattice.cell_layer[min(k, len(self.lattice.cell_layer) - 1)]
        return f", largest residual in layer {self.base.layers[lay].name} (node row {k})"


def _stiffening(d):
    """The part of a declared tangent share that stiffens (finite, >= 0): a softening one is
    left to the dynamic relaxation, as the compressive stress is (stiffness.second_piola)."""
    d = np.asarray(d, dtype=float)
    return np.where(np.isfinite(d), np.maximum(d, 0.0), 0.0)

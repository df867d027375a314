"""Runs a scene's schedule (docs/physics.md sections 1, 5, 6): builds, steps, records.

One `Simulation` holds one lattice and B ensemble members (parameter sets of the same lattice:
material, effect parameters, load amplitude). All members share the time grid; each has its
own state, convergence and failure.
"""
from __future__ import annotations

import logging
import math
import sys
import time
from dataclasses import dataclass, field

import os

import numpy as np

from . import jet as jetmod
from .lattice import build_lattice
from .effects import EffectContext, MaterialArrays, axisymmetric_problems, build_effects
from .scene_overrides import apply_overrides  # also re-exported for diagnose.py and fit.py
from .scene_schema import Scene, SceneError
from .solver import kernels as kmod
from .solver import precondition, stiffness
from .solver.relax import ConvergenceError, DeviceRelaxation, DynamicRelaxation, StepStats
from .zener import step_factors

_DEBUG = bool(os.environ.get("TAICHI_SKIN_DEBUG"))   # solver traces (log.debug: --verbose)
log = logging.getLogger(__name__)

# scene keys that change the lattice or the load pattern: equal in every ensemble member
_SHARED = ("size_mm", "lattice", "probes", "schedule")   # one lattice, one time grid
GROUP_RATIO = 1.5        # members with moduli within this factor share one preconditioner
REBUILD_MODULI = 0.25    # rebuild the preconditioner when the step's tangent moduli move more


@dataclass
class RunResult:
    scene: Scene
    time_s: np.ndarray
    phase: list
    pressure_Pa: np.ndarray
    probe_uz_m: np.ndarray            # (n_steps+1, n_probes), z up: negative under the jet
    probe_szz_Pa: np.ndarray
    iterations: np.ndarray            # DR iterations per step (0 for t = 0)
    residual: np.ndarray
    status: str = "ok"
    wall_s: float = 0.0
    info: dict = field(default_factory=dict)

    observed_m: np.ndarray | None = None   # after measurement-side effects
    interrupted: bool = False              # a KeyboardInterrupt ended the run early

    @property
    def deflection_m(self) -> np.ndarray:
        """Top-centre deflection as the laser sees it, positive into the skin."""
        return -self.probe_uz_m[:, 0] if self.observed_m is None else self.observed_m

    def deflection_at(self, t, curve=None):
        """The deflection (or `curve`, one value per step) at times t: a monotone cubic within
        each phase (measurements.resample_model); before the ramp the skin is at rest."""
        from .measurements import resample_model
        t = np.atleast_1d(np.asarray(t, float))
        tt, u, ph = self.time_s, self.deflection_m if curve is None else curve, list(self.phase)
        if t.min() < tt[0]:
            tt, u, ph = np.r_[t.min(), tt], np.r_[0.0, u], ["rest"] + ph
        return resample_model(tt, u, t, ph)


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


class Progress:
    """One status line on stderr, rewritten in place (no dependency)."""

    def __init__(self, name, total_s, quiet=False):
        self.name, self.total, self.quiet = name, total_s, quiet
        self.t0 = time.time()
        self.tty = sys.stderr.isatty()
        self.last = 0.0

    def update(self, t, step, phase, its, res):
        if self.quiet:
            return
        now = time.time()
        if not self.tty and now - self.last < 5.0 and t < self.total:
            return
        self.last = now
        frac = min(1.0, t / self.total) if self.total > 0 else 1.0
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        line = (f"[{self.name}] |{bar}| t={t:9.3f}/{self.total:.1f} s step {step:5d} "
                f"{phase:6s} DR it {its:4d} res {res:8.1e} {now - self.t0:7.1f} s")
        sys.stderr.write(("\r" if self.tty else "") + line + ("" if self.tty else "\n"))
        sys.stderr.flush()

    def done(self):
        if not self.quiet and self.tty:
            sys.stderr.write("\n")


class Simulation:
    """Lattice, kernels and solver of one scene (and its ensemble members)."""

    def __init__(self, scene: Scene, members: list[dict] | None = None, arch=None,
                 precision=None, quiet=False, terms_factory=None, anchor=False):
        self.base = scene
        # members that are small perturbations of the first (a fit's Jacobian, a diagnosis's
        # fingerprints) start each step from its solution: _anchored_solve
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
        """Exponential-integrator coefficients of every layer for a step dt (docs/physics.md 5)."""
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
            if u is None or sig is None or not finite[b]:
                K, _ = stiffness.assemble(self.lattice, Ge[b], Ke[b], cache)
            else:
                S = stiffness.second_piola(self.lattice, u[b], sig[b], cache)
                K, _ = stiffness.assemble(self.lattice, Ge[b], Ke[b], cache, u[b], S)
            return stiffness.apply_dirichlet(K, fixed)

        # members whose effective moduli are within a factor GROUP_RATIO of a group's first
        # member share its preconditioner (kappa grows at most by that factor); others get one
        reps, group_of, precs = [], np.zeros(self.B, int), []
        for b in range(self.B):
            g = next((i for i, r in enumerate(reps)
                      if max(np.max(np.abs(np.log(Ge[b] / Ge[r]))),
                             np.max(np.abs(np.log(Ke[b] / Ke[r])))) < math.log(GROUP_RATIO)), None)
            if g is None:
                reps.append(b)
                g = len(reps) - 1
            group_of[b] = g
        # Lanczos Ritz values approach l_min from above. A rebuild of a group whose members
        # share the first member's moduli (within 5 %) keeps the bounds of the last build: a
        # Lanczos there never came out lower (coarse protocol, 6 rebuilds: l_min 0.294-0.324
        # against 0.292 first) and a low l_min only slows the momentum; l_max, the stability
        # bound, is measured anew on the true tangent below. Other members run a shorter
        # Lanczos and keep the lower l_min. Both are refined from the iterates as they go.
        prev = getattr(self, "_bounds_prev", None)
        if prev is not None and prev[0].shape != (self.B,):
            prev = None
        lo, hi = np.zeros(self.B), np.zeros(self.B)
        for g, r in enumerate(reps):
            A0 = tangent(r)
            Mg = precondition.build(self.base.solver.preconditioner, A0, self.lattice, fixed,
                                    backend=self._mg_backend(),
                                    sweeps=self._mg_sweeps())
            precs.append(Mg)
            mem = np.flatnonzero(group_of == g)
            alike = [b == r or (np.max(np.abs(Ge[b] / Ge[r] - 1)) <= 0.05
                                and np.max(np.abs(Ke[b] / Ke[r] - 1)) <= 0.05) for b in mem]
            if prev is not None and all(alike) and np.array_equal(prev[2][mem], group_of[mem]):
                lo[mem], hi[mem] = prev[0][mem], prev[1][mem]
                continue
            lz = 24 if prev is None else 12
            rhs = (self.g[r] * self.free).reshape(-1, 1)
            l0, h0 = precondition.lanczos_extremes(A0, Mg, rhs, iters=lz)
            for b, same in zip(mem, alike):   # members with other moduli: own estimate
                lo[b], hi[b] = (l0[0], h0[0]) if same else \
                    (x[0] for x in precondition.lanczos_extremes(tangent(b), Mg, rhs, iters=lz))
                if prev is not None:
                    lo[b] = min(lo[b], prev[0][b])
        self._bounds_prev = (lo.copy(), hi.copy(), group_of.copy())
        M = precs[0] if len(precs) == 1 else precondition.PerMember(precs, group_of)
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
        if u is not None and sv.kinematics == "large":
            # the assembled tangent is approximate: measure l_max on the true one
            # with the exact (direct) inverse the Lanczos bounds are 1: everything rests on
            # this estimate, so it starts afresh (warm, it stayed on an old mode at the
            # release of a fine ring lattice: l_max 1.1 against 4.7, and the step diverged)
            exact = getattr(M, "name", "") == "direct"
            # a member with its group's moduli (within 5 %) and effects shares its l_max (an
            # anchored ensemble's members: one estimate instead of B)
            twin = np.arange(self.B)
            for b in range(self.B):
                r = reps[group_of[b]]
                if (np.max(np.abs(Ge[b] / Ge[r] - 1)) <= 0.05 and np.max(np.abs(Ke[b] / Ke[r] - 1))
                        <= 0.05 and self.scenes[b].effects == self.scenes[r].effects):
                    twin[b] = r
            lmax = self.dr.estimate_lmax(u, iters=24 if exact else 12, fresh=exact,
                                         members=np.unique(twin))
            self.dr.hi = np.maximum(hi, 1.15 * lmax[twin])
        self._built_for = Ge
        self._stale = False
        self._its_after_build = None
        self.info.setdefault("preconditioner_builds", []).append(
            {"dt_s": dt, "seconds": round(time.time() - t0, 3), "kappa": float(hi[0] / lo[0]),
             "levels": getattr(M, "describe", lambda: "")()})

    # ---- outputs -----------------------------------------------------------------------
    def _mg_backend(self):
        """solver.multigrid_backend; auto: the Taichi V-cycle with the device loop, the host
        (scipy) cycle with the host loop, each the faster beside its loop (docs/history.md,
        Solver: the V-cycle timings)."""
        b = self.base.solver.multigrid_backend
        if b == "auto":
            b = "host" if self.arch == "cpu" and self._dr_backend() == "host" else "taichi"
        return b

    DEVICE_LOOP_DOFS = 40_000      # CPU: the device loop above this many dofs
    FEW_SWEEPS_DOFS = 40_000       # one member above this many dofs: 2 V-cycle sweeps

    def _mg_sweeps(self) -> int:
        """solver.multigrid_sweeps; auto (0): a sweep costs about one sparse product of the
        level, and on a large lattice the cycle outweighs the force kernel of one member, so
        fewer sweeps (more, cheaper iterations) pay; with more members the force kernel
        grows and the stronger cycle pays again. Measured, young in vivo protocol, 2 cores:
        standard (88,209 dofs), one member: 2 sweeps 356.6 s (2,169 DR iterations), 4 sweeps
        403.2 s (1,692); coarse (8,619 dofs): 4 sweeps 31.6 s, 2 sweeps 33.2 s; coarse, 8
        members: 4 sweeps 112.9 s, 8 sweeps 141.9 s (docs/solver.md)."""
        n = self.base.solver.multigrid_sweeps
        if n > 0:
            return n
        return 2 if self.B == 1 and self.lattice.n_dofs > self.FEW_SWEEPS_DOFS else 4

    def _check_every(self) -> int:
        """Iterations between the device loop's convergence checks: on the CPU a check (B
        norms read from memory the host shares) costs far less than an iteration, so every
        one (no member runs past convergence; the host loop's iterates: tiny protocol 728 ->
        602 iterations); on a GPU a read synchronises the device, so every 4th (section 6)."""
        k = self.base.solver.check_every
        if k > 0:
            return k
        from .solver.runtime import info
        actual = info().get("actual", "")                 # e.g. Arch.x64, Arch.cuda
        gpu = any(g in actual for g in ("cuda", "vulkan", "metal", "opengl", "amdgpu", "dx"))
        return 4 if gpu else 1

    def _dr_backend(self):
        """solver.dr_backend; auto: the device-resident loop on a GPU (no host round trip of
        the vectors inside the iteration); on the CPU the numpy loop (zero-copy there) on
        small lattices, the device loop with the Taichi V-cycle on large ones (measured,
        young in vivo protocol, 2 cores: coarse, 8,619 dofs, host 18.8 s vs device 23.0 s;
        standard, 88,209 dofs, host 373.9 s vs device 321.5 s; the switch lies between)."""
        b = self.base.solver.dr_backend
        if b == "auto":
            b = ("host" if self.arch == "cpu" and self.lattice.n_dofs <= self.DEVICE_LOOP_DOFS
                 else "device")
        return b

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
        """u_z and sigma_zz at the probe nodes for every member: (B, n_probes) each."""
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
        """Run the schedule for all members. recorders: list of B Recorder or None."""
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
        u = np.zeros((B, self.lattice.n_nodes, 3))
        times, phases, pres = [0.0], ["ramp"], [np.zeros(B)]
        uz0, szz0, _, _ = self.probe_values()
        uzs, szzs, its, ress = [uz0], [szz0], [np.zeros(B, int)], [np.zeros(B)]
        status = ["ok"] * B
        alive = np.ones(B, dtype=bool)
        prog = Progress(self.base.name, sched.total_s, self.quiet)
        snaps = self._snapshot_times()
        for rec in recorders or []:
            if rec is not None:
                rec.step(0.0, "ramp", 0.0, uz0[0] * 0, szz0[0] * 0, 0, 0.0)
        stepper = (AdaptiveSteps(self, sched) if adaptive else
                   FixedSteps(jetmod.time_grid(sched, dt_scale)))
        t, u_prev, dt_prev = 0.0, None, None
        u_prev2, dt_prev2, t_prev2 = None, None, None
        release = sched.ramp_s + sched.dwell_s
        seg_start = 0.0          # where the curve's smooth piece began (ramp end, release)
        self._fext_prev = None
        load_scale = np.zeros(B)               # the largest load so far: the force scale
        n, interrupted = 0, False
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
                u0, pred, order = u.copy(), None, 0
                smooth = u_prev is not None and stepper.smooth(t, t_new)
                # the parabola needs three states of one smooth piece and a step that does
                # not jump in size (a fixed schedule's phase change): else it overshoots
                if smooth and t_prev2 is not None and t_prev2 >= seg_start - 1e-9 \
                        and dt <= 2.0 * dt_prev * (1 + 1e-9):
                    pred = quadratic_extrapolation(u_prev2, u_prev, u, dt_prev2, dt_prev, dt)
                    u0, order = pred, 3                # local gap ~ dt^3 u'''
                elif smooth:
                    pred = u + (dt / dt_prev) * (u - u_prev)       # local gap ~ dt^2 u''
                    u0 = u + min(dt / dt_prev, 1.0) * (u - u_prev)
                    order = 2
                members = np.flatnonzero(alive)
                self.dr.load_scale = load_scale
                if self.anchor and alive[0] and members.size > 1:
                    u_new, st = self._anchored_solve(u0, fext, members, self._load_fn(fext))
                else:
                    u_new, st = self.dr.solve(u0, fext, members, self._load_fn(fext))
                if not st.converged[alive].all() and not getattr(self, "_continuing", False):
                    u_new, st = self._continuation(u, fext, t_new, members)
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
                if abs(t_new - sched.ramp_s) < 1e-9 or t <= release + 1e-9 < t_new:
                    seg_start = t_new
                t_prev2 = t - dt_prev if dt_prev is not None else None
                u_prev2, dt_prev2 = u_prev, dt_prev
                u_prev, dt_prev, u, t = u, dt, u_new, t_new
                n += 1
                times.append(t); phases.append(phase); pres.append(frac * self.p_peak)
                uzs.append(uz); szzs.append(szz); its.append(st.iterations); ress.append(st.residual)
                for b, rec in enumerate(recorders or []):
                    if rec is None:
                        continue
                    rec.step(t, phase, frac[b] * self.p_peak[b], uz[b], szz[b],
                             int(st.iterations[b]), float(st.residual[b]))
                    for label in [lab for ts, lab in snaps if abs(ts - t) < 1e-9]:
                        rec.snapshot(t, label, ufull[b], sig[b])
                prog.update(t, n, phase, int(st.iterations[alive].max() if alive.any() else 0),
                            float(st.residual[alive].max() if alive.any() else 0))
        except KeyboardInterrupt:
            interrupted = True
            status = ["interrupted at t = %.4g s" % t if s == "ok" else s for s in status]
        finally:
            prog.done()
        wall = time.time() - wall0
        its_arr = np.array(its)
        out = []
        for b in range(B):
            info = dict(self.info, steps=n, total_dr_iterations=int(its_arr[:, b].sum()),
                        mean_dr_iterations=float(its_arr[1:, b].mean()) if n else 0.0,
                        max_dr_iterations=int(its_arr[:, b].max()))
            r = RunResult(self.scenes[b], np.array(times), list(phases),
                          np.array(pres)[:, b], np.array(uzs)[:, b], np.array(szzs)[:, b],
                          its_arr[:, b], np.array(ress)[:, b], status[b], wall, info,
                          interrupted=interrupted)
            obs = -r.probe_uz_m[:, 0]
            for e in self.effects:
                if e.hook == "measurement":
                    obs = e.observe(r.time_s, obs, self.base.schedule, b)
            r.observed_m = None if obs is None or np.array_equal(obs, -r.probe_uz_m[:, 0]) else obs
            out.append(r)
        return out

    def _anchored_solve(self, u0, fext, members, load_fn):
        """Section 6, one step of an anchored ensemble: member 0 relaxes first, then every
        other member from its own start shifted by member 0's correction, u0_b + (u_0 -
        u0_0): the predictor's error is common to members that differ a little, so they
        start near equilibrium and need fewer iterations (the same equilibrium is sought;
        only the start differs, so members agree with their single runs to the tolerance,
        not to round-off). If member 0 fails, the step is relaxed jointly as usual."""
        ua, sa = self.dr.solve(u0, fext, [0], load_fn)
        if not sa.converged[0]:
            return self.dr.solve(u0, fext, members, load_fn)
        start = u0 + (ua[0] - u0[0])[None]
        start[0] = ua[0]
        rest = members[members != 0]
        ub, sb = self.dr.solve(start, fext, rest, load_fn)
        residual = sb.residual.copy()
        residual[0] = sa.residual[0]
        st = StepStats(sa.iterations + sb.iterations, residual, sa.converged | sb.converged,
                       sa.restarts + sb.restarts, list(sa.messages) + list(sb.messages))
        return ub, st

    def load_fraction(self, t):
        """Per-member p0(t) / p0_peak: the schedule (docs/physics.md 2), then the load effects."""
        frac = np.full(self.B, float(jetmod.pressure_fraction(t, self.base.schedule)))
        for e in self.effects:
            if e.hook == "load":
                frac = e.load_fraction(t, frac, self.base.schedule)
        return frac

    def _load_fn(self, fext):
        """f_ext(u) when the load depends on the deformation (a follower pressure, or an
        effect that makes it depend on the deflection), else None (dead load)."""
        fx = [e for e in self.effects if e.hook == "load" and e.load_factor(np.zeros(self.B)) is not None]
        follower = [s.jet.follower for s in self.scenes]
        if not fx and not any(follower):
            return None
        top = self.lattice.top_node
        # the amplitude of each member's load: f_ext = amp * g for the dead pattern g
        gn = np.einsum("bni,bni->b", self.g, self.g)
        amp = np.einsum("bni,bni->b", fext, self.g) / np.maximum(gn, 1e-300)

        def fn(u):
            w = -u[:, top, 2]
            factor = np.ones(self.B)
            for e in fx:
                factor = factor * e.load_factor(w)
            out = fext * factor[:, None, None]
            for b in np.flatnonzero(follower):
                out[b] = amp[b] * factor[b] * jetmod.follower_load(self.lattice, u[b],
                                                                    self.scenes[b].jet.a_m)
            return out
        return fn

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


def quadratic_extrapolation(u0, u1, u2, h1, h2, h):
    """u at t2 + h from the parabola through (t2 - h2 - h1, u0), (t2 - h2, u1), (t2, u2):
    the predictor of a step (Lagrange weights); its gap to the converged step ~ h^3 d3u/dt3."""
    a, b, s = -(h1 + h2), -h2, h                    # the nodes relative to t2, the target
    w0 = (s - b) * s / ((a - b) * a)
    w1 = (s - a) * s / ((b - a) * b)
    w2 = (s - a) * (s - b) / (a * b)
    return w0 * u0 + w1 * u1 + w2 * u2


class FixedSteps:
    """The paper's fixed steps per phase (0.1 s ramp, 0.001 s dwell, 1 s return)."""

    def __init__(self, grid):
        self.grid = grid
        self.i = 0

    def done(self, t):
        return self.i >= len(self.grid) - 1

    def next_dt(self, t):
        return self.grid[self.i + 1] - self.grid[self.i]

    def smooth(self, t0, t1):
        return True

    def jumps(self, t0, t1):
        return False

    def check(self, sim, t, dt, st, u_new=None, pred=None, order=0):
        self.i += 1
        return True, None

    def retry(self, dt):
        pass


class AdaptiveSteps:
    """Rate-driven steps (fast-solver issue, item 4).

    - ramp: the load may change by at most `load_tol` of its peak per step;
    - everywhere: the local error of the step, measured as the gap between the converged
      displacement and its extrapolation from the last three steps (quadratic, the gap
      ~ dt^3 u''', the order of the step's own error: the Maxwell update is exact for a
      strain linear in the step) or, just after a kink or jump, the last two (linear,
      ~ dt^2 u''), must stay below `adaptive_tol` times the peak deflection; and the
      Maxwell overstress may change by at most `q_tol` of its peak (the viscoelastic rate).
    A step over 2x the tolerance is redone with half the step. The step just after the
    release is short (dt_dwell_s, at most tau/50): an instantaneous jump is not a rate."""

    load_tol = 0.15
    q_tol = 0.25

    def __init__(self, sim, sched):
        self.s = sched
        self.release = sched.ramp_s + sched.dwell_s
        self.end = sched.total_s
        self.dt = min(sched.dt_ramp_s, sched.ramp_s)
        self.q_peak = np.zeros(sim.B)
        self.u_peak = 1e-9
        self.top = sim.lattice.top_node
        self.tau_min = float(np.nanmin(np.where(sim.tau_d > 0, sim.tau_d, np.inf)))

    def done(self, t):
        return t >= self.end - 1e-9

    def next_dt(self, t):
        s = self.s
        dt = self.dt
        if t < s.ramp_s - 1e-12:                  # ramp: bound the load increment
            df = 2.0 * max(t, 1e-6) / s.ramp_s ** 2 if s.ramp_shape == "linear_flux" else 1 / s.ramp_s
            dt = min(dt, self.load_tol / df, s.dt_ramp_s * 5)
        if abs(t - self.release) < 1e-9 and s.return_s > 0:
            dt = min(s.dt_dwell_s, 0.02 * self.tau_min)   # first step after the release
        elif abs(t - s.ramp_s) < 1e-9 and s.dwell_s > 0:
            # the load stops rising: the ramp's overstress relaxes as exp(-t / tau), a
            # change of 1 - exp(-0.5) = 39 % in tau / 2, within the q-rate bound of check
            dt = min(dt, 0.5 * self.tau_min)
        dt = float(np.clip(dt, s.dt_min_s, s.dt_max_s))
        for tb in (s.ramp_s, self.release, self.end):     # land exactly on the next boundary
            if t < tb - 1e-9:
                if t + 1.2 * dt >= tb:
                    dt = tb - t
                break
        return dt

    def smooth(self, t0, t1):
        # no extrapolation across the release, nor from the jump step itself, nor from the
        # end of the ramp (the load rate jumps to zero there: a kink, not a curvature)
        kink = self.s.dwell_s > 0 and abs(t0 - self.s.ramp_s) < 1e-9
        return not self.jumps(t0, t1) and not self.after_jump and not kink

    def jumps(self, t0, t1):
        return t0 <= self.release + 1e-9 < t1

    after_jump = False

    def check(self, sim, t, dt, st, u_new=None, pred=None, order=2):
        sim.k.overstress_change()
        dq = np.sqrt(np.maximum(sim.k.dq2.to_numpy(), 0))
        q = np.sqrt(np.maximum(sim.k.q2.to_numpy(), 0))
        self.q_peak = np.maximum(self.q_peak, q)
        rho_q = float(np.max(dq / np.maximum(self.q_peak, 1e-300))) / self.q_tol
        top = float(np.max(np.abs(u_new[:, self.top, 2])))
        self.u_peak = max(self.u_peak, top)
        jump = t <= self.release + 1e-9 < t + dt
        in_ramp = t + dt <= self.s.ramp_s + 1e-9
        scale = self.u_peak
        if in_ramp:      # early in the ramp, measure against the projected peak deflection
            frac = float(jetmod.pressure_fraction(t + dt, self.s))
            scale = max(scale, top / max(frac, 1e-3))
        rho_u = 0.0
        if pred is not None:
            rho_u = float(np.max(np.abs(u_new - pred))) / scale / self.s.adaptive_tol
        if in_ramp:
            rho_q = 0.0
        if not jump and max(rho_u, rho_q) > 2.0 and dt > 2 * self.s.dt_min_s:
            return False, 0.5 * dt
        self.after_jump = jump
        # each bound scales as dt^p: the gap of a predictor of order p (2: linear, 3:
        # quadratic); the overstress change as dt, grown at the square root to stay gentle
        grow = 2.0
        if not jump:
            for rho, p in ((rho_u, max(order, 2)), (rho_q, 2)):
                if rho > 1e-12:
                    grow = min(grow, 0.9 / rho ** (1.0 / p))
        self.dt = dt * float(np.clip(grow, 0.5, 2.0))
        if _DEBUG:
            log.debug(f"    rho_u {rho_u:.3g} (order {order}) rho_q {rho_q:.3g}")
        return True, None

    def retry(self, dt):
        self.dt = dt

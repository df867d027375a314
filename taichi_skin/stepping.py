"""A run's time steps: the fixed steps of the schedule or rate-driven (adaptive) ones, the
predictor of a step's start, the anchored ensemble's relaxation of a step, and the progress
line (docs/physics.md section 6).

A stepper answers the time loop of `simulate.Simulation.run`: `done(t)`, `next_dt(t)`,
`smooth(t0, t1)` (may the predictor extrapolate across this step), `jumps(t0, t1)` (does the
load jump inside it), `check(sim, t, dt, st, u_new, pred, order)` -> (accept, dt to retry
with) and `retry(dt)`.
"""
from __future__ import annotations

import logging
import os
import sys
import time

import numpy as np

from . import jet as jetmod
from .solver.relax import StepStats

_DEBUG = bool(os.environ.get("TAICHI_SKIN_DEBUG"))   # step traces (log.debug: --verbose)
log = logging.getLogger(__name__)


def quadratic_extrapolation(u0, u1, u2, h1, h2, h):
    """u at t2 + h from the parabola through (t2 - h2 - h1, u0), (t2 - h2, u1), (t2, u2):
    the predictor of a step (Lagrange weights); its gap to the converged step ~ h^3 d3u/dt3.

    Parameters
    ----------
    u0, u1, u2 : ndarray
        The last three accepted states, oldest first.
    h1, h2 : float
        The two steps between them.
    h : float
        The step to extrapolate over.

    Returns
    -------
    ndarray
    """
    a, b, s = -(h1 + h2), -h2, h                    # the nodes relative to t2, the target
    w0 = (s - b) * s / ((a - b) * a)
    w1 = (s - a) * s / ((b - a) * b)
    w2 = (s - a) * (s - b) / (a * b)
    return w0 * u0 + w1 * u1 + w2 * u2


def anchored_solve(dr, u0, fext, members, load_fn):
    """Section 6, one step of an anchored ensemble: member 0 relaxes first, then every other
    member from its own start shifted by member 0's correction, u0_b + (u_0 - u0_0): the
    predictor's error is common to members that differ a little, so they start near
    equilibrium and need fewer iterations (the same equilibrium is sought; only the start
    differs, so members agree with their single runs to the tolerance, not to round-off).
    If member 0 fails, the step is relaxed jointly as usual.

    Parameters
    ----------
    dr : DynamicRelaxation or DeviceRelaxation
        The run's DR solver.
    u0 : ndarray (B, n_nodes, 3)
        The members' starts.
    fext : ndarray (B, n_nodes, 3)
        The step's load.
    members : ndarray of int
        The members to relax (0 among them).
    load_fn : callable or None
        f_ext(u) for a deformation-dependent load (jet.load_function).

    Returns
    -------
    u : ndarray (B, n_nodes, 3)
    stats : StepStats
        Both solves' iterations and restarts summed.
    """
    ua, sa = dr.solve(u0, fext, [0], load_fn)
    if not sa.converged[0]:
        return dr.solve(u0, fext, members, load_fn)
    start = u0 + (ua[0] - u0[0])[None]
    start[0] = ua[0]
    rest = members[members != 0]
    ub, sb = dr.solve(start, fext, rest, load_fn)
    residual = sb.residual.copy()
    residual[0] = sa.residual[0]
    st = StepStats(sa.iterations + sb.iterations, residual, sa.converged | sb.converged,
                   sa.restarts + sb.restarts, list(sa.messages) + list(sb.messages))
    return ub, st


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


class StepPredictor:
    """The start of each step's relaxation, extrapolated from the last accepted states: a
    parabola through three states of one smooth piece of the curve, a line through two, or
    the last state (the first step, across a jump)."""

    def __init__(self, u: np.ndarray):
        self.u, self.u_prev, self.u_prev2 = u, None, None
        self.dt_prev, self.dt_prev2, self.t_prev2 = None, None, None
        self.seg_start = 0.0     # where the curve's smooth piece began (ramp end, release)

    def start(self, dt: float, smooth: bool):
        """(u0, pred, order) for a step dt: the start, the extrapolation the stepper measures
        its error against (None without one) and that gap's order in dt."""
        u, u_prev = self.u, self.u_prev
        u0, pred, order = u.copy(), None, 0
        # the parabola needs three states of one smooth piece and a step that does
        # not jump in size (a fixed schedule's phase change): else it overshoots
        if smooth and self.t_prev2 is not None and self.t_prev2 >= self.seg_start - 1e-9 \
                and dt <= 2.0 * self.dt_prev * (1 + 1e-9):
            pred = quadratic_extrapolation(self.u_prev2, u_prev, u, self.dt_prev2,
                                           self.dt_prev, dt)
            u0, order = pred, 3                # local gap ~ dt^3 u'''
        elif smooth:
            pred = u + (dt / self.dt_prev) * (u - u_prev)       # local gap ~ dt^2 u''
            u0 = u + min(dt / self.dt_prev, 1.0) * (u - u_prev)
            order = 2
        return u0, pred, order

    def accept(self, t: float, t_new: float, dt: float, u_new: np.ndarray, new_piece: bool):
        """The step from t to t_new = t + dt accepted with state u_new; new_piece: a kink or a
        jump ends there, so the next parabola starts afresh."""
        if new_piece:
            self.seg_start = t_new
        self.t_prev2 = t - self.dt_prev if self.dt_prev is not None else None
        self.u_prev2, self.dt_prev2 = self.u_prev, self.dt_prev
        self.u_prev, self.dt_prev, self.u = self.u, dt, u_new

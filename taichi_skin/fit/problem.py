"""The least-squares problem of a fit: r(x) = (data - model) / sigma and its Jacobian.

x = ln(p / p_start). One `Evaluation` per point x, cached by x, so that the optimiser's
residual (`fun`) and Jacobian (`jac`) at the same x cost one solve.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..forward import measurement_sigma, sample_model, solve_members
from ..solver.relax import ConvergenceError
from .options import FitOptions
from .params import FreeParam, member_sets

log = logging.getLogger(__name__)


@dataclass
class Evaluation:
    """One model evaluation at x: the nominal curves, the residual and (where asked) the
    Jacobian.

    `r`, `chi2` and `rmse_m` are None where the nominal run failed (`ok` False). `J` is the
    Jacobian handed to the optimiser; with a cheaper Jacobian lattice `J_cheap` is that
    lattice's (scaled by `cheap_scale`) and `J` its secant-corrected form, set once the
    optimiser asks for it.
    """
    index: int
    x: np.ndarray
    values: list[float]
    ok: bool
    failed: list = field(default_factory=list)       # (member, status) of failed runs
    bad_columns: list[int] = field(default_factory=list)
    wall_s: float = 0.0
    models: list[np.ndarray] = field(default_factory=list)   # nominal curve (m) per measurement
    jacobian_wall_s: float = 0.0
    reused: bool = False                             # the start's curves, solved by the caller
    r: np.ndarray | None = None
    chi2: float | None = None
    rmse_m: float | None = None
    J: np.ndarray | None = None
    J_cheap: np.ndarray | None = None
    cheap_scale: float | None = None

    @property
    def has_jacobian(self) -> bool:
        """Whether a Jacobian (exact or cheap) has been computed here."""
        return self.J is not None or self.J_cheap is not None


@dataclass
class Iteration:
    """One accepted iterate: its number, the evaluation it is, values, RMSE (m) and chi2."""
    iteration: int
    evaluation: int
    values: list[float]
    rmse_m: float
    chi2: float


@dataclass
class EvaluationRecord:
    """What a fit reports of one model evaluation (`FitResult.evaluations`)."""
    index: int
    values: list[float]
    ok: bool
    wall_s: float
    reused: bool
    rmse_m: float | None
    chi2: float | None

    @classmethod
    def of(cls, ev: Evaluation) -> "EvaluationRecord":
        """The record of an evaluation."""
        return cls(ev.index, ev.values, ev.ok, ev.wall_s, ev.reused, ev.rmse_m, ev.chi2)


def lattice_scale(fine, cheap) -> float:
    """The least-squares factor that maps a cheaper lattice's curve onto the fit lattice's.

    Parameters
    ----------
    fine, cheap : numpy.ndarray
        The two lattices' curves at the same parameters and samples.

    Returns
    -------
    float
        argmin_k |fine - k cheap|; 1 where the cheap curve is zero. A stiffer lattice's
        sensitivities scale with it.
    """
    cc = float(cheap @ cheap)
    return float(fine @ cheap) / cc if cc > 0 else 1.0


Solve = Callable[[list, list], tuple[list, list]]


def solve_curves(groups, members: list[dict], sigma: dict) -> tuple[list, list]:
    """Run the members on each protocol group and sample them at the measurements' times.

    Parameters
    ----------
    groups : list of ProtocolGroup
        The protocols and their measurements (`forward.protocol_groups`).
    members : list of dict
        Scene overrides of each ensemble member.
    sigma : dict
        {id(measurement): its sigma array (m)}.

    Returns
    -------
    runs : list of list
        Per member, the model over sigma at every measurement's times, in the order of the
        groups' measurements; None where that member's run failed.
    failed : list of tuple
        (member index, status) of each failed run.
    """
    out, failed = [[] for _ in members], []
    for g in groups:
        try:
            results = solve_members(g.scene, members, anchor=True)   # quiet; Jacobian members
            status = [r.status for r in results]
        except ConvergenceError as exc:
            # a single run (the residual of a cheap-Jacobian fit) raises where an ensemble
            # member would only fail: the same failure, so that the optimiser steps back
            results, status = None, [str(exc)] * len(members)
        if results is not None and any(r.interrupted for r in results):
            raise KeyboardInterrupt            # Ctrl-C in a solve ends the fit, not a step
        failed += [(b, st) for b, st in enumerate(status) if st != "ok"]
        for m in g.measurements:
            s = sigma[id(m)]
            for b, st in enumerate(status):
                out[b].append(sample_model(results[b], m) / s if st == "ok" else None)
    return out, failed


def _columns(runs, hs):
    """Forward-difference columns -(u_j - u_0)/h_j (0 where a perturbed run failed)."""
    u0 = runs[0]
    base = np.concatenate(u0)

    def perturbed(j):
        return np.concatenate([u if u is not None else a for u, a in zip(runs[j + 1], u0)])
    return np.column_stack([-(perturbed(j) - base) / h for j, h in enumerate(hs)])


class SecantCorrection:
    """The Broyden correction C of a cheap Jacobian, J = J_cheap(x) + C.

    At each accepted point C is updated so that J maps the last step onto the fit lattice's
    own residual change (J s = r_k - r_k-1): the cheap lattice's sensitivities are corrected
    along every direction the optimiser has moved in (without it the steps overshoot: linear
    convergence at the cheap/fine sensitivity ratio).
    """

    def __init__(self):
        self._last, self._C = None, None

    def corrected(self, x, r, J_cheap) -> np.ndarray:
        """The corrected Jacobian at the accepted point x with residual r.

        Parameters
        ----------
        x : numpy.ndarray of shape (n,)
            The point (ln p / p_start).
        r : numpy.ndarray of shape (N,)
            The fit lattice's weighted residual there.
        J_cheap : numpy.ndarray of shape (N, n)
            The cheap lattice's (scaled) Jacobian there.

        Returns
        -------
        numpy.ndarray of shape (N, n)
            J_cheap + C, C updated by the step from the previous point.
        """
        if self._last is not None:
            x0, r0 = self._last
            s = x - x0
            if float(s @ s) > 1e-24:
                pred = (J_cheap + self._C) @ s
                self._C = self._C + np.outer(r - r0 - pred, s) / float(s @ s)
        else:
            self._C = np.zeros_like(J_cheap)
        self._last = (x.copy(), r.copy())
        return J_cheap + self._C


class Problem:
    """The weighted residual r(x) = (data - model)/sigma and its Jacobian, x = ln(p/p_start).

    Exact mode (no jacobian_groups): both from one ensemble evaluation per protocol (the
    nominal set and one forward-difference member per parameter). With jacobian_groups (the
    same protocols on a cheaper lattice) the residual comes from a single run on the fit
    lattice and the Jacobian, only where the optimiser asks for one, from an ensemble on the
    cheap lattice: a Gauss-Newton with the cheap lattice's sensitivities (scaled by the ratio
    of the two lattices' curves), corrected by Broyden secant updates from the fit lattice's
    own residuals (docs/fitting.md). Evaluations are cached by x.

    Parameters
    ----------
    groups : list of ProtocolGroup
        The measurements by protocol, on the fit lattice.
    params : list of FreeParam
        The free parameters.
    p_start : array of shape (n,)
        Their start values (x = 0).
    reach : array of shape (n,), optional
        |bound| a forward step ln|p| + h moves towards (the upper one, the lower where
        p < 0); a step that would cross it is taken backwards. Default: none.
    jacobian_groups : list of ProtocolGroup, optional
        The same measurements on a cheaper lattice, for the Jacobian.
    start_models : dict, optional
        {id(measurement): model (m) at x = 0 on the fit lattice}: the first evaluation takes
        them instead of a solve (with jacobian_groups only).
    solve : callable, optional
        `solve(groups, members) -> (runs, failed)` as `solve_curves` (default, with the
        measurements' sigma).
    options : FitOptions, optional
        The step and quiet of the fit.

    Attributes
    ----------
    evaluations : list of Evaluation
        Every evaluation, trial points included.
    iterations : list of Iteration
        The accepted iterates (the points where the optimiser asked for a Jacobian).
    warnings : list of str
        Failed perturbed runs.
    n_solves, n_member_runs : int
        Ensemble solves and parameter sets run.
    on_iterate : callable, optional
        `on_iterate(problem, evaluation)`, called at each new accepted iterate (the fit's
        `StopRules`); it may raise to stop the optimiser.
    """

    def __init__(self, groups, params: list[FreeParam], p_start, *, reach=None,
                 jacobian_groups=None, start_models: dict | None = None,
                 solve: Solve | None = None, options: FitOptions | None = None):
        opts = options or FitOptions()
        self.groups, self.params, self.p0 = groups, params, np.asarray(p_start, float)
        self.jgroups = jacobian_groups
        self.start_models = start_models
        self.h, self.quiet = opts.step, opts.quiet
        self.reach = np.full(len(params), np.inf) if reach is None else np.abs(reach)
        self.ms = [m for g in groups for m in g.measurements]
        self.sig = {id(m): measurement_sigma(m) for m in self.ms}
        self._scale = {id(m): self.sig[id(m)][0] for m in self.ms}
        self._solve_fn = solve or (lambda gs, members: solve_curves(gs, members, self._scale))
        self.data = np.concatenate([m.deflection_m / self._scale[id(m)] for m in self.ms])
        self.cache: dict[bytes, Evaluation] = {}
        self.evaluations: list[Evaluation] = []
        self.iterations: list[Iteration] = []
        self.n_solves = 0
        self.n_member_runs = 0
        self.warnings: list[str] = []
        self.on_iterate: Callable | None = None
        self._secant = SecantCorrection()         # of a cheap Jacobian

    def values(self, x) -> np.ndarray:
        """The parameter values p_start e^x."""
        return self.p0 * np.exp(np.asarray(x, float))

    def sigma_of(self, m) -> tuple[np.ndarray, str]:
        """A measurement's sigma (m) and where it came from (`forward.measurement_sigma`)."""
        return self.sig[id(m)]

    def _solve(self, groups, members):
        """Per member, the model over sigma in the order of self.ms; and the failures."""
        runs, failed = self._solve_fn(groups, members)
        self.n_solves += len(groups)
        self.n_member_runs += len(groups) * len(members)
        order = {id(m): i for i, m in enumerate(m for g in groups for m in g.measurements)}
        return [[per[order[id(m)]] for m in self.ms] for per in runs], failed

    def _steps(self, p):
        """Forward differences (ln|p| + h), backward where that would cross the bound it nears."""
        return np.where(np.abs(p) * math.exp(self.h) > self.reach, -self.h, self.h)

    def _nominal(self, x, p, hs, members) -> Evaluation:
        """A new evaluation at x: the nominal curves (and, exact mode, the Jacobian)."""
        t0 = time.time()
        reuse = self.start_models is not None and self.jgroups is not None and not x.any()
        if reuse:                         # the start's curves, solved by the caller
            runs = [[self.start_models[id(m)] / self._scale[id(m)] for m in self.ms]]
            failed = []
        else:
            runs, failed = self._solve(self.groups, members if self.jgroups is None
                                       else members[:1])
        ok = all(u is not None for u in runs[0])
        models = [(u if u is not None else np.full(m.time_s.shape, np.nan))
                  * self._scale[id(m)] for u, m in zip(runs[0], self.ms)]
        ev = Evaluation(index=len(self.evaluations), x=x.copy(), values=p.tolist(), ok=ok,
                        failed=failed, models=models, reused=reuse)
        if ok:
            r = self.data - np.concatenate(runs[0])
            scale = np.concatenate([self._scale[id(m)] for m in self.ms])
            ev.r, ev.chi2 = r, float(r @ r)
            ev.rmse_m = float(np.sqrt(np.mean((r * scale) ** 2)))
            if self.jgroups is None:
                ev.J = _columns(runs, hs)
                ev.bad_columns = sorted({b - 1 for b, _ in failed if b > 0})
        ev.wall_s = time.time() - t0
        if not self.quiet:
            txt = ", ".join(f"{q.name}={v:.5g}" for q, v in zip(self.params, p))
            rm = f"RMSE {ev.rmse_m * 1e6:.3f} um" if ok else "model failed"
            how = "reused" if reuse else f"{ev.wall_s:.1f} s"
            log.info("  evaluation %d: %s: %s (%s)", ev.index + 1, txt, rm, how)
        return ev

    def _cheap_jacobian(self, ev: Evaluation, hs, members) -> None:
        """The cheap lattice's ensemble at ev: J_cheap, cheap_scale and the bad columns."""
        t1 = time.time()
        runs, failed = self._solve(self.jgroups, members)
        if any(u is None for u in runs[0]):
            runs[0] = [u if u is not None else np.zeros(m.time_s.shape)
                       for u, m in zip(runs[0], self.ms)]
            failed.append((0, "nominal run of the Jacobian lattice"))
        # the cheap lattice is stiffer (tiny deflects ~0.7x coarse on the young protocol)
        # and its sensitivities with it: scaled by the least-squares ratio of the two
        # lattices' curves here, the first steps do not overshoot by its inverse; the
        # secant correction takes what a common factor leaves
        ok0 = not any(b == 0 for b, _ in failed)
        ev.cheap_scale = (lattice_scale(self.data - ev.r, np.concatenate(runs[0]))
                          if ok0 else 1.0)
        ev.J_cheap = ev.cheap_scale * _columns(runs, hs)
        bad = {b - 1 for b, _ in failed if b > 0}
        ev.bad_columns = sorted(range(len(hs)) if any(b == 0 for b, _ in failed) else bad)
        ev.jacobian_wall_s = time.time() - t1
        ev.wall_s += ev.jacobian_wall_s

    def evaluate(self, x, jac: bool = True) -> Evaluation:
        """The evaluation at x (cached), with its Jacobian if jac.

        Parameters
        ----------
        x : array of shape (n,)
            ln(p / p_start).
        jac : bool
            Also the Jacobian (with a cheap lattice: its ensemble, solved here if not yet).

        Returns
        -------
        Evaluation
            New evaluations are appended to `evaluations`.
        """
        x = np.asarray(x, float)
        key = x.tobytes()
        ev = self.cache.get(key)
        if ev is not None and (not jac or ev.has_jacobian or not ev.ok):
            return ev
        p = self.values(x)
        hs = self._steps(p)
        members = member_sets(self.params, p, hs)
        if ev is None:
            ev = self._nominal(x, p, hs, members)
            self.cache[key] = ev
            self.evaluations.append(ev)
        if jac and ev.ok and not ev.has_jacobian:      # the cheap lattice's
            self._cheap_jacobian(ev, hs, members)
        return ev

    def fun(self, x) -> np.ndarray:
        """The weighted residual at x (the optimiser's `fun`); a large constant where the
        model fails, so that the trust region steps back."""
        ev = self.evaluate(x, jac=False)
        if not ev.ok:
            best = min((e.chi2 for e in self.evaluations if e.ok), default=self.data @ self.data)
            return np.full(self.data.shape, 10.0 * math.sqrt(max(best, 1.0) / self.data.size))
        return ev.r

    def jac(self, x) -> np.ndarray:
        """The weighted Jacobian at x (the optimiser's `jac`); records x as an accepted
        iterate and applies `on_iterate` there."""
        ev = self.evaluate(x)
        if not ev.ok:
            return np.zeros((self.data.size, len(self.params)))
        if ev.J is None:
            ev.J = self._secant.corrected(ev.x, ev.r, ev.J_cheap)
        last = self.iterations[-1] if self.iterations else None
        if last is None or not np.array_equal(self.evaluations[last.evaluation].x, ev.x):
            self.iterations.append(Iteration(len(self.iterations), ev.index, ev.values,
                                             ev.rmse_m, ev.chi2))
            if self.on_iterate is not None:
                self.on_iterate(self, ev)
        for j in ev.bad_columns:
            msg = (f"the perturbed run of {self.params[j].name} failed at evaluation "
                   f"{ev.index + 1}: its Jacobian column was set to 0")
            if msg not in self.warnings:
                self.warnings.append(msg)
        return ev.J

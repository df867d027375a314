"""Fit model parameters to measured creep curves: weighted least squares (docs/fitting.md).

    fit(scene, measurements, free=["HY.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"])

- Free parameters are named `LAYER.KEY` (`HY.E_inf_MPa`), `all.KEY` (that key in every layer;
  `material.KEY` means the same) or any nonzero numeric scene key (`jet.width_mm`,
  `jet.peak_pressure_Pa`, `effects.0.E2_MPa`). They are fitted as x = ln(p / p_start), so every
  parameter keeps its sign (a downward sensor drift stays negative) and the steps are
  relative.
- Each measurement is run on its own protocol (ramp, dwell, return, flux from its metadata);
  measurements that share a protocol share a run. One model evaluation is one ensemble solve
  per protocol with 1 + n_free members: the nominal set and one set per parameter with
  ln p_j + h (forward differences). So residual and Jacobian at the same x cost one solve.
- Residuals are weighted by 1/sigma: the file's sigma_mm per point, else the noise estimated
  from the data (compare.estimate_noise), so curves of different noise weigh right.
- Uncertainty: cov(ln p) = (J^T W J)^-1 chi2 / (N - n_free), se(p) = p se(ln p).

`evaluate_sets` is the paper's own procedure (rank given trial sets by e_rel, Eq. 11) next to
the RMSE ranking; `paper_sets` gives Table 1's sets as overrides. `write_fit` writes a folder.
"""
from __future__ import annotations

import csv
import logging
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import compare as cmp
from . import jsonio
from .forward import (ProtocolGroup, as_measurements, loop_scene, measurement_sigma,
                      protocol_groups, sample_model, solve_members)
from .measurements import Measurement, spikes_words
from .paper import paper_relative_errors, paper_sets  # noqa: F401  (part of fit's API)
from .scene import LATTICE_PRESETS, MATERIAL_KEYS, Scene, scene_to_toml
from .solver.relax import ConvergenceError

log = logging.getLogger(__name__)

# The fit's own solves use at least this tolerance (relative residual of the DR solve): the
# default 1e-6 leaves solver noise of ~1e-6 of the deflection in each member; 1e-8 makes it
# ~100x smaller than the finite-difference signal of the step below (docs/fitting.md).
FIT_TOLERANCE = 1e-8
# Forward-difference step in ln p: a 0.1 % change of a parameter moves the deflection by
# ~1e-4 of its peak, >> the 1e-8 solver tolerance and well inside the linear range.
FD_STEP = 1e-3
CORR_WARN = 0.95
COND_WARN = 1e10
DEFAULT_BOUND_FACTOR = 100.0       # default bounds: start / 100 .. start * 100
# fit(rival_chi2=): a fit stops once it cannot come within this factor of a rival's chi2
# (an RMSE ratio of sqrt 2: beyond the diagnosis's 1.2 for rivals it cannot separate)
RIVAL_FACTOR = 2.0
STATUS_OUT_OF_REACH = -2           # FitResult.status of a fit stopped that way
# a fit has settled when the Gauss-Newton step from an accepted iterate forecasts a chi2 gain
# below this x the reduced chi2: the iterate lies within sqrt(0.1) = 0.32 standard errors
# (Mahalanobis) of the forecast optimum, far inside any decision taken on chi2
SETTLE_GAIN = 0.1
STATUS_SETTLED = 5                 # FitResult.status of a fit stopped that way


class _OutOfReach(Exception):
    """Raised inside the optimiser to stop a fit that cannot reach its rival (fit(rival_chi2)),
    or (_Settled) one whose own forecast has nothing left to gain."""

    def __init__(self, x, message):
        super().__init__(message)
        self.x = x


class _Settled(_OutOfReach):
    pass


class FitError(ValueError):
    """A fit that cannot be set up (unknown parameter, model failing at the start, ...)."""


# --------------------------------------------------------------------------- parameters
@dataclass
class FreeParam:
    """One fitted quantity: its name, the scene keys it sets, the scene's value and unit."""
    name: str
    keys: tuple[str, ...]
    value: float
    unit: str


_UNITS = (("MPa_s", "MPa s"), ("Pa_s", "Pa s"), ("nl_min", "NL/min"), ("kg_m3", "kg/m3"),
          ("MPa", "MPa"), ("Pa", "Pa"), ("mm", "mm"), ("um", "um"), ("s", "s"), ("K", "K"),
          ("m", "m"))


def unit_of(key: str) -> str:
    """The unit a scene key carries in its name (`eta_d_MPa_s` -> "MPa s"); "" if none."""
    last = key.rsplit(".", 1)[-1]
    for suffix, unit in _UNITS:
        if last.endswith("_" + suffix):
            return unit
    return ""


_NOT_FREE = ("schedule", "lattice", "probes", "rev", "outputs", "solver", "name")


def _scene_value(scene: Scene, key: str):
    """Value of a dotted scene key read from the dataclasses (None if absent)."""
    parts = key.split(".")
    if parts[0] == "layers" and len(parts) == 3:
        return getattr(scene.layer(parts[1]), parts[2])
    if parts[0] == "effects" and len(parts) == 3 and parts[1].isdigit():
        return scene.effects[int(parts[1])].params.get(parts[2])
    if key == "jet.peak_pressure_Pa":
        return scene.jet.peak_pressure_Pa_effective
    obj = scene
    for p in parts:
        obj = getattr(obj, p)
    return obj


def resolve_free(scene: Scene, name: str) -> FreeParam:
    """Map a command-line name onto scene keys: `HY.X`, `all.X`, `material.X`, a dotted key,
    or several of those joined by "+" (tied: one value sets them all, e.g. an equi-biaxial
    `effects.0.sigma_x_kPa+effects.0.sigma_y_kPa` that an on-axis probe cannot split)."""
    if "+" in name:
        parts = [resolve_free(scene, n) for n in name.split("+")]
        vals = [q.value for q in parts]
        if max(vals) > min(vals) * (1 + 1e-12):
            raise FitError(f"free parameter {name!r}: the tied keys differ "
                           f"({dict((q.name, q.value) for q in parts)}); allowed: tied keys "
                           "of one value")
        return FreeParam(name, tuple(k for q in parts for k in q.keys), vals[0], parts[0].unit)
    layers = [l.name for l in scene.layers]
    parts = name.split(".")
    if len(parts) == 2 and parts[0] in ("all", "material", *layers):
        if parts[1] not in MATERIAL_KEYS:
            raise FitError(f"free parameter {name!r}: {parts[1]!r} is not a layer key; allowed: "
                           f"{', '.join(MATERIAL_KEYS)}")
        targets = layers if parts[0] in ("all", "material") else [parts[0]]
        keys = tuple(f"layers.{l}.{parts[1]}" for l in targets)
    elif parts[0] in _NOT_FREE:
        raise FitError(f"free parameter {name!r}: {parts[0]} keys are shared by the ensemble "
                       "members and cannot be fitted; allowed: layer keys (HY.E_inf_MPa, "
                       "all.E1_MPa), jet.*, effects.N.*")
    else:
        keys = (name,)
    try:
        vals = [_scene_value(scene, k) for k in keys]
    except (AttributeError, StopIteration, IndexError, KeyError):
        raise FitError(f"free parameter {name!r}: no such scene key; allowed: LAYER.KEY with "
                       f"LAYER in all, {', '.join(layers)} and KEY in {', '.join(MATERIAL_KEYS)}, "
                       "or a numeric scene key such as jet.width_mm") from None
    ok = [isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v != 0
          for v in vals]
    if not all(ok) or len({v > 0 for v in vals}) > 1:
        raise FitError(f"free parameter {name!r}: scene value {vals} is not a nonzero finite "
                       "number of one sign; allowed: nonzero parameters (fitted as "
                       "ln(p / p_start): the sign is kept)")
    if max(vals) - min(vals) > 1e-12 * max(abs(v) for v in vals):
        raise FitError(f"free parameter {name!r}: the layers differ ({dict(zip(keys, vals))}); "
                       "one value cannot replace them; allowed: per-layer names such as "
                       f"{parts[0] if len(parts) > 1 else 'HY'}.{parts[-1]} -> HY.{parts[-1]}")
    return FreeParam(name, keys, float(vals[0]), unit_of(keys[0]))


def _overrides_of(params: list[FreeParam], values) -> dict:
    return {k: float(v) for p, v in zip(params, values) for k in p.keys}


# --------------------------------------------------------------------------- results
@dataclass
class FitResult:
    """Everything a fit found; `write_fit` turns it into files."""
    scene: Scene                       # fitted parameters applied, first measurement's protocol
    params: list[FreeParam]
    values: dict[str, float]
    std_error: dict[str, float]
    start: dict[str, float]
    bounds: dict[str, tuple[float, float]]
    at_bound: dict[str, str]           # "" | "lower" | "upper"
    covariance_log: np.ndarray         # of ln p
    correlation: np.ndarray
    condition_number: float
    chi2: float
    dof: int
    reduced_chi2: float
    rmse: float                        # all points, m
    warnings: list[str]
    iterations: list[dict]             # one per accepted iterate: rmse_m, chi2, values
    evaluations: list[dict]            # every model evaluation (trial points included)
    per_measurement: list[dict]        # name, scene, t, data, model, sigma, metrics, structure
    verdict: str
    holdout: list[dict]
    n_evaluations: int                 # ensemble evaluations (one solve per protocol each)
    n_solves: int                      # ensemble solves (evaluations x protocols)
    n_member_runs: int                 # parameter sets run in all (solves x members)
    wall_s: float
    status: int                        # scipy's; STATUS_OUT_OF_REACH: stopped (rival_chi2)
    message: str
    overrides: dict[str, float]        # fitted values as scene override keys
    fit_overrides: dict = field(default_factory=dict)  # lattice / tolerance used by the fit
    check: dict | None = None          # the fitted set rerun on a finer lattice (check_lattice)
    chi2_forecast: float = math.nan    # Gauss-Newton optimum at the end point (what is left)

    @property
    def holdout_rmse(self) -> float | None:
        return self.holdout[0]["metrics"]["rmse"] if self.holdout else None

    def table(self) -> str:
        """One line per parameter: value +- standard error, relative error, start, bound flag."""
        w = max(len(p.name) for p in self.params)
        lines = []
        for p in self.params:
            v, se = self.values[p.name], self.std_error[p.name]
            flag = f"  AT {self.at_bound[p.name].upper()} BOUND" if self.at_bound[p.name] else ""
            lines.append(f"{p.name:<{w}}  {v:.6g} +- {se:.3g} {p.unit}  ({se / v:.2%})  "
                         f"start {self.start[p.name]:.6g}{flag}")
        return "\n".join(lines)


def _member_sets(params, values, h):
    """Nominal overrides and one perturbed set per parameter (ln p_j + h[j]); h scalar or (n,)."""
    h = np.broadcast_to(np.asarray(h, float), (len(params),))
    members = [_overrides_of(params, values)]
    for j in range(len(params)):
        v = np.array(values, float)
        v[j] *= math.exp(h[j])
        members.append(_overrides_of(params, v))
    return members


def lattice_scale(fine, cheap) -> float:
    """The least-squares factor that maps a cheaper lattice's curve onto the fit lattice's
    (1 where the cheap curve is zero): a stiffer lattice's sensitivities scale with it."""
    cc = float(cheap @ cheap)
    return float(fine @ cheap) / cc if cc > 0 else 1.0


class _Problem:
    """The weighted residual r(x) = (data - model)/sigma and its Jacobian, x = ln(p/p_start).

    Exact mode (jgroups None): both from one ensemble evaluation per protocol (the nominal
    set and one forward-difference member per parameter). With jgroups (the same protocols
    on a cheaper lattice) the residual comes from a single run on the fit lattice and the
    Jacobian, only where the optimiser asks for one, from an ensemble on the cheap lattice:
    a Gauss-Newton with the cheap lattice's sensitivities (scaled by the ratio of the two
    lattices' curves), corrected by Broyden secant updates from the fit lattice's own
    residuals (_secant; docs/fitting.md). Evaluations are cached by x."""

    def __init__(self, groups, params, p_start, h, quiet, upper=None, jgroups=None,
                 rival_chi2=None, max_iter=None, start_models=None, settle=None):
        self.groups, self.params, self.p0 = groups, params, np.asarray(p_start, float)
        self.rival_chi2, self.max_iter = rival_chi2, max_iter
        self.settle = settle                 # fit's settle_gain while the optimiser runs
        self.start_models = start_models     # {id(m): model at x = 0} (fit's start_models)
        self.jgroups = jgroups
        self.h, self.quiet = h, quiet
        # the bound a forward step ln|p| + h moves towards: the upper one, the lower where p < 0
        self.reach = np.full(len(params), np.inf) if upper is None else np.abs(upper)
        self.ms = [m for g in groups for m in g.measurements]
        self.sig = {id(m): measurement_sigma(m) for m in self.ms}
        self.data = np.concatenate([m.deflection_m / self.sig[id(m)][0] for m in self.ms])
        self.cache: dict[bytes, dict] = {}
        self.evaluations: list[dict] = []
        self.iterations: list[dict] = []
        self.n_solves = 0
        self.n_member_runs = 0
        self.warnings: list[str] = []
        self._last, self._C = None, None          # secant correction of a cheap Jacobian

    def values(self, x) -> np.ndarray:
        return self.p0 * np.exp(np.asarray(x, float))

    def _solve(self, groups, members):
        """Per member, the model at every measurement's times over sigma (None where its run
        failed), in the order of self.ms; and the failures (member, status)."""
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
            self.n_solves += 1
            self.n_member_runs += len(members)
            failed += [(b, st) for b, st in enumerate(status) if st != "ok"]
            for m in g.measurements:
                s = self.sig[id(m)][0]
                for b, st in enumerate(status):
                    out[b].append(sample_model(results[b], m) / s if st == "ok" else None)
        order = {id(m): i for i, m in enumerate(m for g in groups for m in g.measurements)}
        return [[per[order[id(m)]] for m in self.ms] for per in out], failed

    def _columns(self, runs, hs):
        """Forward-difference columns -(u_j - u_0)/h_j (0 where a perturbed run failed)."""
        u0 = runs[0]
        base = np.concatenate(u0)

        def perturbed(j):
            return np.concatenate([u if u is not None else a for u, a in zip(runs[j + 1], u0)])
        return np.column_stack([-(perturbed(j) - base) / h for j, h in enumerate(hs)])

    def evaluate(self, x, jac=True) -> dict:
        x = np.asarray(x, float)
        key = x.tobytes()
        ev = self.cache.get(key)
        if ev is not None and (not jac or "J" in ev or "J_cheap" in ev or not ev["ok"]):
            return ev
        t0 = time.time()
        p = self.values(x)
        # forward differences (ln|p| + h), backward where that would cross the bound it nears
        hs = np.where(np.abs(p) * math.exp(self.h) > self.reach, -self.h, self.h)
        members = _member_sets(self.params, p, hs)
        if ev is None:
            reuse = self.start_models is not None and self.jgroups is not None and not x.any()
            if reuse:                         # the start's curves, solved by the caller
                runs = [[self.start_models[id(m)] / self.sig[id(m)][0] for m in self.ms]]
                failed = []
            else:
                runs, failed = self._solve(self.groups, members if self.jgroups is None
                                           else members[:1])
            ok = all(u is not None for u in runs[0])
            models = [(u if u is not None else np.full(m.time_s.shape, np.nan))
                      * self.sig[id(m)][0] for u, m in zip(runs[0], self.ms)]
            ev = {"index": len(self.evaluations), "x": x.copy(), "values": p.tolist(),
                  "ok": ok, "failed": failed, "bad_columns": [], "wall_s": 0.0,
                  "models": models, "jacobian_wall_s": 0.0, "reused": reuse}
            if ok:
                r = self.data - np.concatenate(runs[0])
                scale = np.concatenate([self.sig[id(m)][0] for m in self.ms])
                ev.update(r=r, chi2=float(r @ r),
                          rmse_m=float(np.sqrt(np.mean((r * scale) ** 2))))
                if self.jgroups is None:
                    ev["J"] = self._columns(runs, hs)
                    ev["bad_columns"] = sorted({b - 1 for b, _ in failed if b > 0})
            ev["wall_s"] = time.time() - t0
            self.cache[key] = ev
            self.evaluations.append(ev)
            if not self.quiet:
                txt = ", ".join(f"{q.name}={v:.5g}" for q, v in zip(self.params, p))
                rm = f"RMSE {ev['rmse_m'] * 1e6:.3f} um" if ok else "model failed"
                how = "reused" if reuse else f"{ev['wall_s']:.1f} s"
                log.info("  evaluation %d: %s: %s (%s)", ev["index"] + 1, txt, rm, how)
        if jac and ev["ok"] and "J" not in ev and "J_cheap" not in ev:   # the cheap lattice's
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
            ev["cheap_scale"] = (lattice_scale(self.data - ev["r"], np.concatenate(runs[0]))
                                 if ok0 else 1.0)
            ev["J_cheap"] = ev["cheap_scale"] * self._columns(runs, hs)
            bad = {b - 1 for b, _ in failed if b > 0}
            ev["bad_columns"] = sorted(range(len(hs)) if any(b == 0 for b, _ in failed)
                                       else bad)
            ev["jacobian_wall_s"] = time.time() - t1
            ev["wall_s"] += ev["jacobian_wall_s"]
        return ev

    def fun(self, x):
        ev = self.evaluate(x, jac=False)
        if not ev["ok"]:          # a failing model: a large residual makes trf step back
            best = min((e["chi2"] for e in self.evaluations if e["ok"]), default=self.data @ self.data)
            return np.full(self.data.shape, 10.0 * math.sqrt(max(best, 1.0) / self.data.size))
        return ev["r"]

    def _secant(self, ev):
        """J = J_cheap(x) + C: C is the Broyden correction that makes J map the last step
        onto the fit lattice's own residual change (J s = r_k - r_k-1), so the cheap
        lattice's sensitivities are corrected along every direction the optimiser has
        moved in (without it the steps overshoot: linear convergence at the cheap/fine
        sensitivity ratio)."""
        Jc = ev["J_cheap"]
        if self._last is not None:
            x0, r0 = self._last
            s = ev["x"] - x0
            if float(s @ s) > 1e-24:
                pred = (Jc + self._C) @ s
                self._C = self._C + np.outer(ev["r"] - r0 - pred, s) / float(s @ s)
        else:
            self._C = np.zeros_like(Jc)
        self._last = (ev["x"].copy(), ev["r"].copy())
        return Jc + self._C

    def jac(self, x):
        ev = self.evaluate(x)
        if not ev["ok"]:
            return np.zeros((self.data.size, len(self.params)))
        if "J" not in ev:
            ev["J"] = self._secant(ev)
        if not self.iterations or not np.array_equal(self.iterations[-1]["x"], ev["x"]):
            self.iterations.append({"iteration": len(self.iterations), "evaluation": ev["index"],
                                    "x": ev["x"], "values": ev["values"], "rmse_m": ev["rmse_m"],
                                    "chi2": ev["chi2"]})
            self._check_reach(ev)
            self._check_settled(ev)
        for j in ev["bad_columns"]:
            msg = (f"the perturbed run of {self.params[j].name} failed at evaluation "
                   f"{ev['index'] + 1}: its Jacobian column was set to 0")
            if msg not in self.warnings:
                self.warnings.append(msg)
        return ev["J"]

    def _check_reach(self, ev):
        """fit(rival_chi2=): stop (raise _OutOfReach) at an accepted iterate that cannot come
        within RIVAL_FACTOR of the rival's chi2: the Gauss-Newton optimum there (the minimum of
        the linearised residual |r + J d|, a fit's own forecast of where it ends) is above it,
        and so is what the remaining evaluations would reach if each gained as much as the
        last step did. Both must hold: early iterates with large gains run on."""
        if self.rival_chi2 is None or len(self.iterations) < 2:
            return
        target = RIVAL_FACTOR * self.rival_chi2
        chi2 = ev["chi2"]
        gn = _gauss_newton_optimum(ev["J"], ev["r"])
        gain = max(self.iterations[-2]["chi2"] - chi2, 0.0)
        left = max((self.max_iter or 0) - len(self.evaluations), 0)
        if gn > target and chi2 - left * gain > target:
            raise _OutOfReach(ev["x"].copy(), (
                f"stopped at evaluation {ev['index'] + 1}: out of reach of the rival's chi2 "
                f"{self.rival_chi2:.6g} (x {RIVAL_FACTOR:g}): chi2 {chi2:.6g}, Gauss-Newton "
                f"optimum {gn:.6g}, last step's gain {gain:.3g} x {left} evaluations left"))

    def _check_settled(self, ev):
        """Stop (raise _Settled) at an accepted iterate, from the second on (the cheap
        Jacobian's secant correction needs a step), where the Gauss-Newton forecast gains
        less than SETTLE_GAIN x the reduced chi2: what is left is below the data's resolution
        (the optimiser's own ftol tests the gain already made, one evaluation later)."""
        if self.settle is None or len(self.iterations) < 2:
            return
        dof = max(ev["r"].size - len(self.params), 1)
        gain = ev["chi2"] - _gauss_newton_optimum(ev["J"], ev["r"])
        if gain < self.settle * ev["chi2"] / dof:
            raise _Settled(ev["x"].copy(), (
                f"settled at evaluation {ev['index'] + 1}: the Gauss-Newton forecast gains "
                f"{gain:.3g} in chi2, below {self.settle:g} x the reduced chi2 "
                f"{ev['chi2'] / dof:.4g}: within {math.sqrt(self.settle):.2g} standard "
                "errors of its optimum"))


def _gauss_newton_optimum(J, r) -> float:
    """min_d |r + J d|^2: the chi2 a Gauss-Newton step from here forecasts (bounds ignored)."""
    d = np.linalg.lstsq(J, -r, rcond=None)[0]
    return float(np.sum((r + J @ d) ** 2))


def effect_default_bounds(scene, params, start) -> dict:
    """Default bounds of effect parameters kept inside their Param bounds: a scene file is
    checked against those when it loads, so the fitted scene must lie within them."""
    from .effects import effect_class
    base_dir = Path(scene.source).parent if scene.source else None
    out = {}
    for p in params:
        parts = p.keys[0].split(".")
        if len(p.keys) != 1 or parts[0] != "effects" or len(parts) != 3:
            continue
        par = effect_class(scene.effects[int(parts[1])].kind, base_dir).params.get(parts[2])
        s = start[p.name]
        if par is None or s == 0:
            continue
        a, c = sorted((s / DEFAULT_BOUND_FACTOR, s * DEFAULT_BOUND_FACTOR))
        a, c = max(a, min(par.lower, par.off)), min(c, max(par.upper, par.off))
        if a < s < c:                   # else _bounds says what is wrong with the start
            out[p.name] = (a, c)
    return out


def _bounds(params, start, bounds):
    lo, hi = [], []
    for p in params:
        b = (bounds or {}).get(p.name)
        s = start[p.name]
        a, c = b if b is not None else sorted((s / DEFAULT_BOUND_FACTOR,
                                                s * DEFAULT_BOUND_FACTOR))
        if b is None and p.keys[0].endswith(".nu"):       # Poisson ratio: 0 <= nu < 0.5
            c = min(c, 0.4999)
        a = (0.0 if s > 0 else -math.inf) if a is None else float(a)
        c = (math.inf if s > 0 else 0.0) if c is None else float(c)
        if not ((0 <= a < s < c) if s > 0 else (a < s < c <= 0)):
            raise FitError(f"bounds of {p.name}: start {s:g} must lie strictly inside "
                           f"({a:g}, {c:g}) on its own side of 0; allowed: 0 <= lower < start "
                           "< upper, or lower < start < upper <= 0 for a negative start")
        lo.append(a)
        hi.append(c)
    return lo, hi


def _uncertainty(J, r, n_free):
    """Covariance of ln p from (J^T W J)^-1 scaled by the reduced chi-square (J is weighted)."""
    N = r.size
    dof = max(N - n_free, 1)
    chi2 = float(r @ r)
    A = J.T @ J
    cond = float(np.linalg.cond(A)) if np.all(np.isfinite(A)) else math.inf
    try:
        Ainv = np.linalg.inv(A) if cond < 1e15 else np.linalg.pinv(A, rcond=1e-15)
    except np.linalg.LinAlgError:
        Ainv = np.linalg.pinv(A, rcond=1e-15)
    cov = Ainv * (chi2 / dof)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        corr = cov / np.outer(sd, sd)
    corr[~np.isfinite(corr)] = 0.0
    np.fill_diagonal(corr, 1.0)
    return cov, corr, cond, chi2, dof


def _assess(params, values, start, lo, hi, corr, cond, J, at_bound, status, message):
    warn = []
    names = [p.name for p in params]
    for i in range(len(params)):
        for j in range(i + 1, len(params)):
            if abs(corr[i, j]) > CORR_WARN:
                warn.append(f"{names[i]} and {names[j]} are correlated (r = {corr[i, j]:+.4f}): "
                            "the data constrain a combination of them, not each one")
    if cond > COND_WARN:
        warn.append(f"J^T W J is ill-conditioned (condition number {cond:.3g} > {COND_WARN:.0e}):"
                    " some parameter combination is not identifiable from these data")
    for j, n in enumerate(names):
        if not np.any(J[:, j]):
            warn.append(f"{n} does not change the model at all: not identifiable")
        if at_bound[n]:
            b = lo[j] if at_bound[n] == "lower" else hi[j]
            warn.append(f"{n} ended at its {at_bound[n]} bound ({b:g}): its standard error "
                        "is not meaningful; widen the bound or fix the parameter")
    if status <= 0:
        warn.append(f"the optimiser stopped without converging: {message}")
    return warn


def _final_entry(m, scene, u, sigma, noise_source):
    proto = m.protocol or scene.schedule
    met = cmp.metrics(m.time_s, m.deflection_m, u, proto, m.sigma_m)
    st = cmp.structure_test(m.deflection_m - u, m.time_s, cmp.phase_of(m.time_s, proto))
    return {"name": m.name, "path": m.path, "scene": scene, "protocol": proto, "t": m.time_s,
            "data": m.deflection_m, "model": u, "sigma": sigma, "weight_source": noise_source,
            "metrics": met, "structure": st, "spikes": m.spikes}


def _predict(groups, overrides, quiet):
    """Run one parameter set on groups of measurements; the compare entry per measurement."""
    from .simulate import apply_overrides
    out = []
    for g in groups:
        res = solve_members(g.scene, [overrides])[0]
        if res.status != "ok":
            raise FitError(f"the model fails on the protocol of {g.measurements[0].name}: "
                           f"{res.status}")
        for m in g.measurements:
            sig, src = measurement_sigma(m)
            out.append(_final_entry(m, apply_overrides(g.scene, overrides), sample_model(res, m),
                                    sig, src))
    return out


def predict(scene: Scene, measurements, overrides: dict | None = None, lattice: str | None = None,
            tolerance: float | None = FIT_TOLERANCE, n_members: int = 1,
            quiet: bool = True) -> list[np.ndarray]:
    """The model deflection (m) at each measurement's times, on its own protocol, with the
    same scene the fit runs (lattice, tolerance). `overrides` may use short names
    (HY.E_inf_MPa, all.E1_MPa). n_members > 1 builds the Simulation with that many members,
    so that a later fit with n_members = 1 + n_free reuses its compiled kernels."""
    ms = as_measurements(measurements)
    base = loop_scene(scene, lattice, tolerance)
    ov = set_overrides(base, overrides or {})
    by_id = {}
    for g in protocol_groups(base, ms):
        res = solve_members(g.scene, [ov] * max(1, n_members), quiet)[0]
        if res.status != "ok":
            raise FitError(f"the model fails on the protocol of {g.measurements[0].name}: "
                           f"{res.status}")
        for m in g.measurements:
            by_id[id(m)] = sample_model(res, m)
    return [by_id[id(m)] for m in ms]


def fit(scene: Scene, measurements, free: list[str], start: dict | None = None,
        bounds: dict | None = None, lattice: str | None = None, max_iter: int = 20,
        holdout=None, out=None, quiet: bool = True, tolerance: float | None = FIT_TOLERANCE,
        step: float = FD_STEP, ftol: float = 1e-4, xtol: float = 1e-4,
        gtol: float = 1e-8, check_lattice: str | None = None,
        jacobian_lattice: str | None = None, rival_chi2: float | None = None,
        start_models=None, settle_gain: float | None = SETTLE_GAIN) -> FitResult:
    """Weighted least squares of `free` parameters on measurements (jointly), trf in ln p.

    Parameters
    ----------
    scene : Scene
        The model.
    measurements : Measurement, CSV path or folder, or a list of them
        Each runs on its own protocol; those sharing one share an ensemble solve.
    free : list of str
        Parameter names (`resolve_free`): `HY.E_inf_MPa`, `all.E1_MPa`, `effects.0.E2_MPa`.
    start : dict, optional
        {name: value}; default the scene's values.
    bounds : dict, optional
        {name: (lo, hi)} in the parameter's unit (None for open); default start/100 ..
        start*100 (effect parameters: their physical bounds, `effect_default_bounds`).
    lattice : str, optional
        Preset of the fit's runs; default the scene's.
    max_iter : int
        The most model evaluations (one ensemble solve per protocol each).
    holdout : optional
        Measurements predicted with the fitted set, not fitted.
    out : path, optional
        A folder for `write_fit`.
    quiet : bool
        No log line per evaluation.
    tolerance : float, optional
        DR tolerance of the fit's solves (at least this tight; FIT_TOLERANCE).
    step, ftol, xtol, gtol : float
        Forward-difference step in ln p; the optimiser's tolerances.
    check_lattice : str, optional
        A finer preset on which the fitted set is rerun once (`lattice_check`).
    jacobian_lattice : str, optional
        A cheaper preset for the Jacobian: the residual stays on the fit lattice (one single
        run per evaluation there), an ensemble on the cheap lattice at accepted iterates only,
        its sensitivities secant-corrected by the fit lattice's own residuals.
    rival_chi2 : float, optional
        The chi2 (same data and weights) of a rival model: the fit stops, status
        STATUS_OUT_OF_REACH, once it cannot come within RIVAL_FACTOR of it.
    start_models : dict, optional
        The start values' model curves on the fit lattice at the fit's tolerance, solved by
        the caller: the first evaluation takes them instead of a solve (jacobian_lattice only).
    settle_gain : float, optional
        Stop, status STATUS_SETTLED, at an accepted iterate whose Gauss-Newton forecast gains
        less than this x the reduced chi2 (None: the optimiser's own tolerances only).

    Returns
    -------
    FitResult
        Values, standard errors, correlations, RMSE against the noise, per-measurement
        residuals, warnings and the fitted scene (docs/fitting.md).
    """
    from scipy.optimize import least_squares

    from .simulate import apply_overrides
    wall0 = time.time()
    if not isinstance(scene, Scene):
        from .scene import load_scene
        scene = load_scene(scene)
    ms = as_measurements(measurements)
    if not ms:
        raise FitError("no measurements to fit")
    free = list(dict.fromkeys(free))
    if not free:
        raise FitError("no free parameters; allowed: names such as HY.E_inf_MPa, all.E1_MPa")
    base = loop_scene(scene, lattice, tolerance)
    params = [resolve_free(base, n) for n in free]
    unknown = set(start or {}) - set(free)
    if unknown:
        raise FitError(f"start values for parameters that are not free: {sorted(unknown)}")
    unknown = set(bounds or {}) - set(free)
    if unknown:
        raise FitError(f"bounds for parameters that are not free: {sorted(unknown)}")
    p_start = {p.name: float((start or {}).get(p.name, p.value)) for p in params}
    bounds = {**effect_default_bounds(base, params, p_start), **(bounds or {})}
    lo, hi = _bounds(params, p_start, bounds)
    p0 = np.array([p_start[p.name] for p in params])
    groups = protocol_groups(base, ms)
    jgroups = None
    if jacobian_lattice and jacobian_lattice not in LATTICE_PRESETS:
        raise FitError(f"jacobian_lattice: unknown preset {jacobian_lattice!r}; allowed: "
                       f"{', '.join(LATTICE_PRESETS)}")
    if jacobian_lattice and jacobian_lattice != base.lattice.preset:
        jgroups = protocol_groups(loop_scene(scene, jacobian_lattice, tolerance), ms)
    if start_models is not None:
        if len(start_models) != len(ms) or any(np.shape(u) != m.time_s.shape
                                                for u, m in zip(start_models, ms)):
            raise FitError("start_models: one curve per measurement, at its times")
        start_models = {id(m): np.asarray(u, float) for u, m in zip(start_models, ms)}
    prob = _Problem(groups, params, p0, step, quiet, upper=np.where(p0 > 0, hi, lo),
                    jgroups=jgroups,
                    rival_chi2=rival_chi2, max_iter=max_iter, start_models=start_models,
                    settle=settle_gain)
    ev0 = prob.evaluate(np.zeros(len(params)))
    if not ev0["ok"]:
        raise FitError(f"the model fails at the start values: {ev0['failed'][:1]}")
    with np.errstate(divide="ignore"):           # x = ln(p / p0): reversed where p0 < 0
        xa, xb = np.log(np.array(lo) / p0), np.log(np.array(hi) / p0)
    xlo, xhi = np.minimum(xa, xb), np.maximum(xa, xb)
    try:
        with np.errstate(divide="ignore"):
            sol = least_squares(prob.fun, np.zeros(len(params)), jac=prob.jac,
                                bounds=(xlo, xhi), method="trf", x_scale=1.0, ftol=ftol,
                                xtol=xtol, gtol=gtol, max_nfev=max(1, int(max_iter)))
        x_end, status, message = sol.x, int(sol.status), str(sol.message)
    except _OutOfReach as stop:
        x_end, message = stop.x, str(stop)
        status = STATUS_SETTLED if isinstance(stop, _Settled) else STATUS_OUT_OF_REACH
    prob.rival_chi2, prob.settle = None, None        # the checks are the optimiser's only
    ev = prob.evaluate(x_end)                        # cached: the last accepted point
    prob.jac(x_end)                                  # records it as the last iterate
    values = prob.values(x_end)
    cov, corr, cond, chi2, dof = _uncertainty(ev["J"], ev["r"], len(params))
    forecast = _gauss_newton_optimum(ev["J"], ev["r"])
    se = np.abs(values) * np.sqrt(np.maximum(np.diag(cov), 0.0))
    tol_b = 1e-6
    at_bound = {}
    for j, p in enumerate(params):
        low, high = ("lower", "upper") if p0[j] > 0 else ("upper", "lower")
        at_bound[p.name] = (low if x_end[j] <= xlo[j] + tol_b else
                            high if x_end[j] >= xhi[j] - tol_b else "")
    warnings = prob.warnings + _assess(params, values, p_start, lo, hi, corr, cond, ev["J"],
                                       at_bound, status, message)
    warnings += [w for w in map(spikes_words, ms) if w]
    if jgroups is not None:
        warnings.append(f"Jacobian from the {jacobian_lattice} lattice: the residual and the "
                        f"fitted curve are the {base.lattice.preset} lattice's; the steps and "
                        "the standard errors use its sensitivities, secant-corrected")
    ov = _overrides_of(params, values)
    finals = []                                      # the final model: no extra solve
    for g in groups:
        for m in g.measurements:
            sig, src = prob.sig[id(m)]
            finals.append(_final_entry(m, apply_overrides(g.scene, ov), ev["models"][len(finals)],
                                       sig, src))
    bad = [f"{e['name']}: {e['structure']['verdict']}" for e in finals
           if e["structure"]["verdict"] != "consistent with noise"]
    verdict = "consistent with noise" if not bad else "; ".join(bad)
    hold = []
    hms = as_measurements(holdout)
    if hms:
        hold = _predict(protocol_groups(base, hms), ov, quiet)
    fitted = apply_overrides(groups[0].scene, ov)
    fitted.name = f"{scene.name}_fit"
    fit_ov = {k: v for k, v in (("lattice.preset", lattice),
                                ("jacobian_lattice", jgroups and jacobian_lattice),
                                ("solver.tolerance", base.solver.tolerance)) if v is not None}
    res = FitResult(
        scene=fitted, params=params, values={p.name: float(v) for p, v in zip(params, values)},
        std_error={p.name: float(s) for p, s in zip(params, se)}, start=p_start,
        bounds={p.name: (lo[j], hi[j]) for j, p in enumerate(params)}, at_bound=at_bound,
        covariance_log=cov, correlation=corr, condition_number=cond, chi2=chi2, dof=dof,
        reduced_chi2=chi2 / dof, rmse=ev["rmse_m"], warnings=warnings,
        iterations=[{k: v for k, v in it.items() if k != "x"} for it in prob.iterations],
        evaluations=[{k: e[k] for k in ("index", "values", "ok", "wall_s", "reused")}
                     | {"rmse_m": e.get("rmse_m"), "chi2": e.get("chi2")}
                     for e in prob.evaluations],
        per_measurement=finals, verdict=verdict, holdout=hold,
        n_evaluations=len(prob.evaluations), n_solves=prob.n_solves,
        n_member_runs=prob.n_member_runs, wall_s=time.time() - wall0, status=status,
        message=message, overrides=ov, fit_overrides=fit_ov, chi2_forecast=forecast)
    if check_lattice and check_lattice != base.lattice.preset:
        res.check = lattice_check(scene, ms, ov, check_lattice, finals, tolerance, quiet)
        res.warnings += res.check["warnings"]
    if out is not None:
        write_fit(res, out)
    return res


def lattice_check(scene: Scene, ms, overrides: dict, lattice: str, finals, tolerance, quiet):
    """The fitted set rerun on a finer lattice: how much of the misfit is discretisation.
    A fit lattice whose own error exceeds the misfit (or the noise) is flagged: the values
    then carry a lattice bias; refit on the finer lattice."""
    t0 = time.time()
    entries = _predict(protocol_groups(loop_scene(scene, lattice, tolerance), ms), overrides, quiet)
    rows, warn = [], []
    for e, f in zip(entries, finals):
        shift = e["model"] - f["model"]
        d_shift = float(np.sqrt(np.mean(shift ** 2)))
        peak = float(np.max(np.abs(f["model"])))
        rows.append({"name": e["name"], "rmse_m": e["metrics"]["rmse"],
                     "rmse_fit_lattice_m": f["metrics"]["rmse"], "model_shift_rms_m": d_shift,
                     "max_deflection_change": float(np.max(np.abs(e["model"]))) / peak - 1.0
                     if peak > 0 else 0.0, "noise_m": f["metrics"]["noise"]})
        if d_shift > max(f["metrics"]["rmse"], f["metrics"]["noise"]):
            warn.append(f"{e['name']}: the {lattice} lattice moves the fitted curve by "
                        f"{d_shift * 1e6:.3g} um RMS, more than the misfit "
                        f"({f['metrics']['rmse'] * 1e6:.3g} um): the fitted values carry a "
                        f"lattice bias; refit with --lattice {lattice}")
    return {"lattice": lattice, "rows": rows, "warnings": warn, "wall_s": time.time() - t0}


# --------------------------------------------------------------------------- writing


def _entry_dirname(entries):
    seen = {}
    names = []
    for e in entries:
        n = re.sub(r"[^A-Za-z0-9_.-]", "_", e["name"]) or "measurement"
        seen[n] = seen.get(n, 0) + 1
        names.append(n if seen[n] == 1 else f"{n}_{seen[n]}")
    return names


def _write_entries(root: Path, entries, title):
    paths = []
    for e, d in zip(entries, _entry_dirname(entries)):
        outdir = root / d
        outdir.mkdir(parents=True, exist_ok=True)
        paths += cmp.plot_compare(outdir, e["t"], e["data"], e["model"], e["protocol"],
                                  f"{title}: {e['name']}", e["sigma"] if e["weight_source"]
                                  .startswith("sigma") else None, e.get("spikes"))
        paths += cmp.write_metrics(outdir, e["metrics"], e["structure"])
        (outdir / "scene.toml").write_text(scene_to_toml(e["scene"]), encoding="utf-8")
        with open(outdir / "model.csv", "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(["time_s", "data_mm", "model_mm", "residual_um", "sigma_um"])
            for row in zip(e["t"], e["data"] * 1e3, e["model"] * 1e3 + 0.0,
                           (e["data"] - e["model"]) * 1e6, e["sigma"] * 1e6):
                w.writerow([f"{v:.10g}" for v in row])
        paths += [outdir / "scene.toml", outdir / "model.csv"]
        e["outdir"] = str(outdir)
    return paths


def _plot_iterations(path: Path, res: FitResult):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    its = res.iterations
    fig, ax = plt.subplots(figsize=(6, 4), layout="constrained")
    ax.semilogy([i["iteration"] for i in its], [i["rmse_m"] * 1e6 for i in its], "o-",
                color="tab:red", label="RMSE, all points")
    ev = [e for e in res.evaluations if e["ok"]]
    noise = np.sqrt(np.mean(np.concatenate([e["sigma"] ** 2 for e in res.per_measurement])))
    ax.axhline(noise * 1e6, color="0.4", ls="--", label=f"noise ({noise * 1e6:.3g} µm)")
    ax.set(xlabel="iteration (accepted step)", ylabel="RMSE (µm)",
           title=f"{res.scene.name}: {len(ev)} model evaluations, {res.wall_s:.0f} s")
    ax.grid(alpha=0.3, which="both")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.legend()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _fit_md(res: FitResult) -> str:
    um = lambda v: f"{v * 1e6:.3g}"  # noqa: E731
    names = [p.name for p in res.params]
    L = [f"# Fit of {res.scene.name.removesuffix('_fit')}", "",
         f"Weighted least squares (trf, ln p) of {len(names)} parameters on "
         f"{len(res.per_measurement)} measurement(s), {sum(e['t'].size for e in res.per_measurement)}"
         f" points; {res.n_evaluations} model evaluations ({res.n_solves} ensemble solves, "
         f"{res.n_member_runs} parameter sets), {res.wall_s:.1f} s. Optimiser: {res.message}", "",
         f"Fit runs: {', '.join(f'{k} = {v}' for k, v in res.fit_overrides.items())}. "
         "Weights 1/sigma per measurement (see the table below).", "",
         "## Parameters", "",
         "| parameter | value | std error | relative | unit | start | bounds | at bound |",
         "|---|---|---|---|---|---|---|---|"]
    for p in res.params:
        v, se = res.values[p.name], res.std_error[p.name]
        lo, hi = res.bounds[p.name]
        L.append(f"| {p.name} | {v:.6g} | {se:.3g} | {se / v:.2%} | {p.unit} | "
                 f"{res.start[p.name]:.6g} | {lo:.3g} .. {hi:.3g} | {res.at_bound[p.name] or '-'} |")
    L += ["", f"chi² = {res.chi2:.4g} for {res.dof} degrees of freedom, reduced chi² = "
          f"{res.reduced_chi2:.4g} (the standard errors are scaled by it); condition number of "
          f"J^T W J (ln p) = {res.condition_number:.3g}.", "", "## Correlation", "",
          "| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for i, n in enumerate(names):
        L.append(f"| {n} | " + " | ".join(f"{c:+.3f}" for c in res.correlation[i]) + " |")
    L += ["", "## Warnings", ""] + ([f"- {w}" for w in res.warnings] or ["- none"])
    L += ["", "## Error per iteration", "", "| iteration | evaluation | RMSE (µm) | chi² |",
          "|---|---|---|---|"]
    L += [f"| {i['iteration']} | {i['evaluation'] + 1} | {um(i['rmse_m'])} | {i['chi2']:.5g} |"
          for i in res.iterations]
    L += ["", "![error per iteration](error_per_iteration.png)", "",
          "## Final model per measurement", "",
          "| measurement | points | RMSE (µm) | noise (µm) | e_rel (Eq. 11) | verdict | weights |",
          "|---|---|---|---|---|---|---|"]
    for e in res.per_measurement:
        m = e["metrics"]
        L.append(f"| {e['name']} | {m['n_points']} | {um(m['rmse'])} | {um(m['noise'])} | "
                 f"{m['e_rel']:+.4f} | {e['structure']['verdict']} | {e['weight_source']} |")
    L += ["", f"Verdict: **{res.verdict}**."]
    if res.check:
        c = res.check
        L += ["", f"## Check on the {c['lattice']} lattice", "",
              f"The fitted set rerun once on the {c['lattice']} lattice ({c['wall_s']:.0f} s):",
              "", "| measurement | RMSE fit lattice (µm) | RMSE check lattice (µm) | "
              "curve shift RMS (µm) | max deflection change |", "|---|---|---|---|---|"]
        for r in c["rows"]:
            L.append(f"| {r['name']} | {um(r['rmse_fit_lattice_m'])} | {um(r['rmse_m'])} | "
                     f"{um(r['model_shift_rms_m'])} | {r['max_deflection_change']:+.2%} |")
    if res.holdout:
        L += ["", "## Holdout (predicted, not fitted)", "",
              "| measurement | RMSE (µm) | e_rel | verdict |", "|---|---|---|---|"]
        for e in res.holdout:
            L.append(f"| {e['name']} | {um(e['metrics']['rmse'])} | {e['metrics']['e_rel']:+.4f} "
                     f"| {e['structure']['verdict']} |")
    L += ["", "Files: `fitted_scene.toml` (reruns the fit: `taichi-skin run fitted_scene.toml`), "
          "`parameters.csv`, `correlation.csv`, `fit.json`, `compare/<measurement>/` (overlay, "
          "residual, metrics, the scene on that protocol, model.csv)"
          + (", `holdout/<measurement>/`" if res.holdout else "") + ".", ""]
    return "\n".join(L)


def write_fit(res: FitResult, outdir) -> list[Path]:
    """fitted_scene.toml, parameters.csv, correlation.csv, fit.json, fit.md,
    error_per_iteration.png and compare/<measurement>/ (holdout/<measurement>/) outputs."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    paths = []
    p = outdir / "fitted_scene.toml"
    p.write_text(scene_to_toml(res.scene), encoding="utf-8")
    paths.append(p)
    p = outdir / "parameters.csv"
    with open(p, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["name", "value", "std_error", "relative_std_error", "unit", "start",
                    "lower_bound", "upper_bound", "at_lower_bound", "at_upper_bound", "scene_keys"])
        for q in res.params:
            v, se = res.values[q.name], res.std_error[q.name]
            lo, hi = res.bounds[q.name]
            w.writerow([q.name, f"{v:.10g}", f"{se:.6g}", f"{se / v:.6g}", q.unit,
                        f"{res.start[q.name]:.10g}", f"{lo:.10g}", f"{hi:.10g}",
                        res.at_bound[q.name] == "lower", res.at_bound[q.name] == "upper",
                        " ".join(q.keys)])
    paths.append(p)
    p = outdir / "correlation.csv"
    names = [q.name for q in res.params]
    with open(p, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["parameter", *names])
        for n, row in zip(names, res.correlation):
            w.writerow([n, *(f"{c:.6f}" for c in row)])
    paths.append(p)
    paths += _write_entries(outdir / "compare", res.per_measurement, res.scene.name)
    if res.holdout:
        paths += _write_entries(outdir / "holdout", res.holdout, f"{res.scene.name} (holdout)")
    p = outdir / "error_per_iteration.png"
    _plot_iterations(p, res)
    paths.append(p)
    summary = {
        "scene": res.scene.name, "free": names,
        "parameters": {q.name: {"value": res.values[q.name], "std_error": res.std_error[q.name],
                                "unit": q.unit, "start": res.start[q.name],
                                "bounds": list(res.bounds[q.name]),
                                "at_bound": res.at_bound[q.name], "scene_keys": list(q.keys)}
                       for q in res.params},
        "correlation": res.correlation, "covariance_ln_p": res.covariance_log,
        "condition_number": res.condition_number, "chi2": res.chi2, "dof": res.dof,
        "reduced_chi2": res.reduced_chi2, "rmse_m": res.rmse, "warnings": res.warnings,
        "verdict": res.verdict, "iterations": res.iterations, "evaluations": res.evaluations,
        "measurements": [{"name": e["name"], "path": e["path"], "metrics": e["metrics"],
                          "structure": e["structure"], "weights": e["weight_source"]}
                         for e in res.per_measurement],
        "holdout": [{"name": e["name"], "path": e["path"], "metrics": e["metrics"],
                     "structure": e["structure"]} for e in res.holdout],
        "n_evaluations": res.n_evaluations, "n_solves": res.n_solves,
        "n_member_runs": res.n_member_runs, "wall_s": res.wall_s, "status": res.status,
        "message": res.message, "overrides": res.overrides, "fit_overrides": res.fit_overrides,
        "lattice_check": res.check,
        "units": "values in the unit column; rmse_m in m; covariance of ln p",
    }
    p = outdir / "fit.json"
    jsonio.write(p, summary)
    paths.append(p)
    p = outdir / "fit.md"
    p.write_text(_fit_md(res), encoding="utf-8")
    paths.append(p)
    return paths


# --------------------------------------------------------------------------- trial sets
def _expand(scene: Scene, name: str) -> tuple[str, ...]:
    """Scene keys of a short name (`HY.X`, `all.X`, `material.X`); other keys as they are."""
    layers = [l.name for l in scene.layers]
    parts = name.split(".")
    if len(parts) == 2 and parts[0] in ("all", "material"):
        return tuple(f"layers.{l}.{parts[1]}" for l in layers)
    if len(parts) == 2 and parts[0] in layers:
        return (f"layers.{name}",)
    return (name,)


def set_overrides(scene: Scene, overrides: dict) -> dict:
    """A parameter set with short names (`HY.E_inf_MPa`, `all.E1_MPa`) as scene overrides."""
    return {k: v for name, v in overrides.items() for k in _expand(scene, name)}


def evaluate_sets(scene: Scene, measurements, sets: dict[str, dict], lattice: str | None = None,
                  quiet: bool = True, tolerance: float | None = FIT_TOLERANCE) -> list[dict]:
    """Rank given parameter sets on measurements: by |e_rel| (the paper's Eq. 11 procedure)
    and by RMSE. All sets of one protocol run as one ensemble.

    Returns one row per set, sorted by |e_rel|: name, e_rel (pooled over all points),
    abs_e_rel, rmse_m, rank_e_rel, rank_rmse, per_measurement {name: {e_rel, rmse_m}}, status."""
    ms = as_measurements(measurements)
    base = loop_scene(scene, lattice, tolerance)
    names = list(sets)
    members = [set_overrides(base, sets[n]) for n in names]
    sums_d = {n: 0.0 for n in names}
    sums_m = {n: 0.0 for n in names}
    sq = {n: 0.0 for n in names}
    npts = 0
    per = {n: {} for n in names}
    status = {n: "ok" for n in names}
    for g in protocol_groups(base, ms):
        results = solve_members(g.scene, members, quiet)   # the fit's model (tolerance too)
        for m in g.measurements:
            npts += m.time_s.size
            for n, r in zip(names, results):
                if r.status != "ok":
                    status[n] = r.status
                    continue
                u = sample_model(r, m)
                met = cmp.metrics(m.time_s, m.deflection_m, u, m.protocol or g.scene.schedule)
                per[n][m.name] = {"e_rel": met["e_rel"], "rmse_m": met["rmse"]}
                sums_d[n] += float(np.sum(m.deflection_m))
                sums_m[n] += float(np.sum(u))
                sq[n] += float(np.sum((m.deflection_m - u) ** 2))
    rows = []
    for n in names:
        ok = status[n] == "ok"
        e = (sums_d[n] - sums_m[n]) / sums_d[n] if ok and sums_d[n] else math.nan
        rows.append({"name": n, "e_rel": e, "abs_e_rel": abs(e),
                     "rmse_m": math.sqrt(sq[n] / npts) if ok else math.nan,
                     "per_measurement": per[n], "status": status[n], "overrides": sets[n]})
    key_inf = lambda v: v if math.isfinite(v) else math.inf  # noqa: E731
    for i, r in enumerate(sorted(rows, key=lambda r: key_inf(r["rmse_m"]))):
        r["rank_rmse"] = i + 1
    rows.sort(key=lambda r: key_inf(r["abs_e_rel"]))
    for i, r in enumerate(rows):
        r["rank_e_rel"] = i + 1
    return rows


def format_sets(rows: list[dict], reference: dict | None = None) -> str:
    """The evaluate_sets table as text (one line per set; `reference`: the paper's e_rel)."""
    head = f"{'set':<14} {'e_rel':>9} {'rank':>4} {'RMSE um':>9} {'rank':>4}"
    if reference:
        head += f" {'paper e_rel':>11}"
    lines = [head]
    for r in rows:
        line = (f"{r['name']:<14} {r['e_rel']:+9.4f} {r['rank_e_rel']:>4d} "
                f"{r['rmse_m'] * 1e6:9.3f} {r['rank_rmse']:>4d}")
        if reference:
            ref = reference.get(r["name"])
            line += f" {ref:11.4f}" if ref is not None else f" {'':>11}"
        lines.append(line + ("" if r["status"] == "ok" else f"  {r['status']}"))
    return "\n".join(lines)

"""`fit`: weighted least squares of free parameters on measured creep curves, in stages.

set-up (`_setup`: names, start, bounds, protocol groups) -> optimiser (`_optimise`: trf in
ln p on a `Problem`, with the `StopRules`) -> result (`_result`: uncertainty, warnings, the
final curves, holdout) -> lattice check and files (docs/fitting.md).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..forward import as_measurements, loop_scene, protocol_groups
from ..measurements import Measurement
from ..spikes import spikes_words
from ..lattice_presets import LATTICE_PRESETS
from ..scene import Scene
from .options import STATUS_OUT_OF_REACH, STATUS_SETTLED, FitError, FitOptions
from .params import (FreeParam, effect_default_bounds, overrides_of, resolve_bounds,
                     resolve_free)
from .predict import lattice_check, measurement_fit, predict_fits
from .problem import EvaluationRecord, Problem
from .report import write_fit
from .result import FitResult, MeasurementFit
from .stopping import OutOfReach, Settled, StopRules, gauss_newton_optimum
from .uncertainty import assess, at_bounds, uncertainty


@dataclass
class _Setup:
    """What the optimiser needs: the measurements, the parameters, their start and bounds."""
    scene: Scene                 # the caller's scene
    base: Scene                  # on the fit's lattice and tolerance
    ms: list[Measurement]
    params: list[FreeParam]
    p_start: dict[str, float]
    p0: np.ndarray
    lo: list[float]
    hi: list[float]
    groups: list                 # ProtocolGroup on the fit lattice
    jgroups: list | None         # the same on the Jacobian lattice
    start_models: dict | None    # {id(m): curve}


@dataclass
class _Optimum:
    """Where the optimiser stopped: the point (ln p), the status and message, the x bounds."""
    x: np.ndarray
    status: int
    message: str
    xlo: np.ndarray
    xhi: np.ndarray


def _free_params(base: Scene, free, start, bounds):
    """The free parameters, their start values and bounds, checked."""
    params = [resolve_free(base, n) for n in free]
    unknown = set(start or {}) - set(free)
    if unknown:
        raise FitError(f"start values for parameters that are not free: {sorted(unknown)}")
    unknown = set(bounds or {}) - set(free)
    if unknown:
        raise FitError(f"bounds for parameters that are not free: {sorted(unknown)}")
    p_start = {p.name: float((start or {}).get(p.name, p.value)) for p in params}
    bounds = {**effect_default_bounds(base, params, p_start), **(bounds or {})}
    lo, hi = resolve_bounds(params, p_start, bounds)
    return params, p_start, lo, hi


def _setup(scene, measurements, free, start, bounds, options: FitOptions,
           start_models) -> _Setup:
    """Read and check everything a fit is given."""
    if not isinstance(scene, Scene):
        from ..scene import load_scene
        scene = load_scene(scene)
    ms = as_measurements(measurements)
    if not ms:
        raise FitError("no measurements to fit")
    free = list(dict.fromkeys(free))
    if not free:
        raise FitError("no free parameters; allowed: names such as HY.E_inf_MPa, all.E1_MPa")
    base = loop_scene(scene, options.lattice, options.tolerance)
    params, p_start, lo, hi = _free_params(base, free, start, bounds)
    groups = protocol_groups(base, ms)
    jl = options.jacobian_lattice
    if jl and jl not in LATTICE_PRESETS:
        raise FitError(f"jacobian_lattice: unknown preset {jl!r}; allowed: "
                       f"{', '.join(LATTICE_PRESETS)}")
    jgroups = None
    if jl and jl != base.lattice.preset:
        jgroups = protocol_groups(loop_scene(scene, jl, options.tolerance), ms)
    if start_models is not None:
        if len(start_models) != len(ms) or any(np.shape(u) != m.time_s.shape
                                                for u, m in zip(start_models, ms)):
            raise FitError("start_models: one curve per measurement, at its times")
        start_models = {id(m): np.asarray(u, float) for u, m in zip(start_models, ms)}
    return _Setup(scene, base, ms, params, p_start,
                  np.array([p_start[p.name] for p in params]), lo, hi, groups, jgroups,
                  start_models)


def _problem(s: _Setup, options: FitOptions) -> Problem:
    """The least-squares problem with the fit's stop rules, evaluated at the start."""
    prob = Problem(s.groups, s.params, s.p0, reach=np.where(s.p0 > 0, s.hi, s.lo),
                   jacobian_groups=s.jgroups, start_models=s.start_models, options=options)
    prob.on_iterate = StopRules(options.rival_chi2, options.settle_gain, options.max_iter)
    ev0 = prob.evaluate(np.zeros(len(s.params)))
    if not ev0.ok:
        raise FitError(f"the model fails at the start values: {ev0.failed[:1]}")
    return prob


def _optimise(s: _Setup, prob: Problem, options: FitOptions) -> _Optimum:
    """trf in x = ln(p / p_start) within the bounds, until converged or stopped."""
    from scipy.optimize import least_squares
    with np.errstate(divide="ignore"):           # x = ln(p / p0): reversed where p0 < 0
        xa, xb = np.log(np.array(s.lo) / s.p0), np.log(np.array(s.hi) / s.p0)
    xlo, xhi = np.minimum(xa, xb), np.maximum(xa, xb)
    try:
        with np.errstate(divide="ignore"):
            sol = least_squares(prob.fun, np.zeros(len(s.params)), jac=prob.jac,
                                bounds=(xlo, xhi), method="trf", x_scale=1.0,
                                ftol=options.ftol, xtol=options.xtol, gtol=options.gtol,
                                max_nfev=max(1, int(options.max_iter)))
        x_end, status, message = sol.x, int(sol.status), str(sol.message)
    except OutOfReach as stop:
        x_end, message = stop.x, str(stop)
        status = STATUS_SETTLED if isinstance(stop, Settled) else STATUS_OUT_OF_REACH
    prob.on_iterate = None                       # the rules are the optimiser's only
    prob.evaluate(x_end)                         # cached: the last accepted point
    prob.jac(x_end)                              # records it as the last iterate
    return _Optimum(x_end, status, message, xlo, xhi)


def _finals(s: _Setup, prob: Problem, ev, ov) -> list[MeasurementFit]:
    """The final model on each measurement: the end point's own curves, no extra solve."""
    from ..scene_overrides import apply_overrides
    finals = []
    for g in s.groups:
        for m in g.measurements:
            sig, src = prob.sigma_of(m)
            finals.append(measurement_fit(m, apply_overrides(g.scene, ov),
                                          ev.models[len(finals)], sig, src))
    return finals


def _warnings(s: _Setup, prob: Problem, opt: _Optimum, unc, ev, at_bound, options):
    """Every warning of the end point: the optimiser's, identifiability, spikes, lattice."""
    warnings = prob.warnings + assess(s.params, (s.lo, s.hi), unc, ev.J, at_bound,
                                      (opt.status, opt.message))
    warnings += [w for w in map(spikes_words, s.ms) if w]
    if s.jgroups is not None:
        warnings.append(f"Jacobian from the {options.jacobian_lattice} lattice: the residual "
                        f"and the fitted curve are the {s.base.lattice.preset} lattice's; the "
                        "steps and the standard errors use its sensitivities, secant-corrected")
    return warnings


def _result(s: _Setup, prob: Problem, opt: _Optimum, options: FitOptions, holdout,
            wall0: float) -> FitResult:
    """The FitResult of the end point (the lattice check not yet run)."""
    from ..scene_overrides import apply_overrides
    ev = prob.evaluate(opt.x)
    values = prob.values(opt.x)
    unc = uncertainty(ev.J, ev.r, len(s.params))
    se = np.abs(values) * np.sqrt(np.maximum(np.diag(unc.covariance_log), 0.0))
    at_bound = at_bounds(s.params, s.p0, opt.x, opt.xlo, opt.xhi)
    ov = overrides_of(s.params, values)
    finals = _finals(s, prob, ev, ov)
    bad = [f"{e.name}: {e.structure['verdict']}" for e in finals
           if e.structure["verdict"] != "consistent with noise"]
    hms = as_measurements(holdout)
    hold = predict_fits(protocol_groups(s.base, hms), ov) if hms else []
    fitted = apply_overrides(s.groups[0].scene, ov)
    fitted.name = f"{s.scene.name}_fit"
    fit_ov = {k: v for k, v in (("lattice.preset", options.lattice),
                                ("jacobian_lattice", s.jgroups and options.jacobian_lattice),
                                ("solver.tolerance", s.base.solver.tolerance)) if v is not None}
    names = [p.name for p in s.params]
    return FitResult(
        scene=fitted, params=s.params, values={n: float(v) for n, v in zip(names, values)},
        std_error={n: float(e) for n, e in zip(names, se)}, start=s.p_start,
        bounds={n: (s.lo[j], s.hi[j]) for j, n in enumerate(names)}, at_bound=at_bound,
        covariance_log=unc.covariance_log, correlation=unc.correlation,
        condition_number=unc.condition_number, chi2=unc.chi2, dof=unc.dof,
        reduced_chi2=unc.chi2 / unc.dof, rmse=ev.rmse_m,
        warnings=_warnings(s, prob, opt, unc, ev, at_bound, options),
        iterations=list(prob.iterations),
        evaluations=[EvaluationRecord.of(e) for e in prob.evaluations],
        per_measurement=finals, verdict="consistent with noise" if not bad else "; ".join(bad),
        holdout=hold, n_evaluations=len(prob.evaluations), n_solves=prob.n_solves,
        n_member_runs=prob.n_member_runs, wall_s=time.time() - wall0, status=opt.status,
        message=opt.message, overrides=ov, fit_overrides=fit_ov,
        chi2_forecast=gauss_newton_optimum(ev.J, ev.r))


def fit(scene: Scene, measurements, free: list[str], *, start: dict | None = None,
        bounds: dict | None = None, holdout=None, out=None,
        options: FitOptions | None = None, start_models=None) -> FitResult:
    """Weighted least squares of `free` parameters on measurements (jointly), trf in ln p.

    Parameters
    ----------
    scene : Scene or path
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
    holdout : optional
        Measurements predicted with the fitted set, not fitted.
    out : path, optional
        A folder for `write_fit`.
    options : FitOptions, optional
        Lattice, solver tolerance, optimiser tolerances, stop rules; default `FitOptions()`.
    start_models : list of numpy.ndarray, optional
        The start values' model curves (m), one per measurement at its times, on the fit
        lattice at the fit's tolerance, already solved by the caller: the first evaluation
        takes them instead of a solve (with `options.jacobian_lattice` only). It is data
        handed over for these measurements and this start, not a setting of how the fit
        runs, so it is not part of FitOptions (which can be shared between fits).

    Returns
    -------
    FitResult
        Values, standard errors, correlations, RMSE against the noise, per-measurement
        residuals, warnings and the fitted scene (docs/fitting.md).

    Raises
    ------
    FitError
        No measurements or free parameters, an unknown name, start, bound or preset, a
        start outside its bounds, or a model that fails at the start values.
    """
    options = options or FitOptions()
    wall0 = time.time()
    s = _setup(scene, measurements, free, start, bounds, options, start_models)
    prob = _problem(s, options)
    opt = _optimise(s, prob, options)
    res = _result(s, prob, opt, options, holdout, wall0)
    if options.check_lattice and options.check_lattice != s.base.lattice.preset:
        res.check = lattice_check(s.scene, s.ms, res.overrides, options.check_lattice,
                                  res.per_measurement, tolerance=options.tolerance)
        res.warnings += res.check.warnings
    if out is not None:
        write_fit(res, out)
    return res

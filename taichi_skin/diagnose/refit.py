"""Refits of the confirmation: fit.fit with the free parameters plus a candidate's, from the
linearised estimate or the effect switched on a little, tied or untied, and the profile of an
effect's size that finds a start for a far, nonlinear estimate (docs/effects.md,
"Confirmation"). `fit_with` is the diagnosis's one call of fit.fit."""
from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import fit as fitmod
from ..fit import FitError
from ..solver.relax import ConvergenceError
from .candidates import (LEVELS, Candidate, a_little, clip_values, from_coefficient,
                         kind_for_scene, level_of, level_value)
from .fingerprints import Fingerprints
from .options import DiagnoseOptions, say
from .results import Analysis, Confirmation, FailedSolve
from .rules import NOISE_REACHED
from .solves import with_effect

# a confirmation refit stops when a step gains under ~1 chi2 unit (ftol x chi2, chi2 ~ N at
# the noise): a tenth of rules.BIC_DECISIVE, finer than any decision taken on it
REFIT_FTOL = (1e-4, 1e-3)
PROFILE_SCALES = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0)   # effect sizes x typical profile visits
PROFILE_ITER = 4                 # free-parameter iterations at each profile point
START_BACKOFFS = 2               # a refit start where the model fails: moved back this often


def fit_with(scene, measurements, free, *, start=None, bounds=None, start_models=None,
             **options):
    """The diagnosis's one call of `fit.fit`.

    Parameters
    ----------
    scene, measurements, free, start, bounds, start_models
        As fit.fit's.
    **options
        The `fit.FitOptions` fields the diagnosis sets: lattice, max_iter, quiet, tolerance,
        jacobian_lattice, ftol, rival_chi2.

    Returns
    -------
    fit.FitResult
    """
    return fitmod.fit(scene, measurements, free, start=start, bounds=bounds,
                      start_models=start_models, options=fitmod.FitOptions(**options))


@dataclass
class RefitContext:
    """What every refit of one analysis shares: the fingerprints, the analysis, the data it
    ran on (`analysed_data`) and the options (lattice, max_iter, quiet, jacobian_lattice)."""
    fp: Fingerprints
    ana: Analysis
    ms: list
    options: DiagnoseOptions


def aic_bic(chi2, k, N) -> tuple[float, float]:
    """AIC = chi2 + 2k and BIC = chi2 + k ln N.

    Parameters
    ----------
    chi2 : float
        The fit's chi2.
    k : int
        Number of fitted parameters.
    N : int
        Number of data points.

    Returns
    -------
    aic, bic : float
    """
    return chi2 + 2 * k, chi2 + k * math.log(N)


def effect_free_params(c: Candidate, row) -> list[str]:
    """The effect's parameters the data determine: its amplitudes and (estimated from the
    scan) its shape parameters, those away from their off value (positive ones for log
    parameters); the rest stay at the estimate.

    Parameters
    ----------
    c : Candidate
        The candidate (its effect class's params, amplitude and shape names, columns).
    row : RankEntry
        Its ranking entry (reads estimate).

    Returns
    -------
    list of str
        Effect parameter names, amplitudes first.
    """
    names = list(c.amp) + list(c.shape)
    return [n for n in names if n in row.estimate and row.estimate[n] != c.cls.params[n].off
            and (row.estimate[n] > 0 or not c.cls.params[n].log)]


def fit_free(names, est) -> list[str]:
    """Of those, the ones fit.fit refits: every nonzero one (it works in ln(p / p_start),
    keeping the sign: a downward sensor drift is refitted as a negative value; holding it at
    its linear estimate froze it for a later round, where a second drift-like effect then
    could not be found).

    Parameters
    ----------
    names : list of str
        Effect parameter names (effect_free_params).
    est : dict of str to float
        Their linear estimates.

    Returns
    -------
    list of str
    """
    return [n for n in names if est.get(n, 0) != 0]


def start_and_bounds(c: Candidate, estimate: dict, names) -> tuple[dict, dict]:
    """Start at the linear `estimate` (inside the effect's bounds), bounds the effect's.

    Parameters
    ----------
    c : Candidate
        The candidate (its effect class's params, amplitude and shape names, columns).
    estimate : dict of str to float
        The linear estimate per parameter (its unit).
    names : iterable of str
        The parameters to start.

    Returns
    -------
    start : dict of str to float
        Starting values, strictly inside the bounds; a non-finite, non-positive or off
        estimate starts at the smallest fingerprint level.
    bounds : dict of str to (float, float)
        (lower, upper) per parameter; a negative estimate keeps the parameter below 0.
    """
    start, bounds = {}, {}
    for k in names:
        p = c.cls.params[k]
        v = estimate[k]
        if math.isfinite(v) and v < 0:        # a signed parameter below 0 stays below 0
            lo, hi = p.lower, min(p.upper, 0.0)
            v = min(max(v, lo / 1.05), hi * 1.05 if hi < 0 else v)
        else:
            lo, hi = max(p.lower, 1e-300), p.upper
            if not (math.isfinite(v) and v > 0 and v != p.off):
                v = level_value(p, LEVELS[-1])
            v = min(max(v, lo * 1.05), hi / 1.05)
        start[k], bounds[k] = v, (lo, hi)
    return start, bounds


def _effect_value(fr, i, q, default):
    """Parameter q of effect i in a fit's scene (a held one keeps its start value)."""
    try:
        return float(getattr(fr.scene.effects[i], "params", {}).get(q, default[q]))
    except (AttributeError, IndexError, TypeError):
        return default[q]


def _tie_groups(row, fit_names) -> list[list[str]]:
    """The fitted parameters the chosen fingerprint column moves together (one column with
    several amplitudes, e.g. sigma_x = sigma_y): refitted as one value, since data that
    only saw them together cannot split them (a degenerate pair stalls the optimiser)."""
    groups = [[q for q in g if q in fit_names] for g in row.tied]
    groups = [g for g in groups if len(g) > 1
              and len({round(row.estimate[q] / row.estimate[g[0]], 9) for q in g}) == 1]
    tied = {q for g in groups for q in g}
    return groups + [[q] for q in fit_names if q not in tied]


def profile(ctx: RefitContext, c: Candidate, row, lead) -> dict | None:
    """The misfit along the size of an effect (profile likelihood).

    The amplitude parameters `lead` at PROFILE_SCALES x typical, on the estimate's side of
    off (the other amplitudes a little on, shape parameters at the estimate), the free
    parameters refitted at each (PROFILE_ITER iterations) from the previous size's values: a
    continuation that follows the basin where the moduli take up what the effect does not.
    Up to 1.5x the linear estimate's size; stops where the model fails or the misfit rises
    (past its best).

    Parameters
    ----------
    ctx : RefitContext
    c : Candidate
    row : RankEntry
        The candidate's ranking entry (`screening.analyse`).
    lead : list of str
        The amplitude parameters profiled together.

    Returns
    -------
    dict or None
        The best point: chi2, RMSE, effect values, the free parameters' step (dtheta_ln),
        the lead and the scale; None when no point ran.
    """
    from ..scene_overrides import apply_overrides
    fp, opts = ctx.fp, ctx.options
    base_dir = Path(fp.scene.source).parent if fp.scene.source else None
    top = max(1.5 * row.level_of_estimate, 2.0)
    est = row.estimate        # on the side of off where the estimate lies
    side = {q: -1.0 if math.isfinite(est.get(q, math.nan))
            and c.cls.params[q].typical != c.cls.params[q].off
            and level_of(c.cls.params[q], est[q]) < 0 else 1.0 for q in lead}
    theta = [0.0] * len(fp.free)
    best = None
    for s in [x for x in PROFILE_SCALES if x <= top]:
        vals = dict(clip_values(c, row.estimate))
        for q in c.amp:
            p = c.cls.params[q]
            vals[q] = level_value(p, side[q] * s) if q in lead else a_little(p, 1.0)
        if any(not (c.cls.params[q].lower <= vals[q] <= c.cls.params[q].upper) for q in lead):
            break
        spec = {"kind": kind_for_scene(c.kind, base_dir), **vals}
        sc = apply_overrides(fp.scene, with_effect(fp.scene, fp.params, theta, spec))
        sc.name, sc.source = fp.scene.name, fp.scene.source
        try:
            fr = fit_with(sc, ctx.ms, list(fp.free), lattice=opts.lattice,
                          max_iter=PROFILE_ITER, quiet=True,
                          tolerance=fp.scene.solver.tolerance,
                          jacobian_lattice=opts.jacobian_lattice)
        except (FitError, ValueError, ConvergenceError):
            break
        theta = [math.log(fr.values[n] / p.value) for n, p in zip(fp.free, fp.params)]
        say(opts.quiet, f"diagnose: profile of {c.kind} at {s:g} x typical ("
            + ", ".join(f"{q} = {vals[q]:.4g}" for q in c.amp)
            + f"): RMSE {fr.rmse * 1e6:.3f} um")
        if best is None or fr.chi2 < best["chi2"]:
            best = {"chi2": fr.chi2, "rmse_m": fr.rmse, "values": vals,
                    "dtheta_ln": list(theta), "lead": list(lead), "scale": s}
        else:                # a continuation is smooth: one rise is past the minimum
            break
    return best


def profiled_refit(ctx: RefitContext, c: Candidate, row, rival) -> Confirmation | None:
    """`profile` along the estimate's direction (all amplitudes together) and, for
    amplitudes a column tied, along each alone; `refit` from the best point (untied when
    that was an alone direction; of parameters the data see alike, one only).

    Returns
    -------
    Confirmation or None
        The refit's confirmation entry, `profiled` (scale, lead, RMSE) added when it ran;
        None when no profile point ran.
    """
    dirs, alike = [list(c.amp)], row.interchangeable
    for q in [q for g in row.tied for q in g if len(c.amp) > 1]:
        if not any(q in g and d[0] in g for g in alike for d in dirs[1:]):
            dirs.append([q])
    pts = [pt for pt in (profile(ctx, c, row, d) for d in dirs) if pt is not None]
    if not pts:
        return None
    pt = min(pts, key=lambda x: x["chi2"])
    e = refit(ctx, c, dataclasses.replace(row, estimate={**row.estimate, **pt["values"]}),
              which=(0,), rival=rival,
              untie=len(pt["lead"]) < len(c.amp) and bool(row.tied),
              start_at=(pt["dtheta_ln"], pt["values"]))
    if e.ok:
        e.profiled = {"scale": pt["scale"], "lead": pt["lead"], "rmse_m": pt["rmse_m"]}
    return e


def _toward(sv: dict, small: dict) -> dict:
    """Each start value halfway toward its "a little" value."""
    return {q: 0.5 * (v + small[q]) for q, v in sv.items()}


def untied_start(c: Candidate, row, start_v: dict) -> dict:
    """One-sided start of an untied refit: in each group a column tied, the parameter whose
    own ("alone") column explains most, at that column's linear estimate (else the group's
    sum), the others switched on a little.

    Parameters
    ----------
    c : Candidate
        The candidate (its effect class's params, amplitude and shape names, columns).
    row : RankEntry
        Its ranking entry (reads singles and tied).
    start_v : dict of str to float
        The tied refit's start per parameter.

    Returns
    -------
    dict of str to float
        The untied start, within the bounds (start_and_bounds).
    """
    singles = {s["column"]: s for s in row.singles}
    alone = {col.amp[0]: (col, singles[col.label]) for col in c.columns
             if len(col.amp) == 1 and not col.shape and col.label in singles}
    out = dict(start_v)
    for g in row.tied:
        g = [q for q in g if q in start_v]
        if len(g) < 2:
            continue
        lead = max(g, key=lambda q: alone[q][1]["explained"] if q in alone else -1.0)
        p = c.cls.params[lead]
        if lead in alone and alone[lead][1]["coef"] > 0:
            col, single = alone[lead]
            out[lead] = from_coefficient(p, col.values[lead], single["coef"])
        else:
            out[lead] = sum(start_v[q] for q in g)
        for q in g:
            if q != lead:
                out[q] = a_little(c.cls.params[q], out[lead])
    return start_and_bounds(c, out, list(out))[0]


def refit(ctx: RefitContext, c: Candidate, row, *, lin=None, which=(0, 1), prior=None,
          rival=None, untie=False, start_at=None) -> Confirmation:
    """fit.fit with the free parameters plus the candidate's (mode "fit" of confirm).

    Start: the best point of the linearised path (`lin`), else the linear estimate. The
    extended model nests the base (the effect at its off value), so its best chi2 is at most
    the base's: a refit that ends above it was stopped in a bad region (a poor start for a
    strongly nonlinear effect), and one short of the noise may sit in a local minimum.
    Either is run once more from the effect switched on a little (the smallest fingerprint
    level) at the base's free values, and the better kept; if both end above the base, the
    entry reports the base point (effect off, marked "no_gain"), the best the extended model
    was seen to do. Parameters that the chosen column moved together are fitted as one tied
    value.

    Parameters
    ----------
    ctx : RefitContext
    c : Candidate
    row : RankEntry
        The candidate's ranking entry (`screening.analyse`).
    lin : Confirmation, optional
        Its linear confirmation along the path (`confirm.confirm_linear`, path=True).
    which : tuple of int
        The starts to try, by preference (0: the path's point where it beat the base, else
        the effect switched on a little; 1: the other; 2: on from the end of prior's fit,
        for a refit stopped by its evaluation limit).
    prior : Confirmation, optional
        An entry of an earlier call whose fit competes with these.
    rival : float, optional
        The chi2 of another candidate's refit that reached the noise: fit.fit stops once
        this one cannot come near it (the entry is marked "out_of_reach", its figures those
        of the stopping point).
    untie : bool
        Every parameter fitted on its own, the only start `untied_start`'s (or start_at).
    start_at : tuple, optional
        (dtheta_ln, effect values): the only start (a `profile` point).

    Returns
    -------
    Confirmation
        The confirmation entry: status, chi2, RMSE, Delta AIC / BIC against the base, the
        effect's fitted values and standard errors, the fit.
    """
    su = _setup(ctx, c, row, untie, start_at, lin)
    if start_at is not None or untie:
        which = (0,)
    best, errors, n_ev = _run_starts(ctx, c, row, su, which, prior, rival, lin)
    if best is None:
        return dataclasses.replace(su.entry, status=f"refit failed: {errors[0].message}",
                                   rmse_m=math.nan, failed=errors[0])
    return _refit_entry(ctx, c, row, su, best, n_ev)


@dataclass
class _Setup:
    """A refit's free names, starts and bounds."""
    names: list              # the effect's parameters the data determine
    fit_names: list          # of those, the ones refitted
    groups: list             # tied groups of fit_names
    vals: dict               # every effect parameter at its (clipped) estimate
    bounds: dict
    small: dict              # the effect switched on a little
    starts: list             # (dtheta_ln, effect values, start values) per start
    free2: list              # the free names of the fit
    index: int               # the effect's index in the scene
    entry: Confirmation     # so far: what every outcome has


def _gname(i, g) -> str:
    return "+".join(f"effects.{i}.{q}" for q in g)


def _setup(ctx, c, row, untie, start_at, lin) -> _Setup:
    """The refit's names, start values, bounds and starts, and its entry so far."""
    fp, ana = ctx.fp, ctx.ana
    k0 = len(fp.free)
    names = effect_free_params(c, row)
    fit_names = fit_free(names, row.estimate)
    groups = [[q] for q in fit_names] if untie else _tie_groups(row, fit_names)
    start_v, bnds = start_and_bounds(c, row.estimate, fit_names)
    if start_at is not None:
        start_v = start_and_bounds(c, {q: start_at[1][q] for q in fit_names}, fit_names)[0]
    elif untie:
        start_v = untied_start(c, row, start_v)
    vals = clip_values(c, row.estimate)
    vals.update(start_v)
    i = len(fp.scene.effects)
    entry = Confirmation(row.kind, "fit", free_added=names, fit_free=fit_names,
                         base_chi2=ana.chi2_actual, base_rmse_m=ana.rmse_actual_m,
                         units={q: c.cls.params[q].unit for q in names}, start=start_v,
                         tied=[g for g in groups if len(g) > 1], untied=untie)
    small = {q: a_little(c.cls.params[q], start_v[q]) for q in fit_names}
    starts = [(row.dtheta_ln, {**vals, **start_v}, start_v),
              ([0.0] * k0, {**vals, **small}, small)]
    if start_at is not None:
        starts[0] = (list(start_at[0]), {**vals, **start_v}, start_v)
    elif untie:          # from the base's free values; a start with all a little on is
        starts[0] = ([0.0] * k0, {**vals, **start_v}, start_v)    # equal again: not tried
    elif lin and lin.ok and lin.point:   # the path's best point
        pt = lin.point
        sv = start_and_bounds(c, pt["estimate"], fit_names)[0]
        first = (pt["dtheta_ln"], {**clip_values(c, pt["estimate"]), **sv}, sv)
        starts = [first, starts[1]] if lin.chi2 < ana.chi2_actual else \
            [starts[1], first]
        entry.start = sv
    free2 = list(fp.free) + [_gname(i, g) for g in groups]
    return _Setup(names, fit_names, groups, vals, bnds, small, starts, free2, i, entry)


def _start_scene(ctx, c, su, j, prior, lin):
    """Start j's scene, its start values, the curves of its first evaluation if solved
    already (the path's member at this very start), and how it is said."""
    from ..scene_overrides import apply_overrides
    fp = ctx.fp
    if j == 2:                 # on from where the prior refit stopped (rules.unsettled)
        sc = copy.deepcopy(prior.fit.scene)
        sv = {q: prior.fit.values[_gname(su.index, g)] for g in su.groups for q in g}
        return sc, sv, {**su.vals, **sv}, None, "on from its evaluation limit at"
    base_dir = Path(fp.scene.source).parent if fp.scene.source else None
    dtheta, start_vals, sv = su.starts[j]
    spec = {"kind": kind_for_scene(c.kind, base_dir), **start_vals}
    ov = with_effect(fp.scene, fp.params, dtheta, spec)
    solved = (lin.model if lin and lin.ok and lin.scene_overrides == ov
              and ctx.options.lattice in (None, fp.scene.lattice.preset) else None)
    return apply_overrides(fp.scene, ov), sv, start_vals, solved, "from"


def _run_starts(ctx, c, row, su, which, prior, rival, lin):
    """The refits from the starts `which` (each moved back toward a little on where the
    model fails at it); returns (the best fit, the failures, the evaluations)."""
    fp, ana, opts = ctx.fp, ctx.ana, ctx.options
    N = ana.n_points
    best, errors = (prior.fit if prior else None), []
    n_ev = (prior.n_evaluations or 0) if prior else 0
    for j in which:
        for _ in range(START_BACKOFFS + 1):
            sc, sv, start_vals, solved, how = _start_scene(ctx, c, su, j, prior, lin)
            sc.name, sc.source = fp.scene.name, fp.scene.source
            say(opts.quiet, f"diagnose: refit with {c.kind} ({', '.join(su.fit_names)} free) "
                f"{how} " + ", ".join(f"{q} = {v:.4g}" for q, v in sv.items()))
            try:
                fr = fit_with(sc, ctx.ms, su.free2,
                              start={_gname(su.index, g): sv[g[0]] for g in su.groups},
                              bounds={_gname(su.index, g): su.bounds[g[0]] for g in su.groups},
                              lattice=opts.lattice, max_iter=opts.max_iter, quiet=opts.quiet,
                              tolerance=fp.scene.solver.tolerance,
                              jacobian_lattice=opts.jacobian_lattice,
                              ftol=float(np.clip(1.0 / N, *REFIT_FTOL)), rival_chi2=rival,
                              start_models=solved if opts.jacobian_lattice else None)
                break
            except (FitError, ValueError, ConvergenceError) as exc:
                fr = None
                errors.append(FailedSolve("refit", row.kind, dict(start_vals), str(exc)))
                # a start beyond where the model runs (an extrapolated linear estimate of a
                # nonlinear effect: a 30 kPa uniaxial pre-tension diverges at once) is moved
                # halfway toward the effect switched on a little, at most twice
                if j == 2 or "at the start values" not in str(exc) or sv == su.small:
                    break
                sv = _toward(sv, su.small)
                su.starts[j] = (su.starts[j][0], {**su.starts[j][1], **sv}, sv)
        if fr is None:
            continue
        n_ev += fr.n_evaluations
        if best is None or fr.chi2 < best.chi2:
            best = fr
        if best.chi2 <= ana.chi2_actual and best.rmse <= NOISE_REACHED * ana.noise_m:
            break                       # the other start only where this one fell short
    return best, errors, n_ev


def _refit_entry(ctx, c, row, su, best, n_ev) -> Confirmation:
    """The entry of a refit that ran: its best fit, or the base point where it gained nothing."""
    ana, names, i = ctx.ana, su.names, su.index
    N, k0 = ana.n_points, len(ctx.fp.free)
    k = k0 + len(names)              # held parameters count too
    fitted = {q: best.values[_gname(i, g)] for g in su.groups for q in g}
    ses = {q: best.std_error[_gname(i, g)] for g in su.groups for q in g}
    entry = dataclasses.replace(su.entry, status="ok", k=k, free=su.free2, fit=best,
                                n_evaluations=n_ev, warnings=list(best.warnings),
                                free_values=dict(best.values),
                                out_of_reach=best.status == fitmod.STATUS_OUT_OF_REACH)
    if best.chi2 > ana.chi2_actual:
        entry = dataclasses.replace(entry, no_gain=True, chi2=ana.chi2_actual,
                                    rmse_m=ana.rmse_actual_m,
                                    values={q: c.cls.params[q].off for q in names},
                                    std_error={q: math.nan for q in names},
                                    residual=[r for r in ana.residual_actual],
                                    refit_rmse_m=best.rmse)
        entry.warnings.append(
            f"both refits ended above the base (RMSE {best.rmse * 1e6:.3g} um > "
            f"{ana.rmse_actual_m * 1e6:.3g} um): the best point seen is the effect off")
    else:
        entry = dataclasses.replace(
            entry, chi2=best.chi2, rmse_m=best.rmse,
            values={q: fitted.get(q, _effect_value(best, i, q, su.vals)) for q in names},
            std_error={q: ses.get(q, row.estimate_se.get(q, math.nan)) for q in names},
            residual=[e.data - e.model for e in best.per_measurement])
    aic0, bic0 = aic_bic(ana.chi2_actual, k0, N)
    aic, bic = aic_bic(entry.chi2, k, N)
    entry.delta_aic, entry.delta_bic = aic - aic0, bic - bic0
    return entry

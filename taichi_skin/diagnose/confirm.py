"""Confirmation: the model with each of the top candidates added, against the base (AIC = chi2
+ 2k, BIC = chi2 + k ln N, Gaussian likelihood with the estimated, fixed noise), by fit.fit
refits (`refit.py`) or, fast, evaluated at the linear estimates in one ensemble solve
(docs/effects.md, "Confirmation")."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from .. import fit as fitmod
from ..forward import protocol_groups, sample_model
from .candidates import Candidate, clip_values, kind_for_scene
from .fingerprints import Fingerprints
from .options import CONFIRM_MODES, DiagnoseOptions
from .refit import (RefitContext, aic_bic, effect_free_params, fit_free, profiled_refit,
                    refit)
from .results import Confirmation, DiagnoseError, FailedSolve
from .rules import (chosen, linear_decisive, needs_second_start, profile_replaces,
                    reaches, refit_kinds, rival_chi2, should_profile, should_untie,
                    unsettled, untie_replaces)
from .screening import stack
from .solves import overrides_at, solve_once, with_effect

PATH_FRACTIONS = (0.5, 0.25)     # points along the linearised step tried as refit starts


def confirm(fp: Fingerprints, ana, options: DiagnoseOptions | None = None, *, kinds=None,
            on_entry=None) -> list:
    """The model with each of the top candidates added, against the base.

    Parameters
    ----------
    fp : Fingerprints
    ana : Analysis or list of Analysis
        The analysis (`screening.analyse`); mode "linear" takes a list of analyses of data
        on the same fingerprints (one solve for all; a list of lists back).
    options : DiagnoseOptions, optional
        confirm_mode "fit": fit.fit refits the free parameters plus the effect's (start: the
        best point of the linearised path; bounds: the effect's), a second start only where
        it can change the answer (`refine_refits`). "linear": one ensemble solve evaluates
        every top candidate at its linearised estimate (free parameters stepped too) and the
        base at its linearised refit; standard errors are the linear ones. "auto": the
        linear confirmation, then refits where it does not settle the question
        (`confirm_auto`). Also top, lattice, max_iter, quiet, jacobian_lattice (the refits'
        Jacobian from this cheaper preset).
    kinds : list of str, optional
        Confirm these candidates instead of the top ones.
    on_entry : callable, optional
        Called with the entries so far each time one ends (diagnose writes its partial
        report there).

    Returns
    -------
    list of Confirmation
        One entry per candidate, in ranked order: status, chi2, RMSE, Delta AIC / BIC, the
        effect's values. A candidate whose solves all fail has a status other than "ok" and
        `failed` (a FailedSolve: stage, values, message).
    """
    opts = options or DiagnoseOptions()
    mode = opts.confirm_mode
    if mode == "auto":
        return confirm_auto(fp, ana, opts, kinds=kinds, on_entry=on_entry)
    if mode == "linear":
        many = isinstance(ana, (list, tuple))
        out = confirm_linear(fp, list(ana) if many else [ana], opts.top, kinds=kinds,
                             quiet=opts.quiet)
        if on_entry is not None and not many:
            on_entry(list(out[0]))
        return out if many else out[0]
    if mode != "fit":
        raise DiagnoseError(f"confirm mode {mode!r}; allowed: {', '.join(CONFIRM_MODES)}")
    return confirm_fit(fp, ana, opts, kinds=kinds, on_entry=on_entry)


def confirm_auto(fp, ana, options: DiagnoseOptions, *, kinds=None, on_entry=None,
                 step=None) -> list:
    """Mode "auto": the linear confirmation, then fit.fit refits when it does not settle the
    question (`rules.linear_decisive`): of the same candidates when no linearised refit
    reaches the noise, of the winner and its close rivals when one does but a rival comes
    close (`rules.refit_kinds`). A refit that fails keeps its linear figures (mode
    "linear"), its failure beside them (`refit_failed`).

    Parameters
    ----------
    fp, ana, options, kinds, on_entry
        As `confirm`'s.
    step : callable, optional
        The confirmation of one mode, called as step(fp, ana, options, kinds=...,
        on_entry=...) (default `confirm`).

    Returns
    -------
    list of Confirmation
        The entries, in the linear confirmation's order.
    """
    step = step or confirm
    lin = step(fp, ana, dataclasses.replace(options, confirm_mode="linear",
                                            jacobian_lattice=None),
               kinds=kinds, on_entry=on_entry)
    if linear_decisive(lin, ana.noise_m):
        return lin

    kept = {}               # one entry per linear entry and failed refit: the same object

    def merged(fits):
        fits = {e.kind: e for e in fits}

        def one(e):
            f = fits.get(e.kind)
            if f is not None and f.ok:
                return f
            if f is not None and f.failed is not None:
                key = (e.kind, id(f.failed))
                if key not in kept:
                    kept[key] = (f.failed, dataclasses.replace(e, refit_failed=f.failed))
                return kept[key][1]
            return e
        return [one(e) for e in lin]
    fits = step(fp, ana, dataclasses.replace(options, confirm_mode="fit"),
                kinds=refit_kinds(lin, ana.noise_m),
                on_entry=(lambda so_far: on_entry(merged(so_far))) if on_entry else None)
    return merged(fits)


class Refitter:
    """The refits of one analysis's candidates (`refit.refit`, `refit.profiled_refit`), for
    `refine_refits`: each takes the candidate's ranking row."""

    def __init__(self, ctx: RefitContext, candidates: dict, lin: dict):
        self.ctx, self.candidates, self.lin = ctx, candidates, lin

    def refit(self, row, which, *, prior=None, rival=None, untie=False, from_path=False):
        """`refit.refit` of the row's candidate from the starts `which` (from_path: its
        linearised path's best point is the first start)."""
        lin = self.lin.get(row.kind) if from_path else None
        return refit(self.ctx, self.candidates[row.kind], row, lin=lin, which=which,
                     prior=prior, rival=rival, untie=untie)

    def profiled(self, row, rival):
        """`refit.profiled_refit` of the row's candidate."""
        return profiled_refit(self.ctx, self.candidates[row.kind], row, rival)


def confirm_fit(fp: Fingerprints, ana, options: DiagnoseOptions, *, kinds=None,
                on_entry=None) -> list:
    """Mode "fit" of `confirm`: one ensemble solve along each candidate's linearised path
    (its best point a refit's start), then the refits (`refine_refits`).

    Parameters
    ----------
    fp : Fingerprints
        The fingerprints (candidates, measurements).
    ana : Analysis
        The analysis.
    options : DiagnoseOptions
        top and quiet are read.
    kinds : collection of str or None
        Confirm these candidates instead of the chosen ones.
    on_entry : callable or None
        Called with each confirmation entry as it is made.

    Returns
    -------
    list of Confirmation
    """
    ms = analysed_data(fp, ana)
    cands = {c.kind: c for c in fp.candidates}
    lin = {e.kind: e for e in confirm_linear(fp, [ana], options.top, kinds=kinds,
                                                path=True, quiet=options.quiet)[0]}
    refitter = Refitter(RefitContext(fp, ana, ms, options), cands, lin)
    return refine_refits(chosen(ana, options.top, kinds), ana.noise_m, refitter, on_entry)


def refine_refits(rows, noise, refitter, on_entry=None) -> list:
    """The refits of the chosen candidates and the second tries that can change the answer.

    In ranked order (a refit that reached the noise is the next's rival, fit's rival_chi2),
    each from its preferred start; the other start where `rules.needs_second_start`; a
    profile of its size where `rules.should_profile` (kept where `rules.profile_replaces`);
    a tied loser once more untied (`rules.should_untie`, kept where
    `rules.untie_replaces`, marked with the tied one's RMSE); a refit stopped by its
    evaluation limit within reach of the best on from where it stopped (`rules.unsettled`:
    marked resumed, and unsettled if it still is).

    Parameters
    ----------
    rows : list of RankEntry
        The candidates' ranking rows (`rules.chosen`).
    noise : float
        The noise (m).
    refitter : Refitter
        Runs the refits (an object with its `refit` and `profiled` methods).
    on_entry : callable, optional
        Called with the entries so far each time one ends.

    Returns
    -------
    list of Confirmation
        One entry per row.
    """
    out = []

    def ended():
        if on_entry is not None:
            on_entry(list(out))
    for row in rows:
        out.append(refitter.refit(row, (0,), rival=rival_chi2(out, noise), from_path=True))
        ended()
    any_reached = any(reaches(e, noise) for e in out)
    for i, (row, e) in enumerate(zip(rows, out)):
        if needs_second_start(e, any_reached, noise):
            out[i] = refitter.refit(row, (1,), prior=e if e.ok else None,
                                    rival=rival_chi2(out[:i] + out[i + 1:], noise),
                                    from_path=True)
            ended()
    profiled = set()
    for i, (row, e) in enumerate(zip(rows, out)):
        rival = rival_chi2(out[:i] + out[i + 1:], noise)
        if should_profile(row, e, out, rival, fitmod.RIVAL_FACTOR):
            profiled.add(i)
            alt = refitter.profiled(row, rival)
            if profile_replaces(alt, e):
                out[i] = alt
                ended()
    for i, (row, e) in enumerate(zip(rows, out)):
        if i not in profiled and should_untie(e, out):
            alt = refitter.refit(row, (0,), untie=True,
                                 rival=rival_chi2(out[:i] + out[i + 1:], noise))
            if untie_replaces(alt, e):
                alt.tied_refit_rmse_m = e.rmse_m
                out[i] = alt
                ended()
    for i, (row, e) in enumerate(zip(rows, out)):
        if unsettled(e, out):
            out[i] = refitter.refit(row, (2,), prior=e)
            out[i].resumed = True
            out[i].unsettled = unsettled(out[i], out)
            ended()
    return out


def analysed_data(fp: Fingerprints, ana) -> list:
    """The measurements the analysis ran on: fp's (times, protocols) with ana's data values
    (analyse() takes other data on the fingerprints' times: the refits must fit those).

    Parameters
    ----------
    fp : Fingerprints
        The fingerprints (reads measurements).
    ana : Analysis
        The analysis (reads data_m, deflection per measurement in m).

    Returns
    -------
    list of Measurement
    """
    return [m if np.array_equal(m.deflection_m, d) else
            dataclasses.replace(m, deflection_m=np.asarray(d, float))
            for m, d in zip(fp.measurements, ana.data_m)]


def path_points(c: Candidate, row, fractions=PATH_FRACTIONS) -> list:
    """Points part of the way along the linearised step (effect amplitudes and the free
    parameters' step scaled by s; shape parameters kept): a strongly nonlinear effect's
    linear estimate overshoots (the fingerprint's slope at a small size overstates what a
    large one does), and the best of these is where a refit starts.

    Parameters
    ----------
    c : Candidate
        The candidate (its effect class's params, amplitude and shape names, columns).
    row : RankEntry
        Its ranking entry (reads estimate and dtheta_ln).
    fractions : sequence of float
        The fractions s of the way along the step.

    Returns
    -------
    list of (dict, list of float)
        Per fraction: effect values (their units) and the free parameters' step in ln p.
    """
    out = []
    for f in fractions:
        est = dict(row.estimate)
        for q in c.amp:
            if q in est:
                p, v = c.cls.params[q], est[q]
                est[q] = (p.off * (v / p.off) ** f if p.log and p.off > 0 and v > 0
                          else p.off + f * (v - p.off))
        out.append((est, [f * d for d in row.dtheta_ln]))
    return out


def confirm_linear(fp: Fingerprints, anas: list, top=3, *, kinds=None, path=False,
                   quiet=True) -> list:
    """Each chosen candidate at its linear estimate, in one ensemble solve per protocol.

    Parameters
    ----------
    fp : Fingerprints
    anas : list of Analysis
        Analyses of data on these fingerprints (`screening.analyse`).
    top : int
        Candidates per analysis (`rules.chosen`).
    kinds : list of str, optional
        These candidates instead of the top ones.
    path : bool
        Also part of the way along the linearised step (`path_points`), for the refits'
        starts (confirm mode "fit"); else the first candidate also at its family trials.
    quiet : bool
        No solver progress lines.

    Returns
    -------
    list of list of Confirmation
        Per analysis, the entries in ranked order (mode "linear"; the best point tried);
        a candidate whose linear estimate is out of range is an entry without figures.
    """
    members, meta, out_of_range = _linear_members(fp, anas, top, kinds, path)
    curves = [[] for _ in members]
    for g in protocol_groups(fp.scene, fp.measurements):
        res = solve_once(g.scene, members, quiet)
        for i, rr in enumerate(res):
            for m in g.measurements:
                curves[i].append((id(m), sample_model(rr, m) if rr.status == "ok" else None,
                                  rr.status))
    base_of, best_of = _best_points(fp, anas, meta, curves)
    cands = {c.kind: c for c in fp.candidates}
    out = [[] for _ in anas]
    for (a, kind), (chi, (est, dth), (i, status), n_tried) in best_of.items():
        row = next(r for r in anas[a].ranking if r.kind == kind)
        entry = _linear_entry(fp, anas[a], cands[kind], row, base_of[a], est, dth, n_tried)
        if chi is None:
            entry.status = f"the model with this effect failed: {status}"
            entry.failed = FailedSolve("linear confirmation", kind, dict(est), status)
        else:
            k0 = len(fp.free)
            k, N = k0 + len(entry.free_added), anas[a].n_points
            aic0, bic0 = aic_bic(base_of[a][0], k0, N)
            aic, bic = aic_bic(chi[0], k, N)
            got = {key_m: u for key_m, u, _ in curves[i]}
            entry = dataclasses.replace(
                entry, chi2=chi[0], rmse_m=chi[1], k=k, delta_aic=aic - aic0,
                delta_bic=bic - bic0, residual=chi[2], scene_overrides=members[i],
                model=[got[id(m)] for m in fp.measurements])
        out[a].append(entry)
    for a, row in out_of_range:
        out[a].append(_out_of_range_entry(cands[row.kind], row, base_of[a]))
    for a in range(len(out)):
        rank = {r.kind: i for i, r in enumerate(anas[a].ranking)}
        out[a].sort(key=lambda e: rank.get(e.kind, 99))
    return out


def _linear_members(fp, anas, top, kinds, path):
    """The ensemble of the linear confirmation: per analysis its linearised base refit and
    each chosen candidate's points; (members, (analysis, row, (estimate, dtheta)) per member,
    the (analysis, row) out of range)."""
    cands = {c.kind: c for c in fp.candidates}
    base_dir = Path(fp.scene.source).parent if fp.scene.source else None
    members, meta, out_of_range = [], [], []
    for a, ana in enumerate(anas):
        members.append(overrides_at(fp.params, ana.dtheta_ln))
        meta.append((a, None, None))
        for j, row in enumerate(chosen(ana, top, kinds)):
            c = cands[row.kind]
            if not row.linear_in_range:
                out_of_range.append((a, row))
                continue
            points = [(row.estimate, row.dtheta_ln)] + (path_points(c, row) if path
                                                               else [])
            if j == 0 and not path:       # the first: trials along its nonlinear parameter
                # (not for the refits' starts: a refit moves that parameter itself)
                points += [(t["estimate"], t["dtheta_ln"]) for t in row.trials]
            for est, dth in points:
                spec = {"kind": kind_for_scene(c.kind, base_dir), **clip_values(c, est)}
                members.append(with_effect(fp.scene, fp.params, dth, spec))
                meta.append((a, row, (est, list(dth))))
    return members, meta, out_of_range


def _best_points(fp, anas, meta, curves):
    """Per analysis the base's (chi2, RMSE, residual) at its linearised refit, and per
    (analysis, kind) the best point tried: (its figures or None, (estimate, dtheta),
    (member, status), points tried)."""
    ms = fp.measurements
    base_of, best_of = {}, {}
    for i, (a, row, est) in enumerate(meta):
        ana = anas[a]
        got = {k: (u, st) for k, u, st in curves[i]}
        us = [got[id(m)][0] for m in ms]
        if any(u is None for u in us):
            chi = None
        else:
            rs = [d - u for d, u in zip(ana.data_m, us)]
            rw = stack([r / sg for r, sg in zip(rs, ana.sigma)])     # the data's noise
            chi = (float(rw @ rw), float(np.sqrt(np.mean(stack(rs) ** 2))), rs)
        if row is None:
            base_of[a] = chi or (ana.chi2_actual, ana.rmse_actual_m,
                                 ana.residual_actual)
            continue
        key = (a, row.kind)
        status = next((st for _, st in got.values() if st != "ok"), "ok")
        n_tried = best_of.get(key, (None, None, None, 0))[3] + 1
        prev = best_of.get(key)
        if prev is None or (chi is not None and (prev[0] is None or chi[0] < prev[0][0])):
            best_of[key] = (chi, est, (i, status), n_tried)
        else:
            best_of[key] = (*prev[:3], n_tried)
    return base_of, best_of


def _linear_entry(fp, ana, c, row, base, est, dth, n_tried) -> Confirmation:
    """A linear confirmation entry without its figures."""
    names = effect_free_params(c, row)
    return Confirmation(row.kind, "linear", free_added=names, fit_free=fit_free(names, est),
                        values={k: est[k] for k in names},
                        std_error={k: row.estimate_se.get(k, math.nan) for k in names},
                        units={k: c.cls.params[k].unit for k in names},
                        base_chi2=base[0], base_rmse_m=base[1], points_tried=n_tried,
                        point={"estimate": dict(est), "dtheta_ln": dth},
                        rmse_pred_m=row.rmse_pred_m)


def _out_of_range_entry(c, row, base) -> Confirmation:
    """The entry of a candidate whose linear estimate is out of range (a refit is needed)."""
    names = effect_free_params(c, row)
    return Confirmation(row.kind, "linear", free_added=names,
                        values={k: row.estimate[k] for k in names},
                        std_error={k: math.nan for k in names},
                        units={k: c.cls.params[k].unit for k in names},
                        base_chi2=base[0], base_rmse_m=base[1],
                        status="linear estimate out of range (a refit is needed)",
                        rmse_m=math.nan, points_tried=0, rmse_pred_m=row.rmse_pred_m)

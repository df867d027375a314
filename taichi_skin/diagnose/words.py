"""The diagnosis's sentences, rendered from the facts the rules decided on (`rules.VerdictFacts`,
the confirmations' entries, the failed solves). No decisions are taken here."""
from __future__ import annotations

import math

from .. import compare as cmp
from .rules import BIC_DECISIVE, EF_MIN, FLOOR_FACTOR, VerdictFacts

PHASE_WORDS = {"ramp": "loading ramp", "dwell": "dwell", "return": "free return"}


def um(x) -> str:
    """A length in m as "x.xx um".

    Parameters
    ----------
    x : float
        A length (m).

    Returns
    -------
    str
    """
    return f"{x * 1e6:.2f} um"


def um3(x) -> str:
    """A length in m in um to 3 digits ("-" for None or not finite), for the report's tables.

    Parameters
    ----------
    x : float or None
        A length (m).

    Returns
    -------
    str
    """
    return "-" if x is None or not math.isfinite(x) else f"{x * 1e6:.3g}"


def param_words(k, v, se, unit) -> str:
    """"k = v +- se unit", or "(fixed at a scan point)" without a standard error.

    Parameters
    ----------
    k : str
        The parameter's name.
    v : float
        Its value (in `unit`).
    se : float or None
        Its standard error (in `unit`); None or not finite: fixed.
    unit : str
        The unit ("" or "-": none shown).

    Returns
    -------
    str
    """
    u = f" {unit}" if unit and unit != "-" else ""
    if se is None or not math.isfinite(se):
        return f"{k} = {v:.4g}{u} (fixed at a scan point)"
    return f"{k} = {v:.4g} +- {se:.2g}{u}"


def verdict_text(f: VerdictFacts, periodic: str = "") -> str:
    """The verdict in words.

    Parameters
    ----------
    f : VerdictFacts
        The code and facts (`rules.decide`).
    periodic : str
        The sentence on the periodic part of what is left (`periodic_words`), said where the
        verdict is unexplained or the winner explains the misfit in part only.

    Returns
    -------
    str
        The sentences, without those on failed solves (`failure_words`).
    """
    st = f.structure
    if f.rule == "white":
        return (f"No effect needed: the residual of the fitted base model is consistent "
                f"with noise (RMS {um(f.rmse_lin_m)}, noise {um(f.noise_m)}, chi2 per "
                f"point {f.chi2_per_point:.2f}; Ljung-Box p {st['ljung_box_p']:.2g}, runs z "
                f"{st['runs_z']:.2f})." + (
                    " It is white but larger than the noise estimated from the data's second "
                    "differences: outliers or heavy-tailed noise, not a missing effect."
                    if f.heavy_tailed else ""))
    where = (f"The misfit is systematic in the {PHASE_WORDS.get(f.phase, f.phase)} "
             f"(lag-1 autocorrelation {st['lag1_autocorr']:.2f}; residual RMS "
             f"{um(f.rmse_lin_m)} against a noise of {um(f.noise_m)}).")
    if f.rule == "floor":
        return (f"{where} But it is below {FLOOR_FACTOR:g}x the numerical error floor "
                f"({um(f.floor_m)}: the model's own change with finer steps, tolerance and "
                "lattice that a re-fit cannot absorb): refine the numerics before attributing "
                "it to missing physics (the floor's curves explain "
                f"{f.floor_share.explained:.0%} of it, leaving "
                f"{um(f.floor_share.rms_after_m)}).")
    if f.floor_m is not None:
        where += (f" The numerical floor ({um(f.floor_m)}) is as large, but its shape "
                  f"explains only {f.floor_share.explained:.0%} of the residual (RMS left "
                  f"{um(f.floor_share.rms_after_m)}): the rest is not numerics.")
    best = f.best
    best_words = (f"best: {best.kind if best else '-'}, "
                  f"{best.explained_excess if best else 0:.0%} of the excess")
    if f.rule == "at_noise":
        return (f"No effect needed: the residual is at the noise level (chi2 per point "
                f"{f.chi2_per_point:.3f} <= {f.band:.3f}; RMS {um(f.rmse_lin_m)}, noise "
                f"{um(f.noise_m)}); what the structure test flags "
                f"({', '.join(st.get('rejected_by', []))}) no candidate explains "
                f"({best_words}).")
    if f.rule == "correlated_noise":
        p = f.correlated
        return (f"No effect needed: the residual is correlated noise, not a misfit (AR(1): "
                f"lag-1 correlation {p['phi']:.2f}, correlation time "
                f"{p['corr_time_s'] * 1e3:.3g} ms, noise {um(p['sigma_m'])}; prewhitened it "
                f"passes the structure test, Ljung-Box p {p['whitened_ljung_box_p']:.2g}); the "
                f"white-noise estimate from second differences ({um(f.noise_m)}) undercounts "
                f"it, which is why the residual looked systematic. No candidate explains it "
                f"({best_words}).")
    if f.rule == "unexplained":
        return where + _unexplained_words(f) + periodic
    return where + _named_words(f, periodic)


def _unexplained_words(f: VerdictFacts) -> str:
    best = f.best
    if best is None:
        why = "no candidate changes the model"
    else:
        why = (f"the best, {best.kind}, explains {best.explained:.0%} of the "
               f"residual, {best.explained_excess:.0%} of its part above the noise")
        if f.explains_linear and f.best_lost:
            why += ", but its confirmation could not be evaluated (below)"
        elif f.explains_linear:
            why += ", but no refit lowers the BIC"
    return (f" No candidate explains it ({why}). The unexplained signature (the residual "
            "after re-fitting the free parameters and removing the best candidate) is drawn "
            "in unexplained.png: a new effect must produce that shape.")


def _named_words(f: VerdictFacts, periodic: str) -> str:
    row, win = f.row, f.win
    what = ("Most likely cause, a measurement artefact rather than skin physics"
            if row.artefact else "The base model's elastic law differs, most likely"
            if row.base_choice else "Most likely missing")
    text = (f" {what}: {row.description[0].lower()}{row.description[1:]} "
            f"({row.kind}); it explains {row.explained:.0%} of the residual")
    if f.screened_out:
        text += (" as a linear fingerprint, under the screening's "
                 f"{EF_MIN:.0%} (a large or strongly nonlinear effect: its change is not "
                 "proportional to its size), but the model with it reaches the noise")
    if win is None:
        text += (f"; predicted RMSE after adding it {um(row.rmse_pred_m)} (linear, not "
                 "confirmed by a refit).")
    else:
        text += _confirmed_words(f)
    if f.rest_correlated is not None:
        p = f.rest_correlated
        text += (f" What it leaves is correlated noise (AR(1): lag-1 correlation "
                 f"{p['phi']:.2f}, noise {p['sigma_m'] * 1e6:.2f} um; prewhitened it passes "
                 f"the structure test), which the white-noise estimate "
                 f"({f.noise_m * 1e6:.2f} um) undercounts: the refit reaches that noise "
                 "(rivals are judged against it too).")
    if f.complete is False:
        text += (f" It explains part of the misfit only: with it the RMSE is "
                 f"{um(win.rmse_m)}, {win.rmse_m / f.judged_noise_m:.1f}x the noise, so "
                 "another effect is missing as well (or a different one mimics part of it): "
                 "the rest is drawn in unexplained.png; a second round (`--rounds 2`, "
                 "diagnose_loop) looks for it." + periodic)
    if row.artefact:
        text += (" Correct the record for it (or keep the effect in the scene) before reading "
                 "skin parameters from the fit.")
    elif row.base_choice:
        text += (f" Keep it as the base model's law ([[effects]] kind = \"{row.kind}\") before "
                 "looking for added effects.")
    return text


def _confirmed_words(f: VerdictFacts) -> str:
    row, win, best = f.row, f.win, f.best
    pars = "; ".join(param_words(k, win.values[k], win.std_error.get(k),
                                 win.units.get(k)) for k in win.free_added)
    how = "refit" if win.mode == "fit" else "linearised refit"
    text = (f"; {how} RMSE {um(win.base_rmse_m)} -> {um(win.rmse_m)} against a "
            f"noise of {um(f.noise_m)} (Delta BIC {win.delta_bic:+.4g}); {pars}.")
    if f.swap:
        text += (" " + "; ".join(" and ".join(g) for g in f.swap) + " act alike on these "
                 "data: which one is the larger is not determined, only the pair.")
    if row.kind != best.kind and f.best_lost:
        text += (f" (First by explained fraction: {best.kind}, "
                 f"{best.explained:.0%}, whose confirmation could not be evaluated.)")
    elif row.kind != best.kind:
        text += (f" (First by explained fraction: {best.kind}, "
                 f"{best.explained:.0%}; the refits prefer {row.kind}.)")
    if f.alternatives:
        why = ("both refits reach the noise and their BIC differs by less than "
               f"{BIC_DECISIVE:g}" if f.complete else
               "neither refit reaches the noise, so the BIC difference is not decisive")
        text += (" Not separable from it with this protocol: " + ", ".join(
            f"{cf.kind} (refit RMSE {um(cf.rmse_m)}, Delta BIC "
            f"{cf.delta_bic:+.4g}" + ("; its refit stopped at the evaluation limit "
                                        "still gaining" if cf.unsettled else "")
            + ")" for cf in f.alternatives) +
            f"; {why}. A longer dwell or return, or another probe depth, tells them "
            "apart" + ("; with linearised refits only (confirm linear) a refit of "
                       "each (confirm fit) may decide." if win.mode == "linear" else "."))
    return text


def periodic_words(entries, periodic) -> str:
    """The sentence on the strongest periodic part (`compare.periodic_part` per measurement,
    None where there is none; `entries` the analysis's per_measurement), "" if none.

    Parameters
    ----------
    entries : list of dict
        The analysis's per_measurement entries (reads name).
    periodic : list of dict or None
        compare.periodic_part of each measurement's rest.

    Returns
    -------
    str
        The sentence with a leading space, or "".
    """
    found = [(e["name"], p) for e, p in zip(entries, periodic) if p]
    if not found:
        return ""
    name, p = max(found, key=lambda x: x[1]["z"])
    return f" What is left of {name} holds " + cmp.periodic_words(p)


def failure_words(lost, kept) -> str:
    """The verdict's sentences on what could not be evaluated ("" if all was).

    Parameters
    ----------
    lost : list of FailedSolve
        The failures that left a candidate or a floor check without figures.
    kept : list of FailedSolve
        Refits that failed where the linearised figures were kept.
    """
    checks = [f for f in lost if f.stage == "floor"]
    lost = [f for f in lost if f.stage != "floor"]
    text = ""
    if lost:
        text += (" Could not be evaluated, so the verdict is on the others: "
                 + "; ".join(f.words() for f in lost) + ".")
    if checks:
        text += (" The numerical floor leaves out a check that failed: "
                 + "; ".join(f.words() for f in checks) + ".")
    if kept:
        text += (" Refit failed, its linearised figures kept: "
                 + "; ".join(f.words() for f in kept) + ".")
    return text


def _or_nan(x) -> float:
    return math.nan if x is None else x


def status_words(conf) -> str:
    """A confirmation's status column in the report: its status and how it was reached.

    Parameters
    ----------
    conf : Confirmation
        The confirmation (reads status, refit_failed, no_gain, unsettled, resumed,
        out_of_reach, tied, profiled, untied and their figures).

    Returns
    -------
    str
    """
    if conf.refit_failed is not None:
        return (f"{conf.status} (linearised figures: its refit failed, "
                f"{conf.refit_failed.message})")
    if conf.no_gain:
        return (f"no gain: both refits ended at {um3(conf.refit_rmse_m)} µm, above the "
                "base; shown at the effect off")
    if conf.unsettled:
        return (f"{conf.status} (unsettled: at the evaluation limit twice, its forecast "
                "within reach of the best)")
    if conf.resumed:
        return f"{conf.status} (run on once from its evaluation limit)"
    if conf.out_of_reach:
        return (f"{conf.status} (stopped after {conf.n_evaluations} evaluations: "
                "out of reach of the best refit)")
    if conf.tied:
        return f"{conf.status} (tied: {'; '.join(' = '.join(g) for g in conf.tied)})"
    if conf.profiled:
        pr = conf.profiled
        return (f"{conf.status} (from a profile of its size: best at {pr['scale']:g} x "
                f"typical of {' + '.join(pr['lead'])}, RMSE {um3(pr['rmse_m'])} µm"
                + ("; untied)" if conf.untied else ")"))
    if conf.untied:
        return (f"{conf.status} (untied, from a one-sided start: the tied refit ended at "
                f"{um3(_or_nan(conf.tied_refit_rmse_m))} µm)")
    return conf.status


def correlated_words(ana) -> str:
    """The report's sentence on the residual's short-range correlation ("" if none).

    Parameters
    ----------
    ana : Analysis
        The analysis (reads correlated_noise's per_measurement: phi, whitened_verdict,
        s1_ratio, consistent).

    Returns
    -------
    str
        The sentence with a leading space, or "" when no lag-1 correlation exceeds 0.1.
    """
    per = (ana.correlated_noise or {}).get("per_measurement", [])
    if not per or not any(e.get("phi", 0) > 0.1 for e in per):
        return ""
    return " Short-range correlation of the residual (AR(1), correlated_noise): " + "; ".join(
        f"lag-1 {e['phi']:.2f}, prewhitened {e.get('whitened_verdict', '-')}, second "
        f"differences {e.get('s1_ratio', math.nan):.2f}x AR(1)'s -> "
        + ("correlated noise" if e["consistent"] else "not noise alone") for e in per) + "."

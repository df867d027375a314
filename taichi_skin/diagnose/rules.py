"""Every decision of the diagnosis and its thresholds: which candidates are confirmed and how,
when a linear answer is decisive, which rivals stay inseparable, and the verdict code with
the facts it rests on (`decide`). Pure functions of the stages' results; no solves, no words
(the sentences are `words.py`'s); it imports only the result types."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from .results import Confirmation, RankEntry

# ---------------------------------------------------------------- thresholds
EF_MIN = 0.5                     # an effect must explain at least half of the residual's
                                 # part above the noise
BIC_MIN = 10.0                   # and lower the BIC by at least this ("very strong" evidence)
NOISE_REACHED = 1.3              # a refit RMSE within 1.3x the noise explains the data
CLOSE_FACTOR = 2.0               # a rival's linear estimate this near the noise may reach it
BIC_DECISIVE = 10.0              # Delta BIC between two rivals that decides (Kass-Raftery)
# a candidate whose linear estimate lies this many times beyond its largest fingerprint
# level, where that fingerprint is this nonlinear, has an untrustworthy linear rank
EXTRAPOLATED_LEVEL, NONLINEAR_ETA = 2.0, 0.5
EXTRA_REFITS = 2                 # at most this many such candidates confirmed beyond the top
WEAK_FIRST = 0.5                 # ... when the first candidate explains less than this
MAX_LINEAR_STEP = 0.7            # a linear estimate moving a free parameter by more than x2
                                 # (ln 2) is not evaluated in the linear confirmation
FLOOR_FACTOR = 2.0               # refuse a missing-physics verdict below 2x the floor
PHI_MAX = 0.9                    # laser noise correlated over at most ~10 samples (AR(1))
S1_BAND = 1.5                    # its second differences within this factor of AR(1)'s
INSEPARABLE_RMSE_RATIO = 1.2     # neither reaches the noise: a rival this near is as plausible


# ---------------------------------------------------------------- screening and choice
def rank_untrustworthy(row) -> bool:
    """A linear rank that says little: the estimate extrapolates a strongly nonlinear
    fingerprint far beyond its levels (a pre-tension of 18 kPa seen through columns of
    1.25-5 kPa explained 4 % where its refit may explain all).

    Parameters
    ----------
    row : RankEntry
        A ranked candidate (reads level_of_estimate and the eta of its nonlinearity).

    Returns
    -------
    bool
        True when level_of_estimate > EXTRAPOLATED_LEVEL and the largest eta > NONLINEAR_ETA.
    """
    eta = max((x["eta"] for x in row.nonlinearity), default=0.0)
    return (row.level_of_estimate > EXTRAPOLATED_LEVEL
            and eta > NONLINEAR_ETA)


def chosen(ana, top, kinds=None) -> list:
    """The candidates to confirm: the top ones by explained fraction; and, when even the
    first explains less than WEAK_FIRST of the residual (the ranking has not found its
    cause), up to EXTRA_REFITS more whose linear rank is untrustworthy (rank_untrustworthy).
    kinds: these candidates instead (in ranked order).

    Parameters
    ----------
    ana : Analysis
        The analysis; its ranking (ok, kind, explained) is read.
    top : int
        How many of the top candidates (at least 1).
    kinds : collection of str or None
        Confirm these candidate kinds instead (in ranked order).

    Returns
    -------
    list of RankEntry
    """
    ok = [r for r in ana.ranking if r.ok]
    if kinds:
        return [r for r in ok if r.kind in kinds]
    rows = ok[:max(top, 1)]
    if ok and ok[0].explained < WEAK_FIRST:
        rows += [r for r in ok[len(rows):] if rank_untrustworthy(r)][:EXTRA_REFITS]
    return rows


def near_floor(rmse_lin_m: float, floor_m: float) -> bool:
    """The residual is within FLOOR_FACTOR of the numerical floor: the floor's curves must
    be tried on it before a missing-physics verdict.

    Parameters
    ----------
    rmse_lin_m : float
        RMS of the residual after the linearised base refit (m).
    floor_m : float
        The numerical floor (m).
    """
    return rmse_lin_m < FLOOR_FACTOR * floor_m


def ar1_consistent(phi: float, whitened_verdict: str, s1_ratio: float) -> bool:
    """A residual is AR(1) noise when 0 < phi <= PHI_MAX, its prewhitened residual passes the
    structure test and its second differences are within S1_BAND of AR(1)'s.

    Parameters
    ----------
    phi : float
        The residual's AR(1) coefficient.
    whitened_verdict : str
        The structure test's verdict on the prewhitened residual.
    s1_ratio : float
        RMS of its second differences over AR(1)'s prediction.
    """
    return (0.0 < phi <= PHI_MAX and whitened_verdict == "consistent with noise"
            and 1.0 / S1_BAND <= s1_ratio <= S1_BAND)


# ---------------------------------------------------------------- confirmations
def _or_inf(x) -> float:
    """x, or inf where it does not apply (None)."""
    return math.inf if x is None else x


def usable(entries) -> list:
    """Confirmations that ran ("ok") with a finite RMSE.

    Parameters
    ----------
    entries : list of Confirmation
        The confirmations (reads ok and rmse_m).

    Returns
    -------
    list of Confirmation
    """
    return [e for e in entries if e.ok and math.isfinite(e.rmse_m)]


def bic_best(entries):
    """The entry with the lowest Delta BIC among usable confirmations that gained (None if
    none; linear ones never carry no_gain).

    Parameters
    ----------
    entries : list of Confirmation
        The confirmations (reads ok, rmse_m, no_gain, delta_bic).

    Returns
    -------
    Confirmation or None
    """
    ok = [e for e in usable(entries) if not e.no_gain]
    return min(ok, key=lambda e: e.delta_bic) if ok else None


def reaches(e, noise) -> bool:
    """A confirmation entry whose refit explains the data to the noise (NOISE_REACHED).

    Parameters
    ----------
    e : Confirmation
        The entry (reads ok, no_gain, rmse_m in m).
    noise : float
        The white-noise level (m).
    """
    return (e.ok and not e.no_gain
            and e.rmse_m <= NOISE_REACHED * noise)


def rival_chi2(entries, noise):
    """The lowest chi2 among refits that reached the noise (None if none did): a refit that
    cannot come near it is stopped (fit's rival_chi2), since the BIC decision between the
    two is already taken by a wide margin (docs/effects.md, "Confirmation").

    Parameters
    ----------
    entries : list of Confirmation
        The confirmations (reads ok, no_gain, rmse_m in m, delta_bic, kind).
    noise : float
        The white-noise level (m).
        The chi2 of each entry is read too.

    Returns
    -------
    float or None
    """
    chis = [e.chi2 for e in entries if reaches(e, noise)]
    return min(chis) if chis else None


def close_rivals(entries, noise) -> list:
    """Linear entries other than the lowest-BIC one whose estimate is within CLOSE_FACTOR x
    the noise: their own refit may reach the noise too. So may one whose ranking predicted
    that close but whose linear estimate could not be evaluated (out of range: a large,
    nonlinear effect) or evaluated far worse than predicted: the linearisation failed there,
    so only a refit can tell.

    Parameters
    ----------
    entries : list of Confirmation
        The confirmations (reads ok, no_gain, rmse_m in m, delta_bic, kind).
    noise : float
        The white-noise level (m).
        rmse_pred_m (m, the ranking's prediction) is read too.

    Returns
    -------
    list of Confirmation
        The close rivals of bic_best(entries), in order.
    """
    ok = usable(entries)
    win = bic_best(entries)
    return [e for e in entries if e.kind != win.kind
            and min(e.rmse_m if e in ok else math.inf,
                    _or_inf(e.rmse_pred_m)) <= CLOSE_FACTOR * noise]


def linear_decisive(entries, noise) -> bool:
    """The linearised confirmations settle the question when the one with the lowest BIC
    reaches the noise and no rival comes close to it: the data are explained, a refit could
    only confirm it.

    Parameters
    ----------
    entries : list of Confirmation
        The confirmations (reads ok, no_gain, rmse_m in m, delta_bic, kind).
    noise : float
        The white-noise level (m).

    Returns
    -------
    bool
    """
    win = bic_best(entries)
    if win is None:
        return False
    return win.rmse_m <= NOISE_REACHED * noise and not close_rivals(entries, noise)


def refit_kinds(entries, noise) -> list:
    """What auto mode refits when the linear answer is not decisive: every entry when no
    linear estimate reaches the noise, else the winner and its close rivals.

    Parameters
    ----------
    entries : list of Confirmation
        The confirmations (reads ok, no_gain, rmse_m in m, delta_bic, kind).
    noise : float
        The white-noise level (m).

    Returns
    -------
    list of str
        The candidate kinds to refit, the winner first where there is one.
    """
    win = bic_best(entries)
    if win is not None and win.rmse_m <= NOISE_REACHED * noise:
        return [win.kind] + [e.kind for e in close_rivals(entries, noise)]
    return [e.kind for e in entries]


def needs_second_start(e, any_reached: bool, noise) -> bool:
    """A refit is run once more from its other start where it failed or ended above the
    base (no_gain), and, while no candidate has reached the noise (`any_reached`), where it
    fell short of it (a local minimum may hide the effect that explains the data).

    Parameters
    ----------
    e : Confirmation
        The refit (reads ok, no_gain, rmse_m).
    any_reached : bool
        Whether some candidate's refit has reached the noise.
    noise : float
        The white-noise level (m).
    """
    return not e.ok or bool(e.no_gain) or not (
        any_reached or reaches(e, noise))


def should_profile(row, e, entries, rival, rival_factor) -> bool:
    """A candidate whose linear rank is untrustworthy and whose refit is not the BIC best is
    profiled along its size; not where another refit reached the noise (chi2 `rival`) and
    this one ended beyond rival_factor x it: at its best it could tie, not replace it.

    Parameters
    ----------
    row : RankEntry
        The candidate's ranking entry (rank_untrustworthy is read).
    e : Confirmation
        Its refit (reads chi2).
    entries : list of Confirmation
        All the refits (for bic_best).
    rival : float or None
        The lowest chi2 of a refit that reached the noise (rival_chi2).
    rival_factor : float
        How far above `rival` a chi2 may end and still be profiled.

    Returns
    -------
    bool
    """
    return (rank_untrustworthy(row) and e is not bic_best(entries) and not (
        rival is not None and _or_inf(e.chi2) > rival_factor * rival))


def profile_replaces(alt, e) -> bool:
    """A profiled refit `alt` replaces the entry `e` when it ran, and `e` failed, gained
    nothing, or ended at a higher chi2.

    Parameters
    ----------
    alt : Confirmation or None
        The profiled refit (reads ok, chi2).
    e : Confirmation
        The entry it may replace (reads ok, no_gain, chi2).
    """
    return (alt is not None and alt.ok
            and (not e.ok or e.no_gain or alt.chi2 < e.chi2))


def untie_replaces(alt, e) -> bool:
    """An untied refit `alt` replaces the tied entry `e` when it ran and gained, and `e`
    failed or ended at a higher chi2.

    Parameters
    ----------
    alt : Confirmation
        The untied refit (reads ok, no_gain, chi2).
    e : Confirmation
        The tied entry (reads ok, chi2).
    """
    return (alt.ok and not alt.no_gain
            and (not e.ok or alt.chi2 < e.chi2))


def should_untie(e, entries) -> bool:
    """A tied refit (its column moved several amplitudes together) that is not the BIC best:
    the data may want them unequal, which only an untied refit can reach.

    Parameters
    ----------
    e : Confirmation
        The refit (reads tied).
    entries : list of Confirmation
        All the refits (for bic_best).
    """
    return bool(e.tied) and e is not bic_best(entries)


def unsettled(e, entries) -> bool:
    """A refit that hit its evaluation limit (fit status 0) behind the best of `entries`
    whose Gauss-Newton forecast (FitResult.chi2_forecast, in BIC) comes within
    BIC_DECISIVE of that best: the comparison is not decided yet.

    Parameters
    ----------
    e : Confirmation
        The refit (reads ok, no_gain, chi2, delta_bic and fit: its status and chi2_forecast).
    entries : list of Confirmation
        All the refits; the others that ran and gained give the best delta_bic.
    """
    fr = e.fit
    if not e.ok or e.no_gain or fr is None or fr.status != 0:
        return False
    others = [x for x in entries if x.kind != e.kind and x.ok
              and not x.no_gain]
    if not others:
        return False
    best = min(x.delta_bic for x in others)
    gain = e.chi2 - min(fr.chi2_forecast, e.chi2)
    return e.delta_bic > best and e.delta_bic - gain < best + BIC_DECISIVE


def inseparable(win, confirmed, noise, noise_factor=NOISE_REACHED,
                rmse_ratio=INSEPARABLE_RMSE_RATIO) -> list:
    """Confirmed rivals of the winner that the data cannot reject. When the winner's refit
    does not reach the noise (RMSE > noise_factor x noise, so both models are misspecified
    and their BIC gap says little), a rival whose refit RMSE is within rmse_ratio of the
    winner's is as plausible. When it does, a rival that reaches the noise as well with a
    BIC within BIC_DECISIVE of the winner's explains the data as well. A rival whose refit
    is still unsettled (at its evaluation limit twice, forecast within reach) is not
    rejected either.

    Parameters
    ----------
    win : Confirmation
        The winner (reads kind, rmse_m, delta_bic).
    confirmed : list of Confirmation
        The confirmed candidates (reads kind, rmse_m, delta_bic, unsettled).
    noise : float
        The noise the winner is judged against (m).
    noise_factor : float
        A refit with RMSE <= noise_factor x noise reaches the noise.
    rmse_ratio : float
        A rival this near the winner's RMSE is as plausible when neither reaches the noise.

    Returns
    -------
    list of Confirmation
    """
    rivals = [cf for cf in confirmed if cf is not win and cf.kind != win.kind]
    if win.rmse_m <= noise_factor * noise:
        return [cf for cf in rivals if (cf.rmse_m <= noise_factor * noise
                and cf.delta_bic - win.delta_bic < BIC_DECISIVE) or cf.unsettled]
    return [cf for cf in rivals if cf.rmse_m <= rmse_ratio * win.rmse_m
            or cf.unsettled]


def screened_out(code: str, ana) -> bool:
    """An "unexplained" linear verdict (`code`) that the confirmation must still test: a
    misfit well above the noise (RMSE > CLOSE_FACTOR x noise) with candidates that change
    the model. Linear fingerprints, built at sizes up to `typical`, can underrate an effect
    much larger than that; a refit does not.

    Parameters
    ----------
    code : str
        The linear verdict code.
    ana : Analysis
        The analysis (reads ranking, rmse_lin_m and noise_m, in m).

    Returns
    -------
    bool
    """
    ranked = [r for r in ana.ranking if r.ok]
    return (code == "unexplained" and bool(ranked)
            and ana.rmse_lin_m > CLOSE_FACTOR * ana.noise_m)


def pair_short(results) -> bool:
    """Two rounds named two effects and the pair's refit still falls short of the noise.

    Parameters
    ----------
    results : list of DiagnoseResult
        The rounds' diagnoses (reads code, scene_with_winner, the last ladder RMSE in m and
        analysis.noise_m).
    """
    if len(results) != 2 or any(r.code != "missing_physics" or r.scene_with_winner is None
                                for r in results):
        return False
    return results[1].ladder[-1][1] > NOISE_REACHED * results[1].analysis.noise_m


def revision_replaces(first, second, revised) -> bool:
    """A stepwise revision's diagnosis `revised` (round 2's effect alone in the model)
    replaces round 1's effect when it names another one and the new pair ends lower.

    Parameters
    ----------
    first : DiagnoseResult
        Round 1's diagnosis (reads winner).
    second : DiagnoseResult
        Round 2's diagnosis, the pair (reads the last ladder RMSE, m).
    revised : DiagnoseResult
        Round 2's effect alone in the model (reads code, winner, scene_with_winner, the last
        ladder RMSE).
    """
    before, after = second.ladder[-1][1], revised.ladder[-1][1]
    return not (revised.code != "missing_physics" or revised.winner in (None, first.winner)
                or revised.scene_with_winner is None or not after < before)


# ---------------------------------------------------------------- the verdict
@dataclass(frozen=True)
class VerdictFacts:
    """The verdict code and the facts it rests on (what `words.verdict_text` says).

    rule: which rule decided: "white" (the residual passes the structure test), "floor"
    (below the numerical floor), "at_noise" (chi2 per point within the noise band),
    "correlated_noise" (AR(1) noise), "unexplained", "named" (a candidate named).
    """
    code: str                         # no_effect_needed | below_floor | unexplained |
    rule: str                         # missing_physics
    n_points: int
    noise_m: float                    # the white-noise estimate
    rmse_lin_m: float                 # residual RMS after the linearised base refit
    chi2_per_point: float
    band: float                       # chi2 per point within 1 + 3 sqrt(2 / N): at the noise
    structure: dict                   # the structure test of the worst measurement
    phase: str | None                 # its phase of the largest misfit
    best: RankEntry | None = None     # the first ranked candidate
    floor_m: float | None = None      # the floor where the residual is near it
    floor_share: object = None        # floor.FloorShare where near it
    heavy_tailed: bool = False        # white, but chi2 per point far above the band
    correlated: dict | None = None    # rule correlated_noise: the most correlated measurement
    explains_linear: bool = False     # the best explains >= EF_MIN and lowers the BIC
    best_lost: bool = False           # the best's confirmation could not be evaluated
    row: RankEntry | None = None      # missing_physics: the named candidate
    win: Confirmation | None = None   # its confirmation (None: not confirmed)
    screened_out: bool = False        # named by its confirmation, under the screening's EF_MIN
    swap: list = field(default_factory=list)          # parameter groups the data see alike
    judged_noise_m: float | None = None               # the noise the winner is judged against
    rest_correlated: dict | None = None               # what the win leaves: AR(1) (phi, sigma)
    alternatives: list = field(default_factory=list)  # inseparable confirmations
    complete: bool | None = None      # the winner's refit reaches the (judged) noise


def decide(ana, confirmations=None, floor=None, share=None, judged=None) -> VerdictFacts:
    """The verdict code and its facts, a pure function of the analysis, the confirmations
    and the floor.

    Parameters
    ----------
    ana : Analysis
        The analysis (`screening.analyse`).
    confirmations : list of Confirmation, optional
        The confirmations (`confirm.confirm`); None: not run.
    floor : floor.Floor, optional
        The numerical floor (`floor.error_floor`).
    share : floor.FloorShare, optional
        `floor.floor_share(ana, floor)` where `near_floor` holds.
    judged : dict, optional
        Per confirmed kind: (the noise it is judged against, the AR(1) facts of what it
        leaves or None) (`verdict.effective_noise`); default the white noise.

    Returns
    -------
    VerdictFacts
        The rules, in order: the residual passes the structure test: no effect needed; its
        RMS is below FLOOR_FACTOR x the floor and the floor's curves take it to
        NOISE_REACHED x the noise: below the floor; the best candidate explains < EF_MIN of
        the residual's part above the noise or no candidate lowers the BIC by BIC_MIN (in the
        confirmation when it ran): no effect needed at the noise level (chi2 per point within
        3 standard deviations of 1) or when the residual is AR(1) noise, else unexplained;
        else the confirmed candidate with the lowest BIC is named (a confirmation that
        reaches the noise names its effect whatever its linear fraction), with the rivals
        its data cannot reject.
    """
    N, noise = ana.n_points, ana.noise_m
    worst = max(ana.per_measurement, key=lambda e: e["structure"].get("rms", 0) / max(
        e["structure"].get("noise", 0) or 1e-300, 1e-300))
    st = worst["structure"]
    phases = st.get("rms_over_noise_phase", {})
    chi2n = ana.chi2_lin / max(N, 1)
    ranking = [r for r in ana.ranking if r.ok]
    best = ranking[0] if ranking else None
    facts = dict(n_points=N, noise_m=noise, rmse_lin_m=ana.rmse_lin_m,
                 chi2_per_point=chi2n, band=1.0 + 3.0 * math.sqrt(2.0 / max(N, 1)),
                 structure=st, phase=max(phases, key=phases.get) if phases else None,
                 best=best)
    if not ana.systematic:
        return VerdictFacts("no_effect_needed", "white", **facts,
                            heavy_tailed=chi2n > facts["band"] + 1.0)
    near = floor is not None and near_floor(ana.rmse_lin_m, floor.floor_m)
    if near:
        facts.update(floor_m=floor.floor_m, floor_share=share)
        if share.rms_after_m <= NOISE_REACHED * noise:
            return VerdictFacts("below_floor", "floor", **facts)
    judged = judged or {}
    noise_of = lambda cf: judged.get(cf.kind, (noise, None))  # noqa: E731
    explains = best is not None and best.explained_excess >= EF_MIN and \
        best.delta_bic_lin < -BIC_MIN
    confirmed = [cf for cf in (confirmations or []) if cf.ok
                 and cf.delta_bic < -BIC_MIN]
    # a large or strongly nonlinear effect defeats the linear screening, not a solve: a
    # confirmation that reaches the noise explains the misfit whatever its linear fraction
    reached = [] if explains or chi2n <= facts["band"] else [
        cf for cf in confirmed if cf.rmse_m <= NOISE_REACHED * noise_of(cf)[0]]
    if reached:
        confirmed = reached
    if not (explains or reached) or (confirmations is not None and not confirmed):
        return _not_named(ana, confirmations, facts, explains)
    win = min(confirmed, key=lambda cf: cf.delta_bic) if confirmed else None
    row = next(r for r in ranking if r.kind == (win.kind if win else best.kind))
    named = dict(row=row, win=win, screened_out=bool(reached),
                 best_lost=best.kind in _lost(confirmations))
    if win is None:
        return VerdictFacts("missing_physics", "named", **facts, **named,
                            explains_linear=explains)
    judged_noise, rest_cn = noise_of(win)
    alts = inseparable(win, confirmed, judged_noise)
    if win.mode == "linear" and win.rmse_m > NOISE_REACHED * judged_noise:
        # a linear-mode evaluation holds the other parameters at their linear values: a
        # rival that the linear analysis predicts at the noise is not rejected by it
        pred = {r.kind: r.rmse_pred_m for r in ranking}
        alts += [cf for cf in confirmed if cf.kind != win.kind and cf not in alts
                 and pred.get(cf.kind, math.inf) <= NOISE_REACHED * judged_noise]
    swap = [g for g in row.interchangeable
            if len({round(win.values.get(q, 0.0), 12) for q in g}) > 1]
    return VerdictFacts("missing_physics", "named", **facts, **named, explains_linear=explains,
                        swap=swap, judged_noise_m=judged_noise, rest_correlated=rest_cn,
                        alternatives=alts,
                        complete=bool(win.rmse_m <= NOISE_REACHED * judged_noise))


def _lost(confirmations) -> set:
    """The kinds whose confirmation failed to run."""
    return {cf.kind for cf in confirmations or [] if not cf.ok
            and cf.failed is not None}


def _not_named(ana, confirmations, facts, explains) -> VerdictFacts:
    """No candidate is named: at the noise level, correlated noise, or unexplained."""
    if facts["chi2_per_point"] <= facts["band"]:
        return VerdictFacts("no_effect_needed", "at_noise", **facts, explains_linear=explains)
    cn = ana.correlated_noise
    if cn.get("consistent"):
        p = max(cn["per_measurement"], key=lambda e: e["phi"])
        return VerdictFacts("no_effect_needed", "correlated_noise", **facts, correlated=p,
                            explains_linear=explains)
    best = facts["best"]
    return VerdictFacts("unexplained", "unexplained", **facts, explains_linear=explains,
                        best_lost=best is not None and best.kind in _lost(confirmations))

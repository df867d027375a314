"""The verdict: the rules' code and facts (`rules.decide`) with the words rendered from them
(`words.verdict_text`), and the record of every solve that failed."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import compare as cmp
from .floor import Floor, floor_share
from .results import FailedSolve
from .rules import NOISE_REACHED, VerdictFacts, decide, near_floor
from .screening import correlated_noise
from .words import failure_words, periodic_words, verdict_text


@dataclass
class Verdict:
    """The diagnosis's verdict: its code, its words, and the facts they rest on."""
    code: str                    # no_effect_needed | missing_physics | unexplained | below_floor
    text: str
    facts: VerdictFacts
    winner: str | None = None    # missing_physics: the named effect
    alternatives: list = field(default_factory=list)   # kinds the data cannot tell from it
    complete: bool | None = None  # missing_physics: its refit reaches the noise
    periodic: list | None = None  # unexplained: compare.periodic_part per measurement
    failed: list = field(default_factory=list)   # names of the candidates / checks lost


def failures(ana, confirmations: list | None = None, floor: Floor | None = None
             ) -> list[FailedSolve]:
    """Every solve of the diagnosis that failed.

    Returns
    -------
    list of FailedSolve
        Fingerprint members, confirmations (a refit that failed where auto mode kept the
        linear figures too) and floor checks.
    """
    out = list(ana.failed)
    for cf in confirmations or []:
        out += [f for f in (cf.failed, cf.refit_failed) if f is not None]
    out += [v.failed for v in (floor.variants.values() if floor else []) if v.failed]
    return out


def not_evaluated(ana, confirmations: list | None = None, floor: Floor | None = None
                  ) -> list[FailedSolve]:
    """The failures that left a candidate or a floor check without figures.

    Returns
    -------
    list of FailedSolve
        Per candidate or floor check, the first failure: every fingerprint of a candidate,
        its confirmation, a floor check.
    """
    out = {}
    for r in ana.ranking:
        if r.status.startswith("every fingerprint run failed"):
            f = next((f for f in ana.failed if f.kind == r.kind), None)
            if f is not None:
                out.setdefault(r.kind, f)
    for cf in confirmations or []:
        if not cf.ok and cf.failed is not None:
            out.setdefault(cf.kind, cf.failed)
    for v in (floor.variants.values() if floor else []):
        if v.failed is not None:
            out.setdefault(v.label, v.failed)
    return list(out.values())


def effective_noise(win, ana, noise: float) -> tuple[float, dict | None]:
    """The noise a confirmation is judged against: where its refit stays above NOISE_REACHED x
    the white-noise estimate but leaves correlated noise (`screening.correlated_noise`),
    that noise's std (the white estimate undercounts it).

    Returns
    -------
    tuple
        (the noise, m; None or the AR(1) facts of what the refit leaves: phi, sigma_m).
    """
    if win.rmse_m <= NOISE_REACHED * noise or win.residual is None:
        return noise, None
    cn = correlated_noise(win.residual, ana.time_s)
    if not cn["consistent"]:
        return noise, None
    p = max(cn["per_measurement"], key=lambda e: e["phi"])
    sigma = max(noise, max(e["sigma_m"] for e in cn["per_measurement"]))
    return sigma, {"phi": p["phi"], "sigma_m": sigma}


def rest(ana, row) -> list:
    """Per measurement: the linearised residual less a candidate's explained curve.

    Parameters
    ----------
    ana : Analysis
        The analysis (reads residual_lin, m per measurement).
    row : RankEntry or None
        The candidate (reads explained_curve_m); None: the residual itself.

    Returns
    -------
    list of numpy.ndarray
        What is left per measurement (m).
    """
    cur = row.explained_curve_m if row is not None else None
    return [r - (cur[i] if cur is not None else 0.0)
            for i, r in enumerate(ana.residual_lin)]


def periodic(ana, rests: list) -> list:
    """`compare.periodic_part` of each measurement's rest (None where there is none).

    Parameters
    ----------
    ana : Analysis
        The analysis (reads time_s in s and sigma in m, per measurement).
    rests : list of numpy.ndarray
        What is left per measurement (m), as rest() gives.

    Returns
    -------
    list of dict or None
    """
    ts = ana.time_s or [None] * len(rests)
    sig = ana.sigma or [None] * len(rests)
    return [cmp.periodic_part(t, r, float(np.sqrt(np.mean(s ** 2))))
            if t is not None and s is not None else None for t, r, s in zip(ts, rests, sig)]


def verdict(ana, confirmations: list | None = None, floor: Floor | None = None
            ) -> Verdict:
    """The diagnosis in words and a code (a pure function of its arguments).

    Parameters
    ----------
    ana : Analysis
        The analysis (`screening.analyse`).
    confirmations : list of Confirmation, optional
        The confirmations (`confirm.confirm`); None: not run.
    floor : Floor, optional
        The numerical floor (`floor.error_floor`).

    Returns
    -------
    Verdict
        Code "no_effect_needed", "missing_physics", "unexplained" or "below_floor" by the
        rules of `rules.decide`; a candidate or floor check whose solves failed is named at
        the end of the text with the stage, parameter values and message of its failure
        (`failed`: their names); the rules act on what was evaluated.
    """
    share = (floor_share(ana, floor) if floor is not None and ana.systematic
             and near_floor(ana.rmse_lin_m, floor.floor_m) else None)
    judged = {cf.kind: effective_noise(cf, ana, ana.noise_m)
              for cf in confirmations or [] if cf.ok}
    f = decide(ana, confirmations, floor, share, judged)
    per, said = None, ""
    entries = ana.per_measurement
    if f.code == "unexplained":
        per = periodic(ana, rest(ana, f.best))
        said = periodic_words(entries, per)
    elif f.complete is False:
        rests = ([np.asarray(x) for x in f.win.residual] if f.win.residual
                 is not None else rest(ana, f.row))
        said = periodic_words(entries, periodic(ana, rests))
    lost = not_evaluated(ana, confirmations, floor)
    kept = [cf.refit_failed for cf in confirmations or [] if cf.ok
            and cf.refit_failed is not None]
    text = verdict_text(f, said) + failure_words(lost, kept)
    return Verdict(f.code, text, f, f.row.kind if f.code == "missing_physics" else None,
                   [cf.kind for cf in f.alternatives], f.complete, per,
                   [x.kind for x in lost])

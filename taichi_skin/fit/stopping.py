"""The fit's own stop rules at an accepted iterate: a rival out of reach, a settled forecast.

Both raise inside the optimiser (from `Problem.jac`), carrying the iterate where the fit
stops; `fit` catches them and reports the status (`STATUS_OUT_OF_REACH`, `STATUS_SETTLED`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .options import RIVAL_FACTOR


class OutOfReach(Exception):
    """A fit that cannot come near its rival's chi2 (`FitOptions.rival_chi2`).

    Attributes
    ----------
    x : numpy.ndarray
        The accepted iterate (ln(p / p_start)) where the fit stops.
    """

    def __init__(self, x, message):
        super().__init__(message)
        self.x = x


class Settled(OutOfReach):
    """A fit whose own Gauss-Newton forecast has nothing left to gain
    (`FitOptions.settle_gain`)."""


def gauss_newton_optimum(J, r) -> float:
    """The chi2 a Gauss-Newton step from here forecasts, min_d |r + J d|^2 (bounds ignored).

    Parameters
    ----------
    J : numpy.ndarray of shape (N, n)
        The weighted Jacobian of the residual.
    r : numpy.ndarray of shape (N,)
        The weighted residual.

    Returns
    -------
    float
        The minimum of the linearised chi2.
    """
    d = np.linalg.lstsq(J, -r, rcond=None)[0]
    return float(np.sum((r + J @ d) ** 2))


def check_reach(ev, chi2_history: Sequence[float], rival_chi2: float | None,
                evaluations_left: int) -> None:
    """Stop a fit that cannot come within `RIVAL_FACTOR` of a rival's chi2.

    At an accepted iterate, both of these must stay above RIVAL_FACTOR x rival_chi2: the
    Gauss-Newton optimum there (the minimum of the linearised residual |r + J d|, a fit's own
    forecast of where it ends), and what the remaining evaluations would reach if each gained
    as much as the last step did. Early iterates with large gains run on.

    Parameters
    ----------
    ev : Evaluation
        The accepted iterate (its x, index, residual r, Jacobian J and chi2).
    chi2_history : sequence of float
        The chi2 of every accepted iterate so far, this one last.
    rival_chi2 : float, optional
        The rival's chi2; None: no rule.
    evaluations_left : int
        The model evaluations the fit may still spend.

    Raises
    ------
    OutOfReach
        Where the fit stops, with a message giving the three figures.
    """
    if rival_chi2 is None or len(chi2_history) < 2:
        return
    target = RIVAL_FACTOR * rival_chi2
    chi2 = ev.chi2
    gn = gauss_newton_optimum(ev.J, ev.r)
    gain = max(chi2_history[-2] - chi2, 0.0)
    left = max(evaluations_left, 0)
    if gn > target and chi2 - left * gain > target:
        raise OutOfReach(ev.x.copy(), (
            f"stopped at evaluation {ev.index + 1}: out of reach of the rival's chi2 "
            f"{rival_chi2:.6g} (x {RIVAL_FACTOR:g}): chi2 {chi2:.6g}, Gauss-Newton "
            f"optimum {gn:.6g}, last step's gain {gain:.3g} x {left} evaluations left"))


def check_settled(ev, n_accepted: int, n_free: int, settle_gain: float | None) -> None:
    """Stop a fit whose Gauss-Newton forecast gains less than settle_gain x the reduced chi2.

    Applies from the second accepted iterate on (a cheap Jacobian's secant correction needs a
    step): what is left is below the data's resolution (the optimiser's own ftol tests the
    gain already made, one evaluation later).

    Parameters
    ----------
    ev : Evaluation
        The accepted iterate.
    n_accepted : int
        Accepted iterates so far, this one included.
    n_free : int
        The number of free parameters.
    settle_gain : float, optional
        The threshold; None: no rule.

    Raises
    ------
    Settled
        Where the fit stops.
    """
    if settle_gain is None or n_accepted < 2:
        return
    dof = max(ev.r.size - n_free, 1)
    gain = ev.chi2 - gauss_newton_optimum(ev.J, ev.r)
    if gain < settle_gain * ev.chi2 / dof:
        raise Settled(ev.x.copy(), (
            f"settled at evaluation {ev.index + 1}: the Gauss-Newton forecast gains "
            f"{gain:.3g} in chi2, below {settle_gain:g} x the reduced chi2 "
            f"{ev.chi2 / dof:.4g}: within {math.sqrt(settle_gain):.2g} standard "
            "errors of its optimum"))


@dataclass(frozen=True)
class StopRules:
    """The fit's stop rules, applied by `Problem.jac` at each new accepted iterate.

    Parameters
    ----------
    rival_chi2 : float, optional
        See `check_reach`.
    settle_gain : float, optional
        See `check_settled`.
    max_iter : int
        The fit's budget of model evaluations.
    """
    rival_chi2: float | None
    settle_gain: float | None
    max_iter: int

    def __call__(self, prob, ev) -> None:
        """Raise OutOfReach or Settled where `prob` stops at its accepted iterate `ev`."""
        check_reach(ev, [it.chi2 for it in prob.iterations], self.rival_chi2,
                    (self.max_iter or 0) - len(prob.evaluations))
        check_settled(ev, len(prob.iterations), len(prob.params), self.settle_gain)

"""What a fit's end point says about the parameters: covariance, correlation, bound flags,
identifiability warnings."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .options import COND_WARN, CORR_WARN
from .params import FreeParam

AT_BOUND_TOL = 1e-6                # |x - bound| in ln p below which a parameter is at its bound


@dataclass
class Uncertainty:
    """The linearised uncertainty at the end point of a fit.

    Attributes
    ----------
    covariance_log : numpy.ndarray of shape (n, n)
        Covariance of ln p: (J^T W J)^-1 chi2 / dof.
    correlation : numpy.ndarray of shape (n, n)
        Its correlation matrix (0 where a variance is 0).
    condition_number : float
        Of J^T W J (in ln p, so unit-free).
    chi2 : float
        r . r.
    dof : int
        N - n (at least 1).
    """
    covariance_log: np.ndarray
    correlation: np.ndarray
    condition_number: float
    chi2: float
    dof: int


def uncertainty(J, r, n_free: int) -> Uncertainty:
    """Covariance of ln p from (J^T W J)^-1 scaled by the reduced chi-square.

    Parameters
    ----------
    J : numpy.ndarray of shape (N, n)
        The weighted Jacobian (W is in J).
    r : numpy.ndarray of shape (N,)
        The weighted residual.
    n_free : int
        n.

    Returns
    -------
    Uncertainty
    """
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
    return Uncertainty(cov, corr, cond, chi2, dof)


def at_bounds(params: list[FreeParam], p_start, x, xlo, xhi) -> dict[str, str]:
    """Which parameters ended at a bound.

    Parameters
    ----------
    params : list of FreeParam
        The free parameters.
    p_start : array of shape (n,)
        Their start values (the sign orients the bounds in x).
    x, xlo, xhi : array of shape (n,)
        The end point and the bounds in x = ln(p / p_start).

    Returns
    -------
    dict
        {name: "" | "lower" | "upper"} (in p, not in x).
    """
    out = {}
    for j, p in enumerate(params):
        low, high = ("lower", "upper") if p_start[j] > 0 else ("upper", "lower")
        out[p.name] = (low if x[j] <= xlo[j] + AT_BOUND_TOL else
                       high if x[j] >= xhi[j] - AT_BOUND_TOL else "")
    return out


def assess(params: list[FreeParam], bounds: tuple[list, list], unc: Uncertainty, J,
           at_bound: dict[str, str], stop: tuple[int, str]) -> list[str]:
    """The identifiability warnings of a fit's end point.

    Parameters
    ----------
    params : list of FreeParam
        The free parameters.
    bounds : tuple of list
        (lower, upper) bounds, in the order of params.
    unc : Uncertainty
        The end point's uncertainty.
    J : numpy.ndarray of shape (N, n)
        The weighted Jacobian there.
    at_bound : dict
        `at_bounds`.
    stop : tuple of (int, str)
        The optimiser's status and message (status <= 0: not converged).

    Returns
    -------
    list of str
        Correlations above CORR_WARN, a condition number above COND_WARN, parameters that do
        not change the model, parameters at a bound, an optimiser that did not converge.
    """
    lo, hi = bounds
    status, message = stop
    corr, cond = unc.correlation, unc.condition_number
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

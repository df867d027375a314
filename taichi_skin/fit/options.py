"""The fit's constants, its error, and `FitOptions`: the solver and optimiser settings of a fit."""
from __future__ import annotations

from dataclasses import dataclass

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
# FitOptions.rival_chi2: a fit stops once it cannot come within this factor of a rival's chi2
# (an RMSE ratio of sqrt 2: beyond the diagnosis's 1.2 for rivals it cannot separate)
RIVAL_FACTOR = 2.0
STATUS_OUT_OF_REACH = -2           # FitResult.status of a fit stopped that way
# a fit has settled when the Gauss-Newton step from an accepted iterate forecasts a chi2 gain
# below this x the reduced chi2: the iterate lies within sqrt(0.1) = 0.32 standard errors
# (Mahalanobis) of the forecast optimum, far inside any decision taken on chi2
SETTLE_GAIN = 0.1
STATUS_SETTLED = 5                 # FitResult.status of a fit stopped that way


class FitError(ValueError):
    """A fit that cannot be set up (unknown parameter, model failing at the start, ...)."""


@dataclass(frozen=True)
class FitOptions:
    """How a fit runs: its lattice, solver tolerance, optimiser tolerances and stop rules.

    The defaults: the scene's lattice, 20 evaluations, `FIT_TOLERANCE`, `FD_STEP`,
    ftol = xtol = 1e-4, gtol = 1e-8, `SETTLE_GAIN`, no lattice check, no cheaper Jacobian,
    no rival, no log line per evaluation. `dataclasses.replace(options, max_iter=6)` derives
    a variant.

    Parameters
    ----------
    lattice : str, optional
        Lattice preset of the fit's runs; default the scene's own.
    max_iter : int
        The most model evaluations (one ensemble solve per protocol each).
    tolerance : float, optional
        DR tolerance of the fit's solves (at least this tight; `FIT_TOLERANCE`). None keeps
        the scene's.
    step : float
        Forward-difference step in ln p (`FD_STEP`).
    ftol, xtol, gtol : float
        The optimiser's tolerances (`scipy.optimize.least_squares`, method "trf").
    check_lattice : str, optional
        A finer preset on which the fitted set is rerun once (`lattice_check`); None: no
        check.
    jacobian_lattice : str, optional
        A cheaper preset for the Jacobian: the residual stays on the fit lattice (one single
        run per evaluation there), an ensemble on the cheap lattice at accepted iterates
        only, its sensitivities scaled and secant-corrected by the fit lattice's residuals.
    rival_chi2 : float, optional
        The chi2 (same data and weights) of a rival model: the fit stops, status
        `STATUS_OUT_OF_REACH`, once it cannot come within `RIVAL_FACTOR` of it.
    settle_gain : float, optional
        Stop, status `STATUS_SETTLED`, at an accepted iterate whose Gauss-Newton forecast
        gains less than this x the reduced chi2 (None: the optimiser's own tolerances only).
    quiet : bool
        No log line per model evaluation.
    """
    lattice: str | None = None
    max_iter: int = 20
    tolerance: float | None = FIT_TOLERANCE
    step: float = FD_STEP
    ftol: float = 1e-4
    xtol: float = 1e-4
    gtol: float = 1e-8
    check_lattice: str | None = None
    jacobian_lattice: str | None = None
    rival_chi2: float | None = None
    settle_gain: float | None = SETTLE_GAIN
    quiet: bool = True

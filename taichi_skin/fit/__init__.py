"""Fit model parameters to measured creep curves: weighted least squares (docs/fitting.md).

    fit(scene, measurements, ["HY.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"],
        options=FitOptions(lattice="axi_converged"))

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

Modules: `options` (FitOptions, constants, FitError), `params` (names onto scene keys,
bounds), `problem` (the residual and Jacobian, cached evaluations), `stopping` (the rival and
settle rules), `uncertainty` (covariance, warnings), `result` (FitResult and its parts),
`predict` (one set on measurements, the lattice check), `core` (fit), `report` (write_fit),
`sets` (the paper's trial sets: evaluate_sets, format_sets).
"""
from ..paper import paper_relative_errors, paper_sets
from .core import fit
from .options import (COND_WARN, CORR_WARN, DEFAULT_BOUND_FACTOR, FD_STEP, FIT_TOLERANCE,
                      RIVAL_FACTOR, SETTLE_GAIN, STATUS_OUT_OF_REACH, STATUS_SETTLED, FitError,
                      FitOptions)
from .params import (FreeParam, effect_default_bounds, member_sets, overrides_of,
                     resolve_bounds, resolve_free, set_overrides, unit_of)
from .predict import lattice_check, measurement_fit, predict, predict_fits
from .problem import (Evaluation, EvaluationRecord, Iteration, Problem, SecantCorrection,
                      lattice_scale, solve_curves)
from .report import fit_markdown, fit_summary, write_fit
from .result import CheckRow, FitResult, LatticeCheck, MeasurementFit
from .sets import SetRow, evaluate_sets, format_sets
from .stopping import (OutOfReach, Settled, StopRules, check_reach, check_settled,
                       gauss_newton_optimum)
from .uncertainty import Uncertainty, assess, at_bounds, uncertainty

__all__ = [
    "COND_WARN", "CORR_WARN", "DEFAULT_BOUND_FACTOR", "FD_STEP", "FIT_TOLERANCE", "RIVAL_FACTOR",
    "SETTLE_GAIN", "STATUS_OUT_OF_REACH", "STATUS_SETTLED", "CheckRow", "Evaluation",
    "EvaluationRecord", "FitError", "FitOptions", "FitResult", "FreeParam", "Iteration",
    "LatticeCheck", "MeasurementFit", "OutOfReach", "Problem", "SecantCorrection", "SetRow",
    "Settled", "StopRules", "Uncertainty", "assess", "at_bounds", "check_reach", "check_settled",
    "effect_default_bounds", "evaluate_sets", "fit", "fit_markdown", "fit_summary",
    "format_sets", "gauss_newton_optimum", "lattice_check", "lattice_scale", "measurement_fit",
    "member_sets", "overrides_of", "paper_relative_errors", "paper_sets", "predict",
    "predict_fits", "resolve_bounds", "resolve_free", "set_overrides", "solve_curves",
    "uncertainty", "unit_of", "write_fit",
]

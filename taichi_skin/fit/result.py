"""The typed results of a fit: per measurement, the lattice check, and `FitResult`."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..measurements import Protocol
from ..scene import Scene, Schedule
from .params import FreeParam
from .problem import EvaluationRecord, Iteration


@dataclass
class MeasurementFit:
    """The model with one parameter set on one measurement (fitted or held out).

    Attributes
    ----------
    name, path : str
        The measurement's.
    scene : Scene
        The scene with the parameter set, on the measurement's protocol.
    protocol : Protocol or Schedule
        The measurement's protocol (the scene's schedule where it has none).
    t, data, model, sigma : numpy.ndarray
        Times (s), measured and model deflection (m), sigma (m).
    weight_source : str
        Where sigma came from ("sigma_mm column", an estimate, ...).
    metrics : dict
        `compare.metrics` (rmse, noise, e_rel, n_points, ...).
    structure : dict
        `compare.structure_test` (verdict, ...).
    spikes : dict, optional
        The spikes left out of the measurement (`Measurement.spikes`).
    outdir : str
        The folder `write_fit` wrote it to ("" before).
    """
    name: str
    path: str
    scene: Scene
    protocol: Protocol | Schedule
    t: np.ndarray
    data: np.ndarray
    model: np.ndarray
    sigma: np.ndarray
    weight_source: str
    metrics: dict
    structure: dict
    spikes: dict | None = None
    outdir: str = ""


@dataclass
class CheckRow:
    """One measurement of the lattice check: RMSE on both lattices, the curve's shift (m)."""
    name: str
    rmse_m: float
    rmse_fit_lattice_m: float
    model_shift_rms_m: float
    max_deflection_change: float
    noise_m: float


@dataclass
class LatticeCheck:
    """The fitted set rerun on a finer lattice (`lattice_check`)."""
    lattice: str
    rows: list[CheckRow]
    warnings: list[str]
    wall_s: float


@dataclass
class FitResult:
    """Everything a fit found; `write_fit` turns it into files (docs/fitting.md)."""
    scene: Scene                       # fitted parameters applied, first measurement's protocol
    params: list[FreeParam]
    values: dict[str, float]
    std_error: dict[str, float]
    start: dict[str, float]
    bounds: dict[str, tuple[float, float]]
    at_bound: dict[str, str]           # "" | "lower" | "upper"
    covariance_log: np.ndarray         # of ln p
    correlation: np.ndarray
    condition_number: float
    chi2: float
    dof: int
    reduced_chi2: float
    rmse: float                        # all points, m
    warnings: list[str]
    iterations: list[Iteration]        # one per accepted iterate
    evaluations: list[EvaluationRecord]    # every model evaluation (trial points included)
    per_measurement: list[MeasurementFit]
    verdict: str
    holdout: list[MeasurementFit]
    n_evaluations: int                 # ensemble evaluations (one solve per protocol each)
    n_solves: int                      # ensemble solves (evaluations x protocols)
    n_member_runs: int                 # parameter sets run in all (solves x members)
    wall_s: float
    status: int                        # scipy's; STATUS_OUT_OF_REACH, STATUS_SETTLED: ours
    message: str
    overrides: dict[str, float]        # fitted values as scene override keys
    fit_overrides: dict = field(default_factory=dict)  # lattice / tolerance used by the fit
    check: LatticeCheck | None = None  # the fitted set rerun on a finer lattice
    chi2_forecast: float = math.nan    # Gauss-Newton optimum at the end point (what is left)

    @property
    def holdout_rmse(self) -> float | None:
        """RMSE (m) of the first held-out measurement; None without holdout."""
        return self.holdout[0].metrics["rmse"] if self.holdout else None

    def table(self) -> str:
        """One line per parameter: value +- standard error, relative error, start, bound flag."""
        w = max(len(p.name) for p in self.params)
        lines = []
        for p in self.params:
            v, se = self.values[p.name], self.std_error[p.name]
            flag = f"  AT {self.at_bound[p.name].upper()} BOUND" if self.at_bound[p.name] else ""
            lines.append(f"{p.name:<{w}}  {v:.6g} +- {se:.3g} {p.unit}  ({se / v:.2%})  "
                         f"start {self.start[p.name]:.6g}{flag}")
        return "\n".join(lines)

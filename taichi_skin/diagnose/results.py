"""The diagnosis's error and the typed results its stages share: the record of a failed
solve, the ranking entries, the analysis and the confirmations."""
from __future__ import annotations

import math
from dataclasses import dataclass, field


class DiagnoseError(ValueError):
    """A diagnosis that cannot be set up (no candidates, model failing, ...)."""


@dataclass
class FailedSolve:
    """A solve of the diagnosis that failed: its stage, what it evaluated, where and why."""
    stage: str                 # "fingerprint", "linear confirmation", "refit" or "floor"
    kind: str                  # the candidate effect (a Jacobian member, a floor check)
    values: dict[str, float]   # the parameter values of the failed solve ({} for the floor)
    message: str               # the solver's one-line message (or fit's)

    def words(self) -> str:
        """One line: what failed, at which values, and why."""
        at = ", ".join(f"{k} = {v:.4g}" for k, v in self.values.items())
        return f"{self.kind} ({self.stage}{' at ' + at if at else ''}: {self.message})"


@dataclass(eq=False)
class RankEntry:
    """One candidate's line of the ranking (`screening.analyse`): its best fingerprint column
    (or pair, or the columns interpolated as a one-parameter family) fitted to the residual
    with the free parameters' directions projected out, and what that fit predicts. A
    candidate that could not be ranked has only kind, description, artefact, rank, status
    and zero fractions."""
    kind: str
    description: str = ""
    artefact: bool = False             # a measurement artefact rather than skin physics
    base_choice: bool = False          # the base model's own choice (its elastic law)
    explained: float = 0.0             # EF: the fraction of the projected residual
    explained_excess: float = 0.0      # the fraction of its part above the noise
    status: str = "ok"                 # else why it was not ranked
    rank: int = 0                      # 1 = the first by explained fraction
    fit: str = "columns"               # "columns" or "interpolated in <parameter>"
    linear_in_range: bool = True       # its estimate within bounds, free steps <= x2
    columns: list = field(default_factory=list)        # labels of the chosen columns
    coef: list = field(default_factory=list)           # their coefficients
    k: int = 0                                         # how many
    tied: list = field(default_factory=list)           # amplitude groups a column ties
    interchangeable: list = field(default_factory=list)   # groups the data see alike
    delta_bic_lin: float = math.nan    # linearised Delta BIC against the base refit
    rmse_pred_m: float = math.nan      # predicted RMSE with the effect added
    estimate: dict = field(default_factory=dict)       # the effect's parameters (linear)
    estimate_se: dict = field(default_factory=dict)    # their standard errors
    singles: list = field(default_factory=list)        # each single column's fit:
    #                                                     {column, explained, coef}
    dtheta_ln: list = field(default_factory=list)      # the free parameters' step with it
    nonlinearity: list = field(default_factory=list)   # {levels, eta} between levels
    level_of_estimate: float = 0.0     # the estimate's size in units of typical
    explained_curve_m: list | None = None              # per measurement: what it explains
    trials: list = field(default_factory=list)         # {estimate, dtheta_ln} along its
    #                                                     nonlinear parameter

    @property
    def ok(self) -> bool:
        """The candidate was ranked."""
        return self.status == "ok"

    def summary(self) -> dict:
        """The entry without its curves (diagnose.json); an unranked one with its status."""
        if not self.ok:
            return {"explained": self.explained, "explained_excess": self.explained_excess,
                    "status": self.status, "kind": self.kind,
                    "description": self.description, "artefact": self.artefact,
                    "rank": self.rank}
        return {k: getattr(self, k) for k in self.__dataclass_fields__
                if k != "explained_curve_m"}


@dataclass
class Analysis:
    """The data against the fingerprints (`screening.analyse`): the residual of the fitted
    base, after the linearised refit of the free parameters, its structure, and the
    candidates ranked (per-measurement lists are in measurement order)."""
    n_points: int = 0
    noise_m: float = 0.0               # RMS of the points' noise
    chi2_actual: float = 0.0           # of the model as given
    chi2_lin: float = 0.0              # after the linearised refit of the free parameters
    chi2_excess: float = 0.0           # chi2_lin - (N - n_free)
    rmse_actual_m: float = 0.0
    rmse_lin_m: float = 0.0
    systematic: bool = False           # a measurement fails the structure test
    ranking: list = field(default_factory=list)         # RankEntry, best first
    per_measurement: list = field(default_factory=list)  # {name, structure, metrics}
    correlated_noise: dict = field(default_factory=dict)  # screening.correlated_noise
    failed: list = field(default_factory=list)          # FailedSolve of the fingerprints
    dtheta_ln: list = field(default_factory=list)       # the linearised refit's step
    residual_lin: list = field(default_factory=list)    # per measurement (m)
    residual_actual: list = field(default_factory=list)
    top: list = field(default_factory=list)             # the first kinds
    free: list = field(default_factory=list)
    sigma: list = field(default_factory=list)           # per measurement: per point (m)
    data_m: list = field(default_factory=list)
    time_s: list = field(default_factory=list)

    @property
    def ranked(self) -> list:
        """The entries that were ranked, best first."""
        return [r for r in self.ranking if r.ok]


@dataclass(eq=False)
class Confirmation:
    """One candidate's confirmation (`confirm.confirm`): the model with it added against the
    base. A field that does not apply to the entry's mode or outcome is None (and left out of
    `summary`): mode "linear" has the point tried and its overrides, mode "fit" the fit and
    how its starts went. A candidate whose solves failed has a status other than "ok" and
    `failed`."""
    kind: str
    mode: str                          # "fit" (fit.fit refits) or "linear" (one solve)
    status: str = "ok"                 # else why it has no figures
    free_added: list = field(default_factory=list)   # the effect's parameters the data set
    fit_free: list | None = None       # of those, the ones refitted
    values: dict = field(default_factory=dict)       # their confirmed values
    std_error: dict = field(default_factory=dict)
    units: dict = field(default_factory=dict)
    base_chi2: float = math.nan
    base_rmse_m: float = math.nan
    rmse_m: float = math.nan           # with the effect
    chi2: float | None = None
    k: int | None = None               # free parameters of the extended model
    delta_aic: float | None = None     # against the base
    delta_bic: float | None = None
    residual: list | None = None       # per measurement: data - model with it (m)
    failed: FailedSolve | None = None  # the solve that left it without figures
    refit_failed: FailedSolve | None = None   # mode auto: its refit failed, linear kept
    rmse_pred_m: float | None = None   # linear: the ranking's prediction
    points_tried: int | None = None    # linear: points evaluated (estimate, trials, path)
    point: dict | None = None          # linear: the best point {estimate, dtheta_ln}
    scene_overrides: dict | None = None   # linear: the overrides of that member
    model: list | None = None          # linear: its curves per measurement (m)
    start: dict | None = None          # fit: the effect's start values
    tied: list | None = None           # fit: parameter groups refitted as one value
    untied: bool | None = None         # fit: every parameter on its own
    free: list | None = None           # fit: the free names of the refit
    fit: object = None                 # fit: the fit.FitResult
    n_evaluations: int | None = None   # fit: model evaluations of its refits
    warnings: list | None = None
    free_values: dict | None = None    # fit: every fitted value
    out_of_reach: bool | None = None   # fit: stopped, out of reach of the best refit
    no_gain: bool | None = None        # fit: both refits ended above the base
    refit_rmse_m: float | None = None  # no_gain: where the refits ended
    profiled: dict | None = None       # started from a profile: {scale, lead, rmse_m}
    tied_refit_rmse_m: float | None = None   # untied: the tied refit's RMSE
    resumed: bool | None = None        # run on once from its evaluation limit
    unsettled: bool | None = None      # still at its limit, within reach of the best

    @property
    def ok(self) -> bool:
        """The confirmation ran."""
        return self.status == "ok"

    def summary(self) -> dict:
        """The entry without its curves and fit, the fields that apply (diagnose.json)."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__
                if k not in ("residual", "fit", "scene_overrides")
                and getattr(self, k) is not None}

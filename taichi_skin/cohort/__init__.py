"""Cohort studies: many subjects, sites and protocols compared, fitted and diagnosed on a
Dask engine (docs/cohort.md).

    from taichi_skin.cohort import CohortOptions, run_cohort
    res = run_cohort("scenes/cohort/example.toml", CohortOptions(workers=2))

manifest (the rows) -> rows (content key, job, atomic folder; adapter: the calls of compare,
fit and diagnose) -> engine (Dask) -> runner; table (cohort.csv), stats and report (cohort.md).
"""
from __future__ import annotations

from .engine import EngineOptions
from .manifest import (DiagnoseSettings, FitSettings, Manifest, ManifestError, RowSpec,
                       read_manifest)
from .results import CurveFit, Diagnosis, Estimate, RowRecord, RowSummary
from .runner import CohortOptions, CohortResult, run_cohort

__all__ = ["CohortOptions", "CohortResult", "CurveFit", "Diagnosis", "DiagnoseSettings",
           "EngineOptions", "Estimate", "FitSettings", "Manifest", "ManifestError", "RowRecord",
           "RowSpec", "RowSummary", "read_manifest", "run_cohort"]

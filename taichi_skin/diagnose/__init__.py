"""Which physics is missing? Rank candidate effects by how much of a fitted model's residual
they explain, confirm the best by refitting, and say it in words (docs/physics.md section 8;
docs/effects.md).

    diagnose(scene_fitted, measurements, free=["HY.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"])

The stages, one module each, in the order they run:

- `candidates`: the candidate effects and their fingerprint columns (no solves);
- `fingerprints`: one ensemble solve per protocol of the fitted base, its free-parameter
  Jacobian and every column;
- `screening`: the residual's structure test and the candidates ranked by the fraction of it
  they explain with the free parameters' directions projected out (`families`: a column's
  linear estimate and its one-parameter family fit);
- `floor`: the numerical error floor (halved steps, tighter solver, finer lattice);
- `confirm` and `refit`: the top candidates added and refitted with fit.fit, or evaluated at
  their linear estimates in one solve;
- `rules`: every decision and its threshold, the verdict code and the facts it rests on;
  `words`: the sentences rendered from those facts; `verdict`: the two together;
- `report`: report.md, its figures and diagnose.json; `pipeline`: `diagnose`; `loop`:
  `diagnose_loop` (two effects hidden at once are found in two rounds).

`fingerprints` (the solves) and `analyse` (linear algebra only) are separate so that several
data sets on one model reuse one ensemble solve.
"""
from __future__ import annotations

from .candidates import (LEVELS, SCAN_LEVEL, Candidate, Column, build_candidates,
                         candidates_for_geometry)
from .confirm import confirm, confirm_linear
from .fingerprints import Fingerprints, fingerprints
from .floor import Floor, FloorShare, FloorVariant, error_floor, floor_share
from .loop import diagnose_loop
from .options import DiagnoseOptions
from .pipeline import DiagnoseResult, diagnose
from .report import PARTIAL_CODES, write_report
from .results import Analysis, Confirmation, DiagnoseError, FailedSolve, RankEntry
from .rules import (BIC_DECISIVE, BIC_MIN, CLOSE_FACTOR, EF_MIN, FLOOR_FACTOR, NOISE_REACHED,
                    VerdictFacts)
from .screening import analyse, correlated_noise
from .verdict import Verdict, failures, not_evaluated, verdict

__all__ = ["BIC_DECISIVE", "BIC_MIN", "CLOSE_FACTOR", "EF_MIN", "FLOOR_FACTOR", "LEVELS",
           "NOISE_REACHED", "PARTIAL_CODES", "SCAN_LEVEL", "Analysis", "Candidate", "Column",
           "Confirmation", "DiagnoseError", "DiagnoseOptions", "DiagnoseResult", "FailedSolve",
           "Fingerprints", "Floor", "FloorShare", "FloorVariant", "RankEntry", "Verdict",
           "VerdictFacts", "analyse", "build_candidates", "candidates_for_geometry", "confirm",
           "confirm_linear", "correlated_noise", "diagnose", "diagnose_loop", "error_floor",
           "failures", "fingerprints", "floor_share", "not_evaluated", "verdict",
           "write_report"]

"""The diagnosis's error and the record of a failed solve, shared by every stage."""
from __future__ import annotations

from dataclasses import dataclass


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

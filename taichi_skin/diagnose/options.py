"""The diagnosis's options, and its stage lines on the log."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

log = logging.getLogger("taichi_skin.diagnose")

CONFIRM_MODES = ("fit", "linear", "auto", "none")


@dataclass(frozen=True)
class DiagnoseOptions:
    """How a diagnosis runs.

    Parameters
    ----------
    candidates : list of str, optional
        Effect kinds to test (default every built-in one; a user effect as "file.py:Class").
    top : int
        Candidates confirmed (at least 3 where there are 3).
    confirm_mode : {"fit", "linear", "auto", "none"}
        Refits with fit.fit, one solve at the linear estimates, linear then refits where the
        linear answer is not decisive, or no confirmation.
    floor : bool or tuple of str
        The numerical error floor: True (steps, solver, lattice), False, or those names.
    lattice : str, optional
        Preset for the solves (default the scene's).
    max_iter : int
        Model evaluations per refit.
    quiet : bool
        No stage lines (log records of taichi_skin.diagnose).
    jacobian_lattice : str, optional
        The fingerprints (free-parameter Jacobian, effect columns) and the refits' Jacobian
        from this cheaper preset; the residual and every refitted curve stay on `lattice`.
    """
    candidates: tuple | list | None = None
    top: int = 3
    confirm_mode: str = "fit"
    floor: bool | tuple = True
    lattice: str | None = None
    max_iter: int = 12
    quiet: bool = True
    jacobian_lattice: str | None = None


def say(quiet: bool, msg: str) -> None:
    """A stage line on the log for a long diagnosis (the solves print their own progress).

    Parameters
    ----------
    quiet : bool
        Say nothing.
    msg : str
        The line.

    Returns
    -------
    None
    """
    if not quiet:
        log.info("[%s] %s", time.strftime("%H:%M:%S"), msg)

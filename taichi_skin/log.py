"""The package's messages: one `logging` logger per module under "taichi_skin".

Stage lines of long runs (a fit's evaluations, the diagnosis's stages) are INFO, solver
traces (TAICHI_SKIN_DEBUG) DEBUG. The command line calls `configure` (`--verbose`: DEBUG,
`--quiet`: warnings only, also Taichi's start-up banner); from Python, configure logging as
usual, e.g. `logging.basicConfig(level="INFO")`, or call `taichi_skin.log.configure()`.
The progress bar of a run is not a log message: `quiet=True` turns it off.
"""
from __future__ import annotations

import logging
import os
import sys

ROOT = "taichi_skin"


class _Stderr(logging.Handler):
    """Writes to whatever sys.stderr is at the time (a test's capture, a redirected stream)."""

    def emit(self, record):
        try:
            sys.stderr.write(self.format(record) + "\n")
            sys.stderr.flush()
        except Exception:           # a closed stream must not end the run
            self.handleError(record)


def quiet() -> bool:
    """Whether `configure(quiet=True)` holds (Taichi's start-up line is then left out)."""
    logger = logging.getLogger(ROOT)
    return any(isinstance(h, _Stderr) for h in logger.handlers) and logger.level > logging.INFO


def configure(verbose: bool = False, quiet: bool = False) -> logging.Logger:
    """Send the package's messages to stderr, one line each: DEBUG with verbose, WARNING and
    above with quiet (and Taichi's banner and start-up line silenced), else INFO.

    Parameters
    ----------
    verbose : bool
        Show DEBUG messages.
    quiet : bool
        Show WARNING and above only.

    Returns
    -------
    logging.Logger
        The package's root logger.
    """
    logger = logging.getLogger(ROOT)
    logger.setLevel(logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO)
    if not any(isinstance(h, _Stderr) for h in logger.handlers):
        h = _Stderr()
        h.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(h)
    logger.propagate = False
    if quiet:                       # read by taichi when it is imported
        os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
    return logger


logging.getLogger(ROOT).addHandler(logging.NullHandler())

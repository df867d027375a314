"""The cohort's distributed engine: Dask.

By default an embedded `LocalCluster` on this machine: one worker process per core (or
`workers`), one thread each, every worker started with one Taichi CPU thread and one BLAS
thread. With `scheduler="tcp://host:port"` the same rows go to an existing Dask cluster
(started by hand, dask-jobqueue or Kubernetes; docs/cohort.md). Each worker initialises
Taichi once (`worker_setup`, the first row it runs) and keeps its compiled Simulations
(`taichi_skin.forward`'s cache) for the rows that follow on the same lattice.

A worker that dies while it runs a row (killed, out of memory, its node lost) is replaced
by Dask and the row is run again on another worker, up to Dask's
`distributed.scheduler.allowed-failures` (3); beyond that the row fails with Dask's
one-line message and the other rows go on.
"""
from __future__ import annotations

import contextlib
import logging
import os
import uuid
from dataclasses import dataclass
from pathlib import Path

from .rows import RowJob, RowOutcome, failed_record, one_line, run_job

# the environment of the embedded cluster's worker processes, set before they start: one
# thread each for Taichi (solver.runtime), OpenMP and the BLAS libraries
WORKER_ENV = {"TAICHI_SKIN_THREADS": "1", "OMP_NUM_THREADS": "1",
              "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "ENABLE_TAICHI_HEADER_PRINT": "0"}


@dataclass(frozen=True)
class EngineOptions:
    """Where the rows run: an embedded LocalCluster of `workers` processes (None: one per
    core) or the Dask scheduler at `scheduler`; the Taichi arch and precision of the workers."""
    workers: int | None = None
    scheduler: str | None = None
    arch: str = "cpu"
    precision: str = "f64"


def worker_setup(arch: str = "cpu", precision: str = "f64"):
    """Once per worker process (later calls do nothing): Taichi on one CPU thread, numpy's
    BLAS on one thread, the package's messages at warnings only.

    Parameters
    ----------
    arch : str
        Taichi arch of the worker ("cpu", "cuda", ...).
    precision : str
        "f64" or "f32".

    Returns
    -------
    None
    """
    from .. import log
    from ..solver import runtime
    if runtime.info():
        return
    os.environ["TAICHI_SKIN_THREADS"] = "1"
    log.configure(quiet=True)
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(limits=1)
    except ImportError:               # pragma: no cover
        pass
    runtime.init(arch, precision, threads=1)


def row_task(job: RowJob, arch: str, precision: str) -> RowOutcome:
    """A worker's task: set the worker up (once), then run the row.

    Parameters
    ----------
    job : RowJob
        The row to run.
    arch : str
        Taichi arch of the worker.
    precision : str
        "f64" or "f32".

    Returns
    -------
    RowOutcome
        The row's record and files.
    """
    worker_setup(arch, precision)
    return run_job(job)


@contextlib.contextmanager
def _spawn_environ(env: dict):
    """os.environ with `env` (and this package on PYTHONPATH) while the workers spawn, so that
    they start with it and import this very package."""
    pkg_root = str(Path(__file__).resolve().parents[2])
    path = os.environ.get("PYTHONPATH", "")
    full = {**env, "PYTHONPATH": os.pathsep.join([pkg_root] + ([path] if path else []))}
    saved = {k: os.environ.get(k) for k in full}
    os.environ.update(full)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class Engine:
    """A Dask client (and its embedded cluster) for the rows of a cohort; a context manager.

    Parameters
    ----------
    options : EngineOptions
    """

    def __init__(self, options: EngineOptions):
        self.options = options
        self.cluster = None
        self.client = None

    def __enter__(self) -> "Engine":
        from distributed import Client, LocalCluster
        o = self.options
        if o.scheduler:
            self.client = Client(o.scheduler)
            return self
        n = o.workers or os.cpu_count() or 1
        with _spawn_environ(WORKER_ENV):
            self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                        dashboard_address=None, silence_logs=logging.ERROR,
                                        env=dict(WORKER_ENV))
        self.client = Client(self.cluster)
        return self

    def __exit__(self, *exc):
        with contextlib.suppress(Exception):
            if self.client is not None:
                self.client.close()
        with contextlib.suppress(Exception):
            if self.cluster is not None:
                self.cluster.close()
        self.client = self.cluster = None
        return False

    @property
    def n_workers(self) -> int:
        """The workers the scheduler knows now."""
        return len(self.client.scheduler_info().get("workers", {})) if self.client else 0

    def results(self, jobs: list[RowJob]):
        """Submit every job; yield each RowOutcome as it ends (a row whose workers all died
        comes back failed, with Dask's message). Leaving the loop early (Ctrl-C) cancels the
        rows not finished."""
        from distributed import as_completed
        o = self.options
        futs = {self.client.submit(row_task, job, o.arch, o.precision, pure=False,
                                   key=f"row-{job.spec.row_id}-{job.key}-{uuid.uuid4().hex[:6]}"):
                job for job in jobs}
        try:
            for fut in as_completed(list(futs)):
                job = futs[fut]
                try:
                    out = fut.result()
                except Exception as exc:
                    out = RowOutcome(failed_record(job.spec, job.key,
                                                   f"worker lost: {one_line(exc)}"), {})
                yield out
        finally:
            with contextlib.suppress(Exception):
                self.client.cancel([f for f in futs if not f.done()])

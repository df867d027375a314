"""run_cohort: a manifest's rows planned (done ones skipped), run on the engine, written row
by row, then the cohort's table and report (docs/cohort.md)."""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .engine import Engine, EngineOptions
from .manifest import Manifest, read_manifest
from .results import ROW_FAILED, ROW_OK, RowRecord
from .rows import RowJob, RowOutcome, clear_partial, plan_row, read_row, write_row

ROWS = "rows"


@dataclass(frozen=True)
class CohortOptions:
    """How a cohort runs: its output folder (default outputs/cohort_<name>), the engine (an
    embedded cluster of `workers` processes, or the Dask `scheduler` address), `redo` (run
    the rows that are done too), `quiet` (no progress lines), `report` (cohort.md, figures)."""
    out: str | Path | None = None
    workers: int | None = None
    scheduler: str | None = None
    redo: bool = False
    quiet: bool = False
    report: bool = True
    arch: str = "cpu"
    precision: str = "f64"


@dataclass
class CohortResult:
    """What a cohort run did: every row's record (manifest order) and what ran this time."""
    out: Path
    records: list
    ran: list = field(default_factory=list)        # row ids run this time
    skipped: list = field(default_factory=list)    # done before, same key
    failed: list = field(default_factory=list)     # row ids whose record is failed
    wall_s: float = 0.0
    table: Path | None = None
    report: Path | None = None

    @property
    def ok(self) -> bool:
        return not self.failed


class Progress:
    """One line per row that ends: rows done / running / failed and the time left."""

    def __init__(self, total: int, done: int, failed: int, workers: int, quiet: bool):
        self.total, self.done, self.failed, self.ran = total, done, failed, 0
        self.workers, self.quiet, self.t0 = max(1, workers), quiet, time.time()

    def say(self, text: str):
        if not self.quiet:
            print(f"cohort: {text}", file=sys.stderr, flush=True)

    def row(self, rec: RowRecord):
        self.ran += 1
        self.done += rec.status == ROW_OK
        self.failed += rec.status == ROW_FAILED
        left = self.total - self.done - self.failed
        per = (time.time() - self.t0) / self.ran
        eta = "" if not left else f", about {_clock(per * left)} left"
        how = (f"ok in {rec.wall_s:.1f} s" if rec.status == ROW_OK
               else f"FAILED: {rec.message}")
        self.say(f"[{self.done + self.failed}/{self.total}] {rec.row_id} {how}; {self.done} "
                 f"done, {min(self.workers, left)} running, {self.failed} failed{eta}")


def _clock(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else \
        f"{s // 60}:{s % 60:02d}"


def _plan(manifest: Manifest, rows_dir: Path, redo: bool):
    """(jobs to run, records already known: skipped, failed before any run)."""
    jobs, skipped, failed = [], [], []
    for spec in manifest.rows:
        got = plan_row(spec, rows_dir, redo)
        if isinstance(got, RowJob):
            jobs.append(got)
        elif got.status == ROW_OK:
            skipped.append(got)
        else:
            failed.append(got)
    return jobs, skipped, failed


def _write_outputs(manifest: Manifest, out: Path, records: list, report: bool):
    from .report import write_report
    from .table import write_table
    table = write_table(out / "cohort.csv", manifest, records)
    md = write_report(out, manifest, records) if report else None
    return table, md


def run_cohort(manifest, options: CohortOptions | None = None) -> CohortResult:
    """Run a cohort: every row not done yet (a content key per row) on the Dask engine.

    Parameters
    ----------
    manifest : Manifest, or the path of a manifest (TOML or CSV)
    options : CohortOptions, optional

    Returns
    -------
    CohortResult
        Each row's record; `failed` names the rows that failed (their one-line messages are
        in the records, cohort.csv and cohort.md).

    A Ctrl-C cancels the rows still running; every rows/<id>/ folder on disk stays whole
    (rows.write_row) and a rerun goes on from there.
    """
    from ..outdir import claim_outdir, release_outdir
    o = options or CohortOptions()
    m = manifest if isinstance(manifest, Manifest) else read_manifest(manifest)
    out = Path(o.out) if o.out else Path("outputs") / f"cohort_{m.name}"
    t0 = time.time()
    lock = claim_outdir(out)
    rows_dir = out / ROWS
    try:
        clear_partial(rows_dir)
        jobs, skipped, failed = _plan(m, rows_dir, o.redo)
        for rec in failed:
            write_row(rows_dir, RowOutcome(rec, {}))
        res = CohortResult(out=out, records=[], skipped=[r.row_id for r in skipped])
        prog = Progress(len(m.rows), len(skipped), len(failed), o.workers or 1, o.quiet)
        prog.say(f"{m.name}: {len(m.rows)} rows, {len(skipped)} done before, "
                 f"{len(failed)} failed before running, {len(jobs)} to run")
        for rec in failed:
            prog.say(f"{rec.row_id} FAILED: {rec.message}")
        if jobs:
            eng = EngineOptions(workers=o.workers, scheduler=o.scheduler, arch=o.arch,
                                precision=o.precision)
            with Engine(eng) as engine:
                prog.workers = max(1, engine.n_workers)
                for outcome in engine.results(jobs):
                    write_row(rows_dir, outcome)
                    prog.row(outcome.record)
                    res.ran.append(outcome.record.row_id)
        res.records = [read_row(rows_dir, s.row_id) for s in m.rows]
        res.failed = [r.row_id for r in res.records if r is None or r.status != ROW_OK]
        res.table, res.report = _write_outputs(m, out, [r for r in res.records if r], o.report)
        res.wall_s = time.time() - t0
        prog.say(f"{len(m.rows) - len(res.failed)} rows ok, {len(res.failed)} failed; "
                 f"{res.table}" + (f", {res.report}" if res.report else "")
                 + f"; {res.wall_s:.0f} s")
        return res
    finally:
        clear_partial(rows_dir)
        release_outdir(lock)

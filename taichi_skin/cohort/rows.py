"""A cohort row from manifest line to folder: its content key, its job, its run and its
atomic folder `rows/<id>/`.

- The key is a hash of what decides the result: the scene as loaded (every value, after the
  overrides; `scene_to_toml`), the bytes of each measurement file and its sidecar, the tasks,
  the free parameters and the options, and the package's version. A row whose folder holds
  an "ok" row.json of the same key is done; any change reruns it.
- A job carries the scene and the screened measurements, read on the client: a bad file
  fails its row there, with its one-line message, before any worker is asked.
- `run_job` runs on a worker: the tasks into a private temporary folder, whose files come
  back as bytes with the typed summary. The client alone writes the row folder: into
  `rows/.partial/`, row.json last, then renamed into place, so that `rows/<id>/` is always
  a whole row (an interrupted write leaves only `.partial/`, cleared by the next run).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import tempfile
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

from .. import jsonio
from .manifest import RowSpec
from .results import ROW_FAILED, ROW_OK, RowRecord, RowSummary

ROW_FILE = "row.json"
PARTIAL = ".partial"
KEY_FORMAT = 1                     # bump when the row's outputs change meaning


@dataclass
class RowJob:
    """What a worker needs to run a row: the spec, its key, the scene and the measurements."""
    spec: RowSpec
    key: str
    scene: object                  # Scene
    measurements: list


@dataclass
class RowOutcome:
    """What a worker sends back: the record and the row's files (relative path -> bytes)."""
    record: RowRecord
    files: dict


def one_line(exc: BaseException) -> str:
    """An exception as one line: its message (or its type when it has none).

    Parameters
    ----------
    exc : BaseException
        The exception.

    Returns
    -------
    str
        Its message with whitespace collapsed, or its type's name.
    """
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    for p in (path, path.with_suffix(".toml"), Path(str(path) + ".toml")):
        if p.is_file():
            h.update(p.name.encode() + b"\0" + p.read_bytes())
    return h.hexdigest() if path.is_file() else "missing"


def row_key(spec: RowSpec, scene_text: str) -> str:
    """The content hash of a row (hex, 16 characters).

    Parameters
    ----------
    spec : RowSpec
    scene_text : str
        The scene as loaded (`scene_to_toml`), or its load error.

    Returns
    -------
    str
    """
    from ..version import __version__
    payload = {"format": KEY_FORMAT, "version": __version__, "scene": scene_text,
               "data": [(Path(p).name, _file_digest(Path(p))) for p in spec.data],
               "tasks": spec.tasks, "free": spec.free, "fit": asdict(spec.fit),
               "diagnose": asdict(spec.diagnose)}
    text = json.dumps(jsonio.clean(payload), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def failed_record(spec: RowSpec, key: str, message: str, worker: str = "",
                  wall_s: float = 0.0) -> RowRecord:
    """The record of a row that failed, with its one-line message.

    Parameters
    ----------
    spec : RowSpec
        The row.
    key : str
        Its content hash (row_key).
    message : str
        Why it failed, one line.
    worker : str
        The worker that ran it ("" when it did not run).
    wall_s : float
        Time spent on it (s).

    Returns
    -------
    RowRecord
        Status ROW_FAILED, no summary.
    """
    return RowRecord(row_id=spec.row_id, subject=spec.subject, groups=dict(spec.groups),
                     key=key, status=ROW_FAILED, message=message, tasks=spec.tasks,
                     data=tuple(Path(p).stem for p in spec.data), summary=None,
                     worker=worker, wall_s=wall_s)


def read_row(rows_dir: Path, row_id: str) -> RowRecord | None:
    """The row.json of a row folder, or None (no folder, or one from an older format).

    Parameters
    ----------
    rows_dir : Path
        The cohort's rows/ folder.
    row_id : str
        The row's id (its folder's name).

    Returns
    -------
    RowRecord or None
    """
    p = Path(rows_dir) / row_id / ROW_FILE
    if not p.is_file():
        return None
    try:
        return RowRecord.from_json(json.loads(p.read_text(encoding="utf-8")))
    except (ValueError, KeyError, TypeError):
        return None


def plan_row(spec: RowSpec, rows_dir: Path, redo: bool = False) -> RowJob | RowRecord:
    """A row's job, or its record when it needs none: done with the same key (kept as it is,
    unless `redo`) or failed already (its scene or a data file cannot be read).

    Parameters
    ----------
    spec : RowSpec
        The row.
    rows_dir : Path
        The cohort's rows/ folder, where a done row's record is looked for.
    redo : bool
        Run the row again even when it is done with the same key.

    Returns
    -------
    RowJob or RowRecord
        The job to run, or the kept or failed record.
    """
    from ..forward import as_measurements
    from ..scene import load_scene
    from ..scene_toml import scene_to_toml
    try:
        scene = load_scene(spec.scene, dict(spec.overrides))
    except (ValueError, OSError) as exc:
        return failed_record(spec, row_key(spec, f"error: {one_line(exc)}"), one_line(exc))
    key = row_key(spec, scene_to_toml(scene))
    old = read_row(rows_dir, spec.row_id)
    if not redo and old is not None and old.status == ROW_OK and old.key == key:
        return old
    try:
        ms = as_measurements([Path(p) for p in spec.data])
    except (ValueError, OSError) as exc:
        return failed_record(spec, key, one_line(exc))
    return RowJob(spec=spec, key=key, scene=scene, measurements=ms)


def _collect(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def _tasks(job: RowJob, tmp: Path) -> RowSummary:
    from . import adapter
    spec, ms, walls = job.spec, job.measurements, {}
    compare, fitted, diag = (), None, None
    if "compare" in spec.tasks:
        t0 = time.time()
        compare = adapter.compare_curves(job.scene, ms, tmp / "compare")
        walls["compare"] = time.time() - t0
    if "fit" in spec.tasks:
        t0 = time.time()
        fitted = adapter.fit_curves(job.scene, ms, spec.free, spec.fit, tmp / "fit")
        walls["fit"] = time.time() - t0
    if "diagnose" in spec.tasks:
        t0 = time.time()
        base = fitted.fitted_scene if fitted else job.scene
        diag = adapter.diagnose_curves(base, ms, spec.free, spec.diagnose, tmp / "diagnose")
        walls["diagnose"] = time.time() - t0
    return RowSummary(compare=compare, estimates=fitted.estimates if fitted else (),
                      fit=fitted.curves if fitted else (),
                      fit_verdict=fitted.verdict if fitted else "",
                      reduced_chi2=fitted.reduced_chi2 if fitted else float("nan"),
                      diagnosis=diag, wall_s=walls)


def run_job(job: RowJob) -> RowOutcome:
    """Run a row's tasks (compare, fit, diagnose) in a temporary folder; a failure (a model
    that diverges, a fit that cannot start) is the outcome's one-line message.

    Parameters
    ----------
    job : RowJob

    Returns
    -------
    RowOutcome
        The record (ok or failed) and the files the tasks wrote.
    """
    t0 = time.time()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    tmp = Path(tempfile.mkdtemp(prefix=f"taichi-skin-row-{job.spec.row_id}-"))
    try:
        summary = _tasks(job, tmp)
        files = _collect(tmp)
    except Exception as exc:          # the row fails, the cohort goes on
        return RowOutcome(failed_record(job.spec, job.key, one_line(exc), worker,
                                        time.time() - t0), {})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    spec = job.spec
    rec = RowRecord(row_id=spec.row_id, subject=spec.subject, groups=dict(spec.groups),
                    key=job.key, status=ROW_OK, message="", tasks=spec.tasks,
                    data=tuple(m.name for m in job.measurements), summary=summary,
                    worker=worker, wall_s=time.time() - t0)
    return RowOutcome(rec, files)


def write_row(rows_dir: Path, outcome: RowOutcome) -> Path:
    """Write a row folder atomically: the files and row.json (last) into rows/.partial/,
    then renamed to rows/<id>/ (a folder already there is moved aside first, then removed).

    Parameters
    ----------
    rows_dir : Path
    outcome : RowOutcome

    Returns
    -------
    Path
        rows/<id>/.
    """
    rows_dir = Path(rows_dir)
    rid = outcome.record.row_id
    tag = uuid.uuid4().hex[:8]
    part = rows_dir / PARTIAL / f"{rid}.{tag}"
    final, old = rows_dir / rid, rows_dir / PARTIAL / f"{rid}.{tag}.old"
    try:
        for rel, data in outcome.files.items():
            p = part / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
        part.mkdir(parents=True, exist_ok=True)
        jsonio.write(part / ROW_FILE, outcome.record.to_json())
        if final.exists():
            os.replace(final, old)
        os.replace(part, final)
    finally:
        shutil.rmtree(part, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)
    return final


def clear_partial(rows_dir: Path):
    """Remove what interrupted writes left in rows/.partial/.

    Parameters
    ----------
    rows_dir : Path
        The cohort's rows/ folder.

    Returns
    -------
    None
    """
    shutil.rmtree(Path(rows_dir) / PARTIAL, ignore_errors=True)

"""The output folder of a run: its files' names, claiming it (a lock naming the pid and host,
a stale one taken over), atomic writes, and the reserve that lets summary.json be written on a
full disk."""
from __future__ import annotations

import json
import os
import socket
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

TIMESERIES = "timeseries.csv"
SUMMARY = "summary.json"
FIELDS_3D = "fields_3d.xdmf"
FIELDS = "fields.xdmf"
LATTICE_NPZ = "lattice.npz"
LATTICE_VTU = "lattice.vtu"
SNAPSHOT_DIR = "snapshots"


class OutputError(OSError):
    """An output folder that cannot be written (one line naming the folder and why)."""


class OutputLocked(OutputError):
    """An output folder that another run holds (its lock names the pid and host)."""


def tmp_path(path: Path) -> Path:
    """A temporary name beside ``path`` (same file system, so os.replace is atomic); opened with
    the ordinary umask, unlike tempfile.mkstemp's 0600.

    Parameters
    ----------
    path : Path
        The file to be written.

    Returns
    -------
    Path
    """
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def atomic_write_text(path: Path, text: str) -> None:
    """Write text to path through a temporary file beside it, fsynced, then renamed.

    Parameters
    ----------
    path : Path
        The file.
    text : str
        Its content (UTF-8).
    """
    path = Path(path)
    tmp = tmp_path(path)
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_savez(path: Path, **arrays: Any) -> None:
    """np.savez_compressed to path through a temporary file beside it, then renamed.

    Parameters
    ----------
    path : Path
        The .npz file.
    **arrays
        The arrays, by name.
    """
    path = Path(path)
    tmp = tmp_path(path)
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


LOCK = ".taichi-skin.lock"
SUMMARY_RESERVE = 64 * 1024   # bytes kept for summary.json so that a full disk cannot stop it


def _file_above(outdir: Path) -> Path | None:
    """outdir itself or the first of its parents that exists as something else than a folder."""
    for p in (outdir, *outdir.parents):
        if p.exists() or p.is_symlink():
            return None if p.is_dir() else p
    return None


def claim_outdir(outdir) -> Path:
    """Create ``outdir`` and take its lock before anything runs.

    A folder that is a file, under a file, read-only or locked by a live run raises
    OutputError / OutputLocked with a one-line message; a stale lock (its pid gone on this
    host) is taken over.

    Parameters
    ----------
    outdir : str or Path
        The output folder.

    Returns
    -------
    Path
        The lock's path (for release_outdir).
    """
    outdir = Path(outdir)
    blocker = _file_above(outdir)
    if blocker is not None:
        where = "is a file" if blocker == outdir else f"is under the file {blocker}"
        raise OutputError(f"{outdir}: output folder: {where}; allowed: a folder path "
                          "(created if missing)")
    try:
        outdir.mkdir(parents=True, exist_ok=True)
        return _take_lock(outdir / LOCK)
    except OutputError:
        raise
    except OSError as e:
        raise OutputError(f"{outdir}: output folder: cannot write there ({e.strerror}); "
                          "allowed: a writable folder") from None


def _lock_text() -> str:
    return json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                       "since": time.strftime("%Y-%m-%d %H:%M:%S")}) + "\n"


def _holder(lock: Path) -> dict:
    try:
        return json.loads(lock.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _alive(pid) -> bool:
    """Whether pid runs on this host (a pid we may not signal runs too)."""
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, ValueError, TypeError, OverflowError):
        return True
    return True


def _take_lock(lock: Path, retry: bool = True) -> Path:
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        h = _holder(lock)
        here = h.get("host") == socket.gethostname()
        if retry and here and "pid" in h and not _alive(h["pid"]):
            lock.unlink(missing_ok=True)           # stale: its run is gone
            warnings.warn(f"{lock.parent}: output folder: took over the lock of pid {h['pid']} "
                          f"on {h['host']} (that process is gone)", stacklevel=3)
            return _take_lock(lock, retry=False)
        who = (f"pid {h.get('pid', '?')} on {h.get('host', '?')} since {h.get('since', '?')}"
               if h else "an unreadable lock")
        raise OutputLocked(f"{lock.parent}: output folder: in use by {who}; allowed: another "
                           f"--out, or wait for that run (remove {lock} if it is gone)") from None
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(_lock_text())
    return lock


def release_outdir(lock: Path | None) -> None:
    """Remove the lock that claim_outdir took (only if it is still this process's).

    Parameters
    ----------
    lock : Path or None
        claim_outdir's return (None: nothing to do).
    """
    if lock is not None and _holder(Path(lock)).get("pid") == os.getpid():
        Path(lock).unlink(missing_ok=True)


def reserve_summary(outdir) -> None:
    """A summary.json saying "running", padded so that the final one fits in its place even
    on a full disk (Recorder.close rewrites it in place when the atomic write fails).

    Parameters
    ----------
    outdir : str or Path
        The output folder.
    """
    head = json.dumps({"status": "running (or killed before it could say how it ended)"})
    atomic_write_text(Path(outdir) / SUMMARY, head + " " * (SUMMARY_RESERVE - len(head) - 1)
                       + "\n")


def write_summary(path: Path, text: str) -> str | None:
    """Write summary.json atomically, else in place over its reserve.

    Parameters
    ----------
    path : Path
        summary.json.
    text : str
        Its content.

    Returns
    -------
    str or None
        Why neither write worked, or None when one did.
    """
    try:
        atomic_write_text(path, text)
        return None
    except OSError as e:
        first = e
    data = text.encode("utf-8")
    try:
        if not path.is_file() or path.stat().st_size < len(data):
            raise first
        with open(path, "r+b") as f:
            f.write(data)
            f.truncate(len(data))
            f.flush()
            os.fsync(f.fileno())
        return None
    except OSError as e:
        return f"{path}: not written ({e.strerror or e})"

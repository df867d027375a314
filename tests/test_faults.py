"""Faults during a run: Ctrl-C at three points, a read-only and a full output folder, two runs
into one folder, compare over a whole record. For each, what is on disk is complete up to the
last step and says how the run ended (docs/troubleshooting.md).

The runs use the tiny lattice and a 9-step fixed schedule (tests/conftest.py's SHORT_SCHEDULE);
SIGINT is raised from inside the Recorder's step, as a Ctrl-C between two steps would be.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from taichi_skin import outdir, record_readers, records
from taichi_skin.cli import (EXIT_INTERRUPTED, EXIT_LOCKED, EXIT_NOT_OK, EXIT_OK, EXIT_OUTPUT,
                             EXIT_WRITE, main)

ROOT = Path(__file__).resolve().parents[1]
YOUNG = (ROOT / "scenes" / "presets" / "young.toml").as_posix()
SCENE = (f'extends = "{YOUNG}"\nname = "fault"\n[lattice]\npreset = "tiny"\n'
         "[schedule]\nramp_s = 1.0\ndwell_s = 0.5\nreturn_s = 1.0\nadaptive = false\n"
         "dt_ramp_s = 0.25\ndt_dwell_s = 0.25\ndt_return_s = 0.5\n")
DATA_ONLY = '[outputs]\nformats = ["csv", "json"]\n'
RUN = ["run", "scene.toml", "--out", "out", "--quiet"]


SOLVES = pytest.mark.usefixtures("taichi_runtime")    # Taichi's banner before, not in stdout


@pytest.fixture
def here(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _at_step(monkeypatch, when, action):
    """Call action() right after the Recorder wrote the first row with when(t) true."""
    step = records.Recorder.step
    fired = []

    def hooked(self, t_s, *args):
        step(self, t_s, *args)
        if not fired and when(t_s):
            fired.append(t_s)
            action()
    monkeypatch.setattr(records.Recorder, "step", hooked)
    return fired


def _sigint():
    signal.raise_signal(signal.SIGINT)


def _rows(out: Path):
    return record_readers.read_timeseries(out)["time_s"]


# --- Ctrl-C ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("when, status, rows", [
    (lambda t: t == 0.0, "interrupted before the first step", 1),
    (lambda t: 0.4 < t < 0.6, "interrupted at t = 0.5 s", 3),
    (lambda t: t > 1.6, "interrupted at t = 2.025 s", 9),
], ids=["before_first_step", "mid_ramp", "in_return"])
@SOLVES
def test_sigint(here, monkeypatch, capsys, when, status, rows):
    (here / "scene.toml").write_text(SCENE + DATA_ONLY)
    _at_step(monkeypatch, when, _sigint)
    rc = main(RUN)
    out, err = capsys.readouterr()
    assert rc == EXIT_INTERRUPTED
    assert out == ""                                        # not the success line
    assert len(_rows(here / "out")) == rows                 # every step up to the last one
    summ = json.loads((here / "out" / "summary.json").read_text())
    assert summ["status"] == status
    assert summ["n_steps"] == rows
    if rows == 1:
        assert err.strip() == "interrupted; the record so far is in out"
    else:
        assert err.strip() == f"fault: {status}; {rows - 1} steps recorded in out (summary.json " \
                              "says so)"
    assert not (here / "out" / outdir.LOCK).exists()      # the lock is given back
    assert {p.name for p in here.iterdir()} == {"scene.toml", "out"}   # nothing outside out/


@SOLVES
def test_interrupted_run_says_so_in_its_pictures(here, monkeypatch, capsys):
    """The pictures drawn after Ctrl-C carry the status in their titles."""
    from matplotlib.figure import Figure
    (here / "scene.toml").write_text(SCENE)
    titles = []
    save = Figure.savefig

    def saving(fig, *a, **k):
        titles.append(fig.get_suptitle())
        return save(fig, *a, **k)
    monkeypatch.setattr(Figure, "savefig", saving)
    _at_step(monkeypatch, lambda t: 0.4 < t < 0.6, _sigint)
    assert main(RUN) == EXIT_INTERRUPTED
    assert len(titles) >= 3 and all("[interrupted at t = 0.5 s]" in t for t in titles), titles


# --- output folders -------------------------------------------------------------------------------
def _mount_tmpfs(path: Path, options: str) -> bool:
    """A small tmpfs at path (root only); False where the machine does not allow it."""
    path.mkdir()
    if os.geteuid() != 0:
        return False
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                       capture_output=True)
    return p.returncode == 0


def test_read_only_output_folder(here, capsys):
    (here / "scene.toml").write_text(SCENE)
    ro = here / "ro"
    mounted = _mount_tmpfs(ro, "ro,size=64k")
    if not mounted:
        if os.geteuid() == 0:
            pytest.skip("root without mount: a read-only folder cannot be made")
        ro.chmod(0o555)
    try:
        rc = main(["run", "scene.toml", "--out", "ro/out", "--quiet"])
    finally:
        if mounted:
            subprocess.run(["umount", str(ro)], check=True)
    err = capsys.readouterr().err.strip()
    assert rc == EXIT_OUTPUT
    reason = "Read-only file system" if mounted else "Permission denied"
    assert err == (f"error: ro/out: output folder: cannot write there ({reason}); allowed: a "
                   "writable folder")


def _fill(folder: Path):
    """Write a file until the file system is full."""
    with open(folder / "filler", "wb") as f:
        try:
            while True:
                f.write(b"\0" * 4096)
                f.flush()
        except OSError:
            pass


@SOLVES
def test_full_disk(here, monkeypatch, capsys):
    """The disk fills after the 4th step: the rows so far stay, summary.json (in its reserve)
    says the run failed and why, the command names the file and the reason."""
    disk = here / "disk"
    if not _mount_tmpfs(disk, "size=1m"):
        pytest.skip("no tmpfs to fill here (needs root and mount)")
    try:
        (here / "scene.toml").write_text(SCENE + DATA_ONLY)
        _at_step(monkeypatch, lambda t: t >= 0.75, lambda: _fill(disk))
        rc = main(["run", "scene.toml", "--out", "disk/out", "--quiet"])
        err = capsys.readouterr().err.strip()
        t = _rows(disk / "out")
        summ = json.loads((disk / "out" / "summary.json").read_text())
    finally:
        subprocess.run(["umount", str(disk)], check=True)
    assert rc == EXIT_WRITE
    assert len(err.splitlines()) == 1
    assert err == ("error: disk/out: writing the record failed (No space left on device); rows "
                   "up to the last step are kept; disk/out/summary.json says so")
    assert list(t[:4]) == [0.0, 0.25, 0.5, 0.75] and np.all(np.diff(t) > 0)
    assert summ["status"].startswith("failed: [Errno 28] No space left on device")
    assert summ["n_steps"] >= 4


_HOLD = ("import sys; from taichi_skin.outdir import claim_outdir; claim_outdir(sys.argv[1]); "
         "print('held', flush=True); sys.stdin.readline()")


def _start_long_run(folder: Path):
    """`taichi-skin run` of a long schedule into folder/out, once it has written 5 rows."""
    import time
    (folder / "long.toml").write_text(SCENE.replace("dt_ramp_s = 0.25", "dt_ramp_s = 0.002")
                                      + DATA_ONLY)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-m", "taichi_skin.cli", "run", "long.toml", "--out",
                          "out", "--quiet"], cwd=folder, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    csv = folder / "out" / "timeseries.csv"
    deadline = time.time() + 120
    while time.time() < deadline and p.poll() is None and \
            (not csv.is_file() or csv.read_text().count("\n") < 6):
        time.sleep(0.05)
    assert p.poll() is None, p.communicate()
    return p


def test_real_ctrl_c_and_a_second_run_into_its_folder(here, capsys):
    """While `taichi-skin run` writes into out/, a second run there is refused before it writes
    anything and names the holder. Then SIGINT to the first (it may land inside a kernel):
    exit 130, the terminal says how it ended, summary.json agrees with the rows on disk, all
    of them the first run's."""
    (here / "scene.toml").write_text(SCENE)
    p = _start_long_run(here)
    try:
        rc = main(RUN)
        err = capsys.readouterr().err.strip()
    finally:
        p.send_signal(signal.SIGINT)
        out, p_err = p.communicate(timeout=120)
    assert rc == EXIT_LOCKED
    assert err.startswith(f"error: out: output folder: in use by pid {p.pid} on "
                          f"{socket.gethostname()} since ")
    assert err.endswith("; allowed: another --out, or wait for that run (remove "
                        "out/.taichi-skin.lock if it is gone)")
    assert p.returncode == EXIT_INTERRUPTED, p_err
    summ = json.loads((here / "out" / "summary.json").read_text())
    t = _rows(here / "out")
    assert summ["status"].startswith("interrupted at t = ") and summ["n_steps"] == len(t) >= 6
    assert np.all(np.diff(t) > 0) and summ["scene"] == "fault"     # one run's rows, in order
    assert t[1] == pytest.approx(0.002)                          # the long run's, not ours
    assert "max deflection" not in out
    assert p_err.strip().splitlines()[-1] == (f"fault: {summ['status']}; {len(t) - 1} steps "
                                              "recorded in out (summary.json says so)")
    assert not (here / "out" / outdir.LOCK).exists()


def test_a_stale_lock_is_taken_over(here):
    """A process that held out/ and died without cleaning up: its lock is taken over, with a
    warning naming it."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, "out"], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, env=env)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(outdir.OutputLocked, match=f"in use by pid {holder.pid} on "):
        outdir.claim_outdir(here / "out")                  # alive: refused
    holder.communicate("\n", timeout=30)                    # it exits without releasing
    host = json.loads((here / "out" / outdir.LOCK).read_text())["host"]
    with pytest.warns(UserWarning, match=f"took over the lock of pid {holder.pid} on {host} "
                      r"\(that process is gone\)"):
        lock = outdir.claim_outdir(here / "out")
    assert json.loads(lock.read_text())["pid"] == os.getpid()
    outdir.release_outdir(lock)
    assert not lock.exists()


def _show(message, category, filename, lineno, file=None, line=None):
    sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))


# --- compare over a whole record ------------------------------------------------------------------
@SOLVES
def test_compare_record_not_from_zero_and_longer_than_its_protocol(here, monkeypatch, capsys):
    """Time from -0.5 s, a protocol of 2.5 s, samples to 3.4 s: the model runs over the whole
    record (its return extended), the extra samples only warn."""
    from taichi_skin.measurements import write_measurement
    (here / "scene.toml").write_text(SCENE + DATA_ONLY)
    t = np.round(np.arange(-0.5, 3.41, 0.02), 6)
    write_measurement(here / "data.csv", t, 1e-4 * np.clip(t, 0, 1),
                      meta={"ramp_s": 1.0, "dwell_s": 0.5, "return_s": 1.0})
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        monkeypatch.setattr(warnings, "showwarning", _show)   # as without pytest: on stderr
        rc = main(["compare", "scene.toml", "data.csv", "--out", "out", "--quiet", "--lattice",
                   "tiny"])
    out, err = capsys.readouterr()
    assert rc in (EXIT_OK, EXIT_NOT_OK)
    assert err.strip() == ("warning: data.csv: record goes on to 3.4 s, after the end of the "
                           "protocol (2.5 s); the extra samples are kept")
    assert out.startswith("data: RMSE ") and out.strip().endswith("-> out/compare/data")
    assert (here / "out" / "compare" / "data" / "metrics.json").is_file()


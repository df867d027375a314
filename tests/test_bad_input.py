"""Bad input through the command line: every malformed scene, data file or record ends in one
line naming the file, the key or column and what is allowed, with its exit status, before the
solver runs, and nothing is written outside the output folder (docs/troubleshooting.md).

Each case runs `taichi-skin` in-process in an empty folder holding only the case's files; the
output folder is `out/`. None of these cases reaches the solver.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from types import SimpleNamespace as NS

import numpy as np
import pytest

from taichi_skin.cli import (EXIT_INPUT, EXIT_NOT_OK, EXIT_OK, EXIT_OUTPUT, main)

ROOT = Path(__file__).resolve().parents[1]
YOUNG = (ROOT / "scenes" / "presets" / "young.toml").as_posix()
HEAD = f'extends = "{YOUNG}"\nname = "case"\n[lattice]\npreset = "tiny"\n'
ALLOWED_UTF8 = "allowed: a UTF-8 text file (save it as UTF-8)"


def _files(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*")}


def run_cli(tmp_path, monkeypatch, capsys, files: dict, argv: list[str]):
    """Write the case's files, run the CLI there; (exit status, stdout, stderr, new paths)."""
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8"))
    monkeypatch.chdir(tmp_path)
    before = _files(tmp_path)
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err, _files(tmp_path) - before


def assert_one_line(err: str, want: str):
    """stderr is one line that starts with `want` (the exact line, or its stable prefix)."""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(want), f"\n got: {lines[0]}\nwant: {want}"


def assert_nothing_outside_out(new: set[str]):
    outside = {p for p in new if p != "out" and not p.startswith("out/")}
    assert not outside, outside


# --- malformed scenes: (id, files, exit status, the line on stderr) ----------------------------
# the scene is scene.toml; `taichi-skin run scene.toml --out out --quiet`
SCENES = [
    ("latin1_comment", {"scene.toml": HEAD.encode() + b"# caf\xe9 au lait\n"}, EXIT_INPUT,
     f"error: scene.toml:5: (file): byte 0xe9 is not UTF-8; {ALLOWED_UTF8}"),
    ("latin1_value", {"scene.toml": b'name = "caf\xe9"\n'}, EXIT_INPUT,
     f"error: scene.toml:1: (file): byte 0xe9 is not UTF-8; {ALLOWED_UTF8}"),
    ("binary_scene", {"scene.toml": b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR"}, EXIT_INPUT,
     "error: scene.toml:3: (file): a binary file, not text; allowed: a UTF-8 TOML text file"),
    ("effect_syntax_error", {"scene.toml": HEAD + '[[effects]]\nkind = "eff.py:E"\n',
                             "eff.py": "x = 1\ndef f(:\n    pass\n"}, EXIT_INPUT,
     "error: scene.toml: effects[0].kind: eff.py:2: syntax error: invalid syntax; allowed: a "
     "Python file that runs and defines an Effect subclass"),
    ("effect_missing_import", {"scene.toml": HEAD + '[[effects]]\nkind = "eff.py:E"\n',
                               "eff.py": "import os\nimport no_such_module_28\n"}, EXIT_INPUT,
     "error: scene.toml: effects[0].kind: eff.py:2: ModuleNotFoundError: No module named "
     "'no_such_module_28'; allowed: a Python file that runs and defines an Effect subclass"),
]


@pytest.mark.parametrize("files, status, line", [c[1:] for c in SCENES],
                         ids=[c[0] for c in SCENES])
def test_malformed_scene_one_line(tmp_path, monkeypatch, capsys, files, status, line):
    rc, out, err, new = run_cli(tmp_path, monkeypatch, capsys, files,
                                ["run", "scene.toml", "--out", "out", "--quiet"])
    assert rc == status, err
    assert_one_line(err, line)
    assert out == ""
    assert not new, new                     # refused at load time: not even out/


# --- output folders that cannot be written (checked before Taichi starts) ----------------------
def test_out_is_a_file(tmp_path, monkeypatch, capsys):
    rc, _, err, new = run_cli(tmp_path, monkeypatch, capsys, {"scene.toml": HEAD, "out": "x"},
                              ["run", "scene.toml", "--out", "out", "--quiet"])
    assert rc == EXIT_OUTPUT
    assert_one_line(err, "error: out: output folder: is a file; allowed: a folder path "
                         "(created if missing)")
    assert not new


def test_out_under_a_file(tmp_path, monkeypatch, capsys):
    rc, _, err, new = run_cli(tmp_path, monkeypatch, capsys, {"scene.toml": HEAD, "f": "x"},
                              ["run", "scene.toml", "--out", "f/out", "--quiet"])
    assert rc == EXIT_OUTPUT
    assert_one_line(err, "error: f/out: output folder: is under the file f; allowed: a folder "
                         "path (created if missing)")
    assert not new


def test_taichi_not_started_for_a_bad_out(tmp_path):
    """The folder is checked before Taichi is imported (a fresh interpreter)."""
    import subprocess
    import sys
    (tmp_path / "out").write_text("x")
    (tmp_path / "scene.toml").write_text(HEAD)
    code = ("import sys; from taichi_skin.cli import main; rc = main(['run', 'scene.toml', "
            "'--out', 'out', '--quiet']); assert 'taichi' not in sys.modules; sys.exit(rc)")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == EXIT_OUTPUT, p.stderr
    assert p.stderr.strip().startswith("error: out: output folder: is a file")


# --- malformed data files: `taichi-skin compare scene.toml data.csv --out out` ------------------
GOOD_ROWS = "".join(f"{0.1 * i:.1f},{0.001 * i:.4f}\n" for i in range(26))
PROTO = "# ramp_s = 1.0\n# dwell_s = 0.5\n# return_s = 1.0\n"
DATA = [
    ("data_latin1", {"data.csv": b"# notes = \"caf\xe9\"\ntime_s,deflection_mm\n0,0\n1,1\n"},
     EXIT_INPUT, f"error: data.csv:1: file: byte 0xe9 is not UTF-8; {ALLOWED_UTF8}"),
    ("data_binary", {"data.csv": b"PK\x03\x04\x14\x00\x00\x00"}, EXIT_INPUT,
     "error: data.csv:1: file: a binary file, not text; allowed: a UTF-8 text file (CSV or TOML)"),
    ("sidecar_latin1", {"data.csv": "time_s,deflection_mm\n" + GOOD_ROWS,
                        "data.toml": b'subject = "S\xf601"\n'}, EXIT_INPUT,
     f"error: data.toml:1: file: byte 0xf6 is not UTF-8; {ALLOWED_UTF8}"),
    ("longer_than_schedule", {"data.csv": "time_s,deflection_mm\n" + GOOD_ROWS}, EXIT_INPUT,
     "error: data.csv: column 'time_s': the record ends at 2.5 s, after the scene's schedule "
     "(2 s, ramp + dwell + return of scene.toml); allowed: a record within the schedule, ramp_s, "
     "dwell_s and return_s in the file's metadata, or --set schedule.return_s=..."),
]
SHORT = HEAD + ("[schedule]\nramp_s = 1.0\ndwell_s = 0.5\nreturn_s = 0.5\nadaptive = false\n"
                "dt_ramp_s = 0.25\ndt_dwell_s = 0.25\ndt_return_s = 0.25\n")


@pytest.mark.parametrize("files, status, line", [c[1:] for c in DATA],
                         ids=[c[0] for c in DATA])
def test_malformed_data_one_line(tmp_path, monkeypatch, capsys, files, status, line):
    rc, out, err, new = run_cli(tmp_path, monkeypatch, capsys, {"scene.toml": SHORT, **files},
                                ["compare", "scene.toml", "data.csv", "--out", "out", "--quiet"])
    assert rc == status, err
    assert_one_line(err, line)
    assert not new, new


# --- records given to `render` -------------------------------------------------------------------
def _lattice():
    """One hexahedral cell, the smallest lattice a Recorder writes."""
    x = np.array([0.0, 1e-3])
    pts = np.array([[x[i], x[j], x[k]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    nid = lambda i, j, k: (i * 2 + j) * 2 + k                       # noqa: E731
    hexes = np.array([[nid(0, 0, 0), nid(1, 0, 0), nid(1, 1, 0), nid(0, 1, 0),
                       nid(0, 0, 1), nid(1, 0, 1), nid(1, 1, 1), nid(0, 1, 1)]])
    return NS(points=pts, hexes=hexes, cell_layer_id=np.array([0]), x_m=x, y_m=x, z_m=x)


def record(out: Path, rows: int = 6, status: str = "ok") -> Path:
    """A small record (csv, json) of one probe, written by the Recorder."""
    from taichi_skin.records import Recorder
    scene = NS(name="rec", probes=NS(names=["top"], depth_mm=[0.0]),
               layers=[NS(name="A", thickness_mm=1.0)],
               schedule=NS(ramp_s=0.5, dwell_s=0.1, return_s=0.4))
    rec = Recorder(out, scene, _lattice(), formats=("csv", "json"))
    for i in range(rows):
        t = 0.2 * i
        rec.step(t, "ramp" if t < 0.5 else "return", 10.0 * t, [-1e-4 * t], [-10.0 * t], 3, 1e-7)
    rec.close({}, status=status)
    return out


def _cut(path: Path, keep):
    text = path.read_text()
    path.write_text(keep(text))


RECORDS = [
    ("zero_bytes", lambda t: "", EXIT_NOT_OK,
     "warning: load, deflection and cycles left out: out/timeseries.csv: empty (0 bytes or "
     "blank); allowed: a header line and rows, as a run writes them"),
    ("header_only", lambda t: t.split("\n")[0] + "\n", EXIT_NOT_OK,
     "warning: load, deflection and cycles left out: out/timeseries.csv: header only, no rows; "
     "allowed: rows as a run writes them"),
    ("header_cut", lambda t: t[:20], EXIT_NOT_OK,
     "warning: load, deflection and cycles left out: out/timeseries.csv:1: header: cut before "
     "its end; allowed: the header line that a run writes"),
    ("row_cut_mid_file", lambda t: "\n".join(l[:9] if i == 3 else l
                                             for i, l in enumerate(t.split("\n"))), EXIT_NOT_OK,
     "warning: load, deflection and cycles left out: out/timeseries.csv:4: row: 3 fields, "
     "header has 8; allowed: rows as a run writes them"),
    ("number_cut", lambda t: t.replace("0.6,", "0.6e,", 1), EXIT_NOT_OK,
     "warning: load, deflection and cycles left out: out/timeseries.csv:5: column 'time_s': "
     "'0.6e' is not a number; allowed: numbers as a run writes them"),
]


@pytest.mark.parametrize("keep, status, line", [c[1:] for c in RECORDS],
                         ids=[c[0] for c in RECORDS])
def test_broken_timeseries_render(tmp_path, monkeypatch, capsys, keep, status, line):
    out = record(tmp_path / "out")
    _cut(out / "timeseries.csv", keep)
    rc, stdout, err, new = run_cli(tmp_path, monkeypatch, capsys, {}, ["render", "out"])
    assert rc == status
    lines = err.strip().splitlines()
    assert lines[0] == line, lines[0]
    assert lines[1] == ("out: 0 pictures written, others left out (the warnings above say which "
                        "and why)")
    assert "wrote" not in stdout
    assert not new


def test_missing_timeseries_render(tmp_path, monkeypatch, capsys):
    out = record(tmp_path / "out")
    (out / "timeseries.csv").unlink()
    rc, _, err, new = run_cli(tmp_path, monkeypatch, capsys, {}, ["render", "out"])
    assert rc == EXIT_NOT_OK
    assert err.splitlines()[0] == ("warning: load, deflection and cycles left out: "
                                   "out/timeseries.csv: missing; allowed: the timeseries.csv "
                                   "that a run writes")
    assert not new


def test_torn_last_line_is_dropped_and_said(tmp_path, monkeypatch, capsys):
    """A run killed mid-write: the rows before the torn one are drawn, the torn one named."""
    out = record(tmp_path / "out")
    _cut(out / "timeseries.csv", lambda t: t[:-7])
    rc, stdout, err, new = run_cli(tmp_path, monkeypatch, capsys, {}, ["render", "out"])
    assert rc == EXIT_OK
    assert err.strip() == ("warning: out/timeseries.csv:7: torn last line dropped (cut "
                           "mid-write)")
    assert stdout.strip() == "wrote 3 pictures in out"
    assert {"out/load.png", "out/deflection.png", "out/cycles.png"} == new

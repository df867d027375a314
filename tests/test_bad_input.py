"""Bad input through the command line: every malformed scene, data file or record ends in one
line naming the file, the key or column and what is allowed, with its exit status, before the
solver runs, and nothing is written outside the output folder (docs/troubleshooting.md).

Each case runs `taichi-skin` in-process in an empty folder holding only the case's files; the
output folder is `out/`. None of these cases reaches the solver.
"""
from __future__ import annotations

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
    ("effect_raises_on_import", {"scene.toml": HEAD + '[[effects]]\nkind = "eff.py:E"\n',
                                 "eff.py": "x = 1\nraise RuntimeError('not\\nready')\n"},
     EXIT_INPUT, "error: scene.toml: effects[0].kind: eff.py:2: RuntimeError: not ready; "
     "allowed: a Python file that runs and defines an Effect subclass"),
    ("effect_class_missing", {"scene.toml": HEAD + '[[effects]]\nkind = "eff.py:Nope"\n',
                              "eff.py": "x = 1\n"}, EXIT_INPUT,
     "error: scene.toml: effects[0].kind: eff.py:Nope: no Effect subclass 'Nope' in eff.py; "
     "allowed: the name of a class deriving from taichi_skin.effects.Effect"),
    ("effect_file_missing", {"scene.toml": HEAD + '[[effects]]\nkind = "gone.py:E"\n'},
     EXIT_INPUT, "error: scene.toml: effects[0].kind: file gone.py not found; allowed: a "
     "built-in effect (demiray, incomplete_recovery, mooney_rivlin, neo_hookean, pretension, "
     "second_maxwell, sensor_drift, standoff_jet, strain_stiffening, valve_lag, "
     "volumetric_creep) or 'file.py:ClassName'"),
    ("effect_unknown_kind", {"scene.toml": HEAD + '[[effects]]\nkind = "second_maxwel"\n'},
     EXIT_INPUT, "error: scene.toml: effects[0].kind: unknown effect 'second_maxwel'; allowed: "
     "demiray, incomplete_recovery, mooney_rivlin, neo_hookean, pretension, second_maxwell, "
     "sensor_drift, standoff_jet, strain_stiffening, valve_lag, volumetric_creep or "
     "'file.py:ClassName'"),
    ("effect_unknown_param", {"scene.toml": HEAD + '[[effects]]\nkind = "valve_lag"\n'
                              "tau_s = 0.1\n"}, EXIT_INPUT,
     "error: scene.toml: effects[0].tau_s: unknown parameter of valve_lag; allowed: tau_valve_s"),
    ("effect_E2_negative", {"scene.toml": HEAD + '[[effects]]\nkind = "second_maxwell"\n'
                            "E2_MPa = -5\n"}, EXIT_INPUT,
     "error: scene.toml: effects[0].E2_MPa: -5.0 is out of range; allowed: 0 to 1 MPa "
     "(0 switches it off)"),
    ("effect_tau2_zero", {"scene.toml": HEAD + '[[effects]]\nkind = "second_maxwell"\n'
                          "E2_MPa = 1e-3\ntau2_s = 0\n"}, EXIT_INPUT,
     "error: scene.toml: effects[0].tau2_s: 0.0 is out of range; allowed: 0.05 to 100000 s "
     "(100 switches it off)"),
    ("effect_beta_huge", {"scene.toml": HEAD + '[[effects]]\nkind = "strain_stiffening"\n'
                          "beta = 1e6\n"}, EXIT_INPUT,
     "error: scene.toml: effects[0].beta: 1000000.0 is out of range; allowed: 0 to 200 "
     "(0 switches it off)"),
    ("effect_drift_inf", {"scene.toml": HEAD + '[[effects]]\nkind = "sensor_drift"\n'
                          "drift_um_per_s = inf\n"}, EXIT_INPUT,
     "error: scene.toml: effects[0].drift_um_per_s: inf is out of range; allowed: a finite "
     "number within the effect's bounds"),
    ("effect_nan", {"scene.toml": HEAD + '[[effects]]\nkind = "sensor_drift"\n'
                    "drift_um_per_s = nan\n"}, EXIT_INPUT,
     "error: scene.toml: effects[0].drift_um_per_s: nan is not a value; allowed: a number "
     "(int or float; bool is not a number)"),
    ("effect_twice", {"scene.toml": HEAD + '[[effects]]\nkind = "second_maxwell"\n'
                      'E2_MPa = 1e-3\n[[effects]]\nkind = "second_maxwell"\nE2_MPa = 2e-3\n'},
     EXIT_INPUT, "error: scene.toml: effects[1].kind: a second second_maxwell (the first is "
     "effects[0]); allowed: one effect of each kind (put all its parameters in one table)"),
    ("effect_set_out_of_bounds", {"scene.toml": HEAD + '[[effects]]\nkind = "valve_lag"\n'
                                  "tau_valve_s = 0.3\n"}, EXIT_INPUT,
     "error: scene.toml: effects[0].tau_valve_s: 50.0 is out of range; allowed: 0 to 10 s "
     "(0 switches it off)"),
    ("misspelt_rev_layer", {"scene.toml": HEAD + '[rev]\nlayers = ["SC", "VE", "DX", "HY"]\n'},
     EXIT_INPUT, "error: scene.toml: rev.layers[2]: 'DX' has no [layers.DX] table and "
     "[layers.DE] is not in rev.layers (misspelt?); allowed: the names of the [layers.*] "
     "tables, top to bottom: SC, VE, DE, HY"),
    ("toml_syntax", {"scene.toml": HEAD + "[jet\n"}, EXIT_INPUT,
     "error: scene.toml: (toml): Expected ']' at the end of a table declaration (at line 5, "
     "column 5); allowed: valid TOML"),
    ("scene_is_a_folder", {"scene.toml/x": "x"}, EXIT_INPUT,
     "error: scene.toml: (file): a folder, not a scene file; allowed: an existing TOML file"),
    ("no_such_scene", {}, EXIT_INPUT,
     "error: scene.toml: (file): no such scene file; allowed: an existing TOML file"),
    ("unknown_key", {"scene.toml": HEAD + "[jet]\nflux = 20.0\n"}, EXIT_INPUT,
     "error: scene.toml: jet.flux: unknown key; allowed: flux_nl_min, nozzle_diameter_mm, "),
    ("string_for_number", {"scene.toml": HEAD + '[jet]\nflux_nl_min = "20"\n'}, EXIT_INPUT,
     "error: scene.toml: jet.flux_nl_min: expected a number, got '20'; allowed: a number"),
    ("inf_flux", {"scene.toml": HEAD + "[jet]\nflux_nl_min = inf\n"}, EXIT_INPUT,
     "error: scene.toml: jet.flux_nl_min: inf is out of range; allowed: a positive finite "
     "number"),
    ("negative_modulus", {"scene.toml": HEAD + "[layers.HY]\nE_inf_MPa = -1.0\n"}, EXIT_INPUT,
     "error: scene.toml: layers.HY.E_inf_MPa: -1.0 is out of range; allowed: a positive "
     "finite number"),
    ("nu_half", {"scene.toml": HEAD + "[layers.VE]\nnu = 0.5\n"}, EXIT_INPUT,
     "error: scene.toml: layers.VE.nu: 0.5 is out of range; allowed: 0 <= nu < 0.5"),
    ("zero_ramp", {"scene.toml": HEAD + "[schedule]\nramp_s = 0.0\n"}, EXIT_INPUT,
     "error: scene.toml: schedule.ramp_s: 0.0 is out of range; allowed: > 0"),
    ("negative_dt", {"scene.toml": HEAD + "[schedule]\ndt_ramp_s = -0.1\n"}, EXIT_INPUT,
     "error: scene.toml: schedule.dt_ramp_s: -0.1 is out of range; allowed: a time step > 0"),
    ("unknown_arch", {"scene.toml": HEAD + '[solver]\narch = "tpu"\n'}, EXIT_INPUT,
     "error: scene.toml: solver.arch: unknown value 'tpu'; allowed: cpu, cuda, vulkan, auto"),
    ("probe_not_a_node", {"scene.toml": HEAD + '[probes]\nnames = ["a"]\ndepth_mm = [0.3]\n'},
     EXIT_INPUT, "error: scene.toml: probes.depth_mm[0]: 0.3 mm is not a node depth of the "
     "lattice; allowed: node depths, nearest"),
    ("snapshot_after_end", {"scene.toml": HEAD + "[outputs]\nsnapshot_times_s = [300.0]\n"},
     EXIT_INPUT, "error: scene.toml: outputs.snapshot_times_s[0]: 300.0 s; allowed: 0 to 24.1 s "
     "(ramp + dwell + return)"),
    ("extends_missing", {"scene.toml": 'extends = "parent.toml"\n'}, EXIT_INPUT,
     "error: scene.toml: extends: no such file {tmp}/parent.toml; allowed: paths relative to the "
     "extending file"),
    ("extends_cycle", {"scene.toml": 'extends = "b.toml"\n', "b.toml": 'extends = "scene.toml"\n'},
     EXIT_INPUT, "error: {tmp}/b.toml: extends: cycle scene.toml -> b.toml -> scene.toml; "
     "allowed: a "
     "chain of files without cycles"),
    ("extends_latin1", {"scene.toml": 'extends = "b.toml"\n', "b.toml": b"# \xe9\n"},
     EXIT_INPUT, "error: {tmp}/b.toml:1: (file): byte 0xe9 is not UTF-8; " + ALLOWED_UTF8),
    ("set_unknown_key", {"scene.toml": HEAD}, EXIT_INPUT,
     "error: scene.toml: jet.fluxx: unknown key; allowed: flux_nl_min"),
    ("set_effect_out_of_bounds", {"scene.toml": HEAD + '[[effects]]\nkind = "second_maxwell"\n'
                                  "E2_MPa = 1e-3\n"}, EXIT_INPUT,
     "error: scene.toml: effects[0].E2_MPa: 5.0 is out of range; allowed: 0 to 1 MPa "
     "(0 switches it off)"),
    ("name_with_slash", {"scene.toml": HEAD.replace('"case"', '"../../x"')}, EXIT_INPUT,
     "error: scene.toml: name: '../../x' is a path, not a name (it names the output folder); "
     "allowed: a name without /, \\ or .. (outputs.directory or --out choose the folder)"),
    ("name_absolute", {"scene.toml": HEAD.replace('"case"', '"/tmp/x"')}, EXIT_INPUT,
     "error: scene.toml: name: '/tmp/x' is a path, not a name"),
    ("name_dots", {"scene.toml": HEAD.replace('"case"', '".."')}, EXIT_INPUT,
     "error: scene.toml: name: '..' is a path, not a name"),
    ("extends_outside", {"scene.toml": 'extends = "/etc/passwd"\n'}, EXIT_INPUT,
     "error: scene.toml: extends: /etc/passwd is outside the scene's folder; allowed: files "
     f"under {{tmp}} or the shipped scenes {ROOT / 'scenes'} (--allow-any-path to read others)"),
    ("extends_dotdot", {"scene.toml": 'extends = "../p.toml"\n'}, EXIT_INPUT,
     "error: scene.toml: extends: {tmp}/../p.toml is outside the scene's folder; allowed: "),
    ("effect_outside", {"scene.toml": HEAD + '[[effects]]\nkind = "../x.py:E"\n'}, EXIT_INPUT,
     "error: scene.toml: effects[0].kind: ../x.py is outside the scene's folder (a user effect "
     "is Python code that runs); allowed: files under {tmp} or the shipped scenes "
     "(--allow-any-path to run others)"),
    ("shipped_scene_by_name", {}, EXIT_INPUT,
     f"error: {ROOT / 'scenes' / 'young_in_vivo.toml'}: jet.fluxx: unknown key; allowed: "),
    ("bool_for_number", {"scene.toml": HEAD + "[jet]\nwidth_mm = true\n"}, EXIT_INPUT,
     "error: scene.toml: jet.width_mm: expected a number, got True; allowed: a number"),
]
# extra command-line arguments of some cases
SET = {"set_unknown_key": ["--set", "jet.fluxx=20"],
       "shipped_scene_by_name": ["--set", "jet.fluxx=20"],
       "set_effect_out_of_bounds": ["--set", "effects.0.E2_MPa=5.0"],
       "effect_set_out_of_bounds": ["--set", "effects.0.tau_valve_s=50"]}


@pytest.mark.parametrize("case, files, status, line", SCENES, ids=[c[0] for c in SCENES])
def test_malformed_scene_one_line(tmp_path, monkeypatch, capsys, case, files, status, line):
    scene = "young_in_vivo" if case == "shipped_scene_by_name" else "scene.toml"
    rc, out, err, new = run_cli(tmp_path, monkeypatch, capsys, files,
                                ["run", scene, "--out", "out", "--quiet", *SET.get(case, [])])
    assert rc == status, err
    assert_one_line(err, line.replace("{tmp}", str(tmp_path)))   # parents: their full path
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
H = "time_s,deflection_mm\n"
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
    ("wrong_case_time", {"data.csv": "Time_s,deflection_mm\n" + GOOD_ROWS},
     EXIT_INPUT, "error: data.csv:1: column 'Time_s': wrong case: column names are "
     'case-sensitive, use time_s; allowed: time_s, deflection_mm, flux_nl_min, '
     'pressure_Pa, sigma_mm'),
    ("wrong_case_unit", {"data.csv": "time_s,Deflection_MM\n" + GOOD_ROWS},
     EXIT_INPUT, "error: data.csv:1: column 'Deflection_MM': wrong case: column names are "
     'case-sensitive, use deflection_mm; allowed: time_s, deflection_mm, '
     'flux_nl_min, pressure_Pa, sigma_mm'),
    ("no_unit", {"data.csv": "time,deflection_mm\n" + GOOD_ROWS},
     EXIT_INPUT, "error: data.csv:1: column 'time': no unit: units must be in the header, e.g. "
     'time_s; allowed: time_s, deflection_mm, flux_nl_min, pressure_Pa, sigma_mm'),
    ("unit_not_accepted", {"data.csv": "time_ms,deflection_mm\n" + GOOD_ROWS},
     EXIT_INPUT, "error: data.csv:1: column 'time_ms': unit not accepted, use time_s; allowed: "
     'time_s, deflection_mm, flux_nl_min, pressure_Pa, sigma_mm'),
    ("unknown_column",
     {"data.csv": "time_s,deflection_mm,temp_C\n" + GOOD_ROWS.replace("\n", ",20\n")},
     EXIT_INPUT, "error: data.csv:1: column 'temp_C': unknown column; allowed: time_s, "
     'deflection_mm, flux_nl_min, pressure_Pa, sigma_mm'),
    ("missing_deflection", {"data.csv": "time_s\n" + "".join(f"{0.1*i:.1f}\n" for i in range(5))},
     EXIT_INPUT, "error: data.csv:1: column 'deflection_mm': missing required column; allowed: "
     'required time_s, deflection_mm; optional flux_nl_min or pressure_Pa, sigma_mm'),
    ("duplicate_column", {"data.csv": "time_s,deflection_mm,deflection_mm\n0,0,0\n1,1,1\n"},
     EXIT_INPUT, "error: data.csv:1: column 'deflection_mm': duplicate column; allowed: time_s, "
     'deflection_mm, flux_nl_min, pressure_Pa, sigma_mm'),
    ("semicolons", {"data.csv": "time_s;deflection_mm\n0;0\n1;1\n"},
     EXIT_INPUT, "error: data.csv:1: column 'time_s;deflection_mm': fields are not "
     'comma-separated; allowed: comma-separated columns time_s, deflection_mm, '
     'flux_nl_min, pressure_Pa, sigma_mm'),
    ("empty_file", {"data.csv": ""},
     EXIT_INPUT, 'error: data.csv: file: empty: no header and no data rows; allowed: a header '
     'line time_s,deflection_mm[,...] and data rows'),
    ("header_only", {"data.csv": H},
     EXIT_INPUT, 'error: data.csv:1: file: no data rows after the header; allowed: at least 2 '
     'data rows'),
    ("one_row", {"data.csv": H + "0,0\n"},
     EXIT_INPUT, 'error: data.csv:1: file: only 1 data row after the header; allowed: at least '
     '2 data rows'),
    ("non_numeric", {"data.csv": H + "0,0\n0.1,abc\n0.2,0\n"},
     EXIT_INPUT, "error: data.csv:3: column 'deflection_mm': non-numeric value 'abc'; allowed: "
     'a decimal number'),
    ("empty_value", {"data.csv": H + "0,0\n0.1,\n0.2,0\n"},
     EXIT_INPUT, "error: data.csv:3: column 'deflection_mm': empty value; allowed: a decimal "
     'number'),
    ("nan_value", {"data.csv": H + "0,0\n0.1,nan\n0.2,0\n"},
     EXIT_INPUT, "error: data.csv:3: column 'deflection_mm': value 'nan' is not finite; "
     'allowed: finite numbers (no NaN/inf); leave the row out when it was not '
     'measured'),
    ("inf_value", {"data.csv": H + "0,0\n0.1,inf\n0.2,0\n"},
     EXIT_INPUT, "error: data.csv:3: column 'deflection_mm': value 'inf' is not finite; "
     'allowed: finite numbers (no NaN/inf); leave the row out when it was not '
     'measured'),
    ("time_backwards", {"data.csv": H + "0,0\n0.2,0\n0.1,0\n"},
     EXIT_INPUT, "error: data.csv:4: column 'time_s': time goes backwards: 0.1 after 0.2; "
     'allowed: strictly increasing time'),
    ("duplicate_time", {"data.csv": H + "0,0\n0.1,0\n0.1,0\n"},
     EXIT_INPUT, "error: data.csv:4: column 'time_s': duplicate time: 0.1 after 0.1; allowed: "
     'strictly increasing time'),
    ("too_many_fields", {"data.csv": H + "0,0\n0.1,0,5\n"},
     EXIT_INPUT, 'error: data.csv:3: row: 3 fields, header has 2; allowed: one value per '
     'column: time_s, deflection_mm'),
    ("meta_after_header", {"data.csv": H + "0,0\n# subject = \"a\"\n0.1,0\n"},
     EXIT_INPUT, 'error: data.csv:3: comment: metadata after the header; allowed: # key = value '
     'lines before the header only'),
    ("unknown_meta_key", {"data.csv": "# age = 30\n" + H + GOOD_ROWS},
     EXIT_INPUT, "error: data.csv:1: key 'age': unknown metadata key; allowed: subject, site, "
     'ramp_s, dwell_s, return_s, flux_nl_min, notes'),
    ("meta_not_toml", {"data.csv": "# subject = S01\n" + H + GOOD_ROWS},
     EXIT_INPUT, "error: data.csv:1: key 'subject': not a TOML value (Invalid value (at line 1, "
     'column 11)); allowed: key = value with TOML values, strings quoted, e.g. '
     'subject = "S01"'),
    ("meta_twice", {"data.csv": "# subject = \"a\"\n# subject = \"b\"\n" + H + GOOD_ROWS},
     EXIT_INPUT, "error: data.csv:2: key 'subject': metadata key given twice; allowed: each key "
     'once'),
    ("protocol_incomplete", {"data.csv": "# ramp_s = 1.0\n" + H + GOOD_ROWS},
     EXIT_INPUT, "error: data.csv:1: key 'dwell_s': protocol incomplete: ramp_s given without "
     'dwell_s, return_s; allowed: ramp_s, dwell_s and return_s together, or none of '
     'them'),
    ("protocol_after_record",
     {"data.csv": "# ramp_s = 1.0\n# dwell_s = 0.5\n# return_s = 10.0\n" + H + GOOD_ROWS},
     EXIT_INPUT, "error: data.csv:3: key 'return_s': protocol ramp+dwell+return = 11.5 s ends "
     'after the record (last time 2.5 s, tolerance 0.215 s); allowed: a protocol '
     'that fits inside the record'),
    ("sidecar_contradicts", {"data.csv": "# subject = \"a\"\n" + H + GOOD_ROWS,
                             "data.toml": "subject = \"b\"\n"},
     EXIT_INPUT, "error: data.toml:1: key 'subject': 'b' contradicts 'a' in the header of "
     'data.csv (line 1); allowed: the same value in both, or the key in one place'),
    ("sidecar_syntax", {"data.csv": H + GOOD_ROWS, "data.toml": "subject = \n"},
     EXIT_INPUT, 'error: data.toml: toml: Invalid value (at line 1, column 11); allowed: key = '
     'value lines with TOML values'),
    ("two_sidecars", {"data.csv": H + GOOD_ROWS, "data.toml": "", "data.csv.toml": ""},
     EXIT_INPUT, 'error: data.csv: sidecar: both data.toml and data.csv.toml exist; allowed: '
     'one sidecar <name>.toml or <name>.csv.toml'),
    ("negative_flux", {"data.csv": "time_s,deflection_mm,flux_nl_min\n0,0,0\n0.1,0,-1\n"},
     EXIT_INPUT, "error: data.csv:3: column 'flux_nl_min': negative flux: -1.0; allowed: "
     'flux_nl_min >= 0'),
    ("zero_sigma", {"data.csv": "time_s,deflection_mm,sigma_mm\n0,0,0.001\n0.1,0,0\n"},
     EXIT_INPUT, "error: data.csv:3: column 'sigma_mm': sigma must be > 0: 0.0; allowed: "
     'sigma_mm > 0'),
    ("flux_and_pressure",
     {"data.csv": "time_s,deflection_mm,flux_nl_min,pressure_Pa\n0,0,0,0\n1,0,0,0\n"},
     EXIT_INPUT, "error: data.csv:1: column 'pressure_Pa': both flux_nl_min and pressure_Pa "
     'given; allowed: at most one load column, flux_nl_min or pressure_Pa'),
    ("negative_ramp_meta", {"data.csv": "# ramp_s = -1.0\n" + H + GOOD_ROWS},
     EXIT_INPUT, "error: data.csv:1: key 'ramp_s': ramp must be > 0 s, got -1.0; allowed: "
     'ramp_s > 0'),
    ("text_meta_number", {"data.csv": "# subject = 3\n" + H + GOOD_ROWS},
     EXIT_INPUT, "error: data.csv:1: key 'subject': must be a string, got 3; allowed: a quoted "
     'TOML string, e.g. subject = "forearm"'),
    ("empty_folder", {"data/notes.txt": "no csv here"}, EXIT_INPUT,
     "error: data: folder: no *.csv files in it; allowed: a folder holding measurement CSV "
     "files, or the files themselves"),
    ("no_such_file", {}, EXIT_INPUT,
     "error: data.csv: file: not found; allowed: an existing CSV file"),
]
DATA_ARGS = {"empty_folder": "data"}
SHORT = HEAD + ("[schedule]\nramp_s = 1.0\ndwell_s = 0.5\nreturn_s = 0.5\nadaptive = false\n"
                "dt_ramp_s = 0.25\ndt_dwell_s = 0.25\ndt_return_s = 0.25\n")


@pytest.mark.parametrize("case, files, status, line", DATA, ids=[c[0] for c in DATA])
def test_malformed_data_one_line(tmp_path, monkeypatch, capsys, case, files, status, line):
    rc, out, err, new = run_cli(tmp_path, monkeypatch, capsys, {"scene.toml": SHORT, **files},
                                ["compare", "scene.toml", DATA_ARGS.get(case, "data.csv"),
                                 "--out", "out", "--quiet", "--lattice", "tiny"])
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


# --- accepted, with a warning or as it should be -------------------------------------------------
def test_fixed_step_longer_than_its_phase_warns(tmp_path):
    from taichi_skin.scene import load_scene
    path = tmp_path / "scene.toml"
    path.write_text(HEAD + "[schedule]\nadaptive = false\ndt_return_s = 1000.0\n")
    with pytest.warns(UserWarning) as caught:
        load_scene(path)
    assert [str(w.message) for w in caught] == [
        f"{path}: schedule.dt_return_s: 1000 s is longer than the return (14 s), which is then "
        "a single step; allowed: a step no longer than its phase, or schedule.adaptive = true"]


def test_adaptive_schedule_does_not_warn(tmp_path):
    import warnings
    from taichi_skin.scene import load_scene
    path = tmp_path / "scene.toml"
    path.write_text(HEAD + "[schedule]\nadaptive = true\ndt_return_s = 1000.0\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_scene(path)


def test_sidecar_with_a_bom_is_read(tmp_path):
    from taichi_skin.measurements import read_measurement
    (tmp_path / "data.csv").write_text(H + GOOD_ROWS)
    (tmp_path / "data.toml").write_bytes('\ufeffsubject = "S01"\nsite = "forearm"\n'.encode())
    m = read_measurement(tmp_path / "data.csv")
    assert (m.meta["subject"], m.meta["site"]) == ("S01", "forearm")


@pytest.mark.parametrize("scale, words", [
    (1000.0, "values up to 2500 mm, more than 20 mm (um labelled mm?); they are kept"),
    (-1.0, "mostly negative (down to -2.5 mm); deflection is positive into the skin (sign "
           "flipped?); they are kept"),
])
def test_implausible_data_warns(tmp_path, scale, words):
    from taichi_skin.measurements import read_measurement
    path = tmp_path / "data.csv"
    path.write_text(H + "".join(f"{0.1 * i:.1f},{scale * 0.1 * i:g}\n" for i in range(26)))
    with pytest.warns(UserWarning) as caught:
        m = read_measurement(path)
    assert [str(w.message) for w in caught] == [f"{path}: column 'deflection_mm': {words}"]
    assert m.deflection_m[-1] == pytest.approx(scale * 2.5e-3)      # kept as written


def test_plausible_data_does_not_warn(tmp_path):
    import warnings
    from taichi_skin.measurements import read_measurement
    path = tmp_path / "data.csv"
    path.write_text(H + GOOD_ROWS.replace("0.0000", "-0.0003"))      # a little noise below 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_measurement(path)


# --- paths ---------------------------------------------------------------------------------------
def test_allow_any_path_reads_a_parent_outside(tmp_path):
    from taichi_skin.scene import load_scene
    from taichi_skin.scene_schema import SceneError
    (tmp_path / "p.toml").write_text(HEAD)
    (tmp_path / "a").mkdir()
    scene = tmp_path / "a" / "scene.toml"
    scene.write_text('extends = "../p.toml"\n')
    with pytest.raises(SceneError, match="extends: .* is outside the scene's folder"):
        load_scene(scene)
    assert load_scene(scene, allow_any_path=True).name == "case"


def test_a_shipped_scene_by_name(tmp_path, monkeypatch):
    from taichi_skin.scene import load_scene
    monkeypatch.chdir(tmp_path)                          # no young_in_vivo here
    s = load_scene("young_in_vivo")
    assert s.source == str(ROOT / "scenes" / "young_in_vivo.toml") and s.name == "young_in_vivo"


def test_version(capsys):
    from taichi_skin import __version__
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    text = (ROOT / "pyproject.toml").read_text()
    assert f'version = "{__version__}"' in text
    assert capsys.readouterr().out.strip() == f"taichi-skin {__version__}"


@pytest.mark.parametrize("argv, line", [
    (["compare", "scene.toml", "data.csv", "--out", "f/out"],
     "error: f/out: output folder: is under the file f; allowed: a folder path (created if "
     "missing)"),
    (["fit", "scene.toml", "data.csv", "--free", "HY.E_inf_MPa", "--out", "f"],
     "error: f: output folder: is a file; allowed: a folder path (created if missing)"),
    (["diagnose", "scene.toml", "data.csv", "--free", "HY.E_inf_MPa", "--out", "f/x"],
     "error: f/x: output folder: is under the file f; allowed: a folder path (created if "
     "missing)"),
    (["synth", "scene.toml", "-o", "no/data.csv"],
     "error: no/data.csv: -o: its folder no does not exist; allowed: a file path in an "
     "existing folder"),
], ids=["compare", "fit", "diagnose", "synth"])
def test_other_commands_check_their_output_first(tmp_path, monkeypatch, capsys, argv, line):
    """Said before the model runs: the exit status is the folder's, not the solver's."""
    within = "".join(f"{0.1 * i:.1f},{0.001 * i:.4f}\n" for i in range(21))   # 0 to 2 s
    files = {"scene.toml": SHORT, "f": "x", "data.csv": H + within}
    rc, _, err, new = run_cli(tmp_path, monkeypatch, capsys, files,
                              [*argv, "--quiet", "--lattice", "tiny"])
    assert rc == EXIT_OUTPUT
    assert_one_line(err, line)
    assert not new


def test_damaged_summary_render(tmp_path, monkeypatch, capsys):
    """An unreadable summary.json spares the pictures that do not need it, and says so."""
    out = record(tmp_path / "out")
    (out / "summary.json").write_text('{"status": "ok", ')
    rc, stdout, err, new = run_cli(tmp_path, monkeypatch, capsys, {}, ["render", "out"])
    assert rc == EXIT_NOT_OK
    assert err.splitlines()[0].startswith("warning: out/summary.json: unreadable "
                                          "(JSONDecodeError: ")
    assert err.splitlines()[0].endswith("; the pictures that need it are left out")
    assert new == {"out/load.png", "out/deflection.png", "out/cycles.png"}

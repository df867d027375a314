"""The cohort runner (taichi_skin.cohort) on a 2-worker Dask LocalCluster.

Six synthetic subjects in two age bands, on the cheapest lattice (axi_tiny) and a short
fixed-step protocol (2 s ramp, 1 s dwell, 3 s return, 50 Hz, 0.5 um noise): three young and
three elderly parameter sets, two of them (Y3, E3) with a second Maxwell branch hidden in
their data. Each row fits HY.E_inf_MPa, all.E1_MPa, all.eta_d_MPa_s; Y3 and E3 also diagnose
the fit (two candidates, linear confirmation, no floor; the diagnosis's own tests hold its
controls). Shown: each row's fit equals the same fit run alone; the hidden effect is named in
those two rows; a rerun skips all six; a changed data file reruns that row only; a corrupt one
fails its row with its one-line message while the other five stay complete; a worker killed
mid-run has its row run again on another worker and the cohort completes; Ctrl-C leaves whole
rows only; compare's exit status. 2.3-3.0 min on 2 cores shared with other jobs (load 2-4),
9.5 min at load 6-8.
"""
from __future__ import annotations

import csv
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from taichi_skin.cohort import CohortOptions, ManifestError, read_manifest, run_cohort

ROOT = Path(__file__).resolve().parents[1]
YOUNG = ROOT / "scenes" / "young_in_vivo.toml"
RAMP, DWELL, RETURN = 2.0, 1.0, 3.0
SHORT = {"schedule.ramp_s": RAMP, "schedule.dwell_s": DWELL, "schedule.return_s": RETURN,
         "schedule.adaptive": False, "schedule.dt_ramp_s": 0.2, "schedule.dt_dwell_s": 0.25,
         "schedule.return_growth": 1.35, "schedule.dt_return_first_s": 0.01}
FREE = ["HY.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"]
LAYERS = ("SC", "VE", "DE", "HY")
HIDDEN = {"Y3": {"kind": "second_maxwell", "E2_MPa": 3e-4, "tau2_s": 3.0},
          "E3": {"kind": "second_maxwell", "E2_MPa": 4e-4, "tau2_s": 3.0}}
DIAGNOSED = ("Y3", "E3")              # the two hidden effects; the rest fit only
SUBJECTS = {"Y1": ("young", 0.0020, 2.9e-3, 3.0e-4), "Y2": ("young", 0.0022, 2.6e-3, 3.3e-4),
            "Y3": ("young", 0.0019, 3.1e-3, 2.8e-4), "E1": ("elderly", 0.0035, 4.0e-3, 5e-4),
            "E2": ("elderly", 0.0032, 4.4e-3, 5.5e-4), "E3": ("elderly", 0.0038, 3.8e-3, 4.6e-4)}
T = np.round(np.arange(0.0, RAMP + DWELL + RETURN + 1e-9, 0.02), 10)


def _members():
    out = {}
    for sid, (_, hy, e1, eta) in SUBJECTS.items():
        ov = {"layers.HY.E_inf_MPa": hy}
        ov.update({f"layers.{lay}.E1_MPa": e1 for lay in LAYERS})
        ov.update({f"layers.{lay}.eta_d_MPa_s": eta for lay in LAYERS})
        if sid in HIDDEN:
            ov["effects"] = [dict(HIDDEN[sid])]
        out[sid] = ov
    return out


def _manifest_text(data_dir: Path, do='["fit"]', only=None) -> str:
    sets = ", ".join(f'"{k}" = {str(v).lower() if isinstance(v, bool) else v}'
                     for k, v in SHORT.items())
    rows = "\n".join(
        f'[[rows]]\nsubject = "{sid}"\nage_band = "{band}"\ndata = ["{data_dir / sid}.csv"]'
        + ('\ndo = "fit, diagnose"' if sid in DIAGNOSED and only is None else "")
        for sid, (band, *_) in SUBJECTS.items() if only is None or sid in only)
    return f"""name = "synthetic"
groups = ["age_band"]

[defaults]
scene = "{YOUNG}"
lattice = "axi_tiny"
set = {{ {sets} }}
do = {do}
free = {FREE}
fit = {{ max_iter = 10 }}
diagnose = {{ candidates = ["second_maxwell", "sensor_drift"], top = 2, confirm = "linear", floor = false, max_iter = 6 }}

{rows}
"""


@pytest.fixture(scope="module")
def cohort_dir(tmp_path_factory):
    """The six measurements (one ensemble solve of the six truths) and the manifest."""
    from taichi_skin.forward import solve_members
    from taichi_skin.curves import synth_noise
    from taichi_skin.measurements import write_measurement
    from taichi_skin.scene import load_scene
    root = tmp_path_factory.mktemp("cohort")
    data = root / "data"
    data.mkdir()
    scene = load_scene(YOUNG, {**SHORT, "lattice.preset": "axi_tiny",
                               "solver.tolerance": 1e-8})
    members = _members()
    runs = solve_members(scene, list(members.values()))
    for k, (sid, run) in enumerate(zip(members, runs)):
        assert run.status == "ok"
        u = synth_noise(run.deflection_at(T), T, 0.5, seed=20 + k)
        write_measurement(data / f"{sid}.csv", T, u, meta={
            "subject": sid, "ramp_s": RAMP, "dwell_s": DWELL, "return_s": RETURN,
            "flux_nl_min": 20.0})
    (root / "cohort.toml").write_text(_manifest_text(data), encoding="utf-8")
    return root


@pytest.fixture(scope="module")
def first_run(cohort_dir):
    t0 = time.time()
    res = run_cohort(cohort_dir / "cohort.toml",
                     CohortOptions(out=cohort_dir / "out", workers=2, quiet=True))
    return res, time.time() - t0


def _row_json(out: Path, rid: str):
    from taichi_skin.cohort.rows import read_row
    return read_row(out / "rows", rid)


def test_manifest_rows_and_defaults(cohort_dir):
    m = read_manifest(cohort_dir / "cohort.toml")
    assert [r.row_id for r in m.rows] == list(SUBJECTS)
    r = m.rows[0]
    assert r.groups == {"age_band": "young"} and r.tasks == ("fit",)
    assert m.rows[2].tasks == ("fit", "diagnose")
    assert r.overrides["lattice.preset"] == "axi_tiny" and r.free == tuple(FREE)
    assert r.fit.max_iter == 10 and r.diagnose.candidates == ("second_maxwell", "sensor_drift")
    assert r.diagnose.confirm == "linear" and r.diagnose.floor is False
    assert Path(r.data[0]).is_file()


def test_manifest_csv_form(tmp_path):
    """The rows as a spreadsheet table; the header table in the TOML."""
    (tmp_path / "rows.csv").write_text(
        "subject,site,data,fit.max_iter,set.jet.flux_nl_min,do\n"
        "S01,forearm,a.csv;b.csv,7,18.5,\"compare,fit\"\n"
        "S02,cheek,c.csv,,,\n", encoding="utf-8")
    (tmp_path / "c.toml").write_text(
        f'groups = ["site"]\nrows_csv = "rows.csv"\n[defaults]\nscene = "{YOUNG}"\n'
        'free = ["HY.E_inf_MPa"]\n', encoding="utf-8")
    m = read_manifest(tmp_path / "c.toml")
    a, b = m.rows
    assert a.tasks == ("compare", "fit") and a.fit.max_iter == 7 and len(a.data) == 2
    assert a.overrides == {"jet.flux_nl_min": 18.5} and a.groups == {"site": "forearm"}
    assert b.tasks == ("fit",) and b.fit.max_iter == 20 and b.where.endswith("rows.csv:3")


@pytest.mark.parametrize("text, where, what", [
    ('[[rows]]\nsubject = "S1"\ndata = "a.csv"\nfree = ["HY.E_inf_MPa"]\nage = "x"\n',
     "c.toml:1", "age: unknown row key"),
    ('[[rows]]\nsubject = "S1"\ndata = "a.csv"\ndo = "fits"\n', "c.toml:1", "do: 'fits'"),
    ('[[rows]]\nsubject = "S 1"\ndata = "a.csv"\ndo = "compare"\n', "c.toml:1",
     "id: 'S 1' cannot name a folder"),
    ('[defaults]\ndo = "compare"\nscene = "young_in_vivo"\n[[rows]]\nsubject = "S1"\n'
     'data = "a.csv"\n\n[[rows]]\nsubject = "S1"\ndata = "b.csv"\n', "c.toml:8",
     "id: 'S1' repeats"),
    ('[[rows]]\nsubject = "S1"\ndata = "a.csv"\ndo = "compare"\n', "c.toml:1",
     "scene: None"),
    ('[[rows]]\nsubject = "S1"\nscene = "young_in_vivo"\ndata = "a.csv"\n'
     'free = "HY.E_inf_MPa"\nfit = {maxiter = 3}\n', "c.toml:1",
     "fit.maxiter: unknown option"),
    ('colour = 1\n', "c.toml", "colour: unknown key"),
])
def test_bad_manifest_is_one_line(tmp_path, text, where, what):
    (tmp_path / "c.toml").write_text(text, encoding="utf-8")
    with pytest.raises(ManifestError) as e:
        read_manifest(tmp_path / "c.toml")
    msg = str(e.value)
    assert "\n" not in msg and "allowed:" in msg and what in msg, msg
    assert msg.startswith(str(tmp_path / where)), msg


def test_first_run_completes_and_names_the_hidden_effects(first_run):
    res, wall = first_run
    assert res.ok and sorted(res.ran) == sorted(SUBJECTS) and not res.skipped, res.failed
    for sid in SUBJECTS:
        rec = _row_json(res.out, sid)
        assert rec.status == "ok", rec.message
        assert (res.out / "rows" / sid / "fit" / "fit.json").is_file()
        d = rec.summary.diagnosis
        assert (d is not None) == (sid in DIAGNOSED)
        if d is None:
            continue
        assert (res.out / "rows" / sid / "diagnose" / "report.md").is_file()
        if sid in HIDDEN:
            assert d.code == "missing_physics" and d.effect == "second_maxwell", d.text
            assert d.effect_values["E2_MPa"] > 0
        else:
            assert d.effect is None, d.text
    workers = {_row_json(res.out, sid).worker for sid in SUBJECTS}
    assert len(workers) == 2                      # both workers ran rows
    print(f"first run: 6 rows in {wall:.1f} s")


def test_rows_equal_the_same_fit_run_alone(first_run, cohort_dir):
    from taichi_skin.fit import FitOptions, fit
    from taichi_skin.scene import load_scene
    res, _ = first_run
    scene = load_scene(YOUNG, {**SHORT, "lattice.preset": "axi_tiny"})
    for sid in SUBJECTS:
        alone = fit(scene, [cohort_dir / "data" / f"{sid}.csv"], FREE,
                    options=FitOptions(max_iter=10))
        est = {e.name: e for e in _row_json(res.out, sid).summary.estimates}
        for name in FREE:
            assert est[name].value == pytest.approx(alone.values[name], rel=1e-6), (sid, name)
            assert est[name].std_error == pytest.approx(alone.std_error[name], rel=1e-4)


def test_cohort_table_and_report(first_run):
    res, _ = first_run
    with open(res.out / "cohort.csv", newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["row_id"] for r in rows] == list(SUBJECTS)
    for r in rows:
        assert r["status"] == "ok" and r["age_band"] == SUBJECTS[r["row_id"]][0]
        assert float(r["HY.E_inf_MPa"]) > 0 and float(r["se_HY.E_inf_MPa"]) > 0
        assert float(r["noise_um"]) == pytest.approx(0.5, rel=0.3)
        assert (r["diagnosed_effect"] == "second_maxwell") == (r["row_id"] in HIDDEN)
        assert (r["diagnosis_code"] != "") == (r["row_id"] in DIAGNOSED)
    # the elderly sets are stiffer in the hypodermis: the difference is found
    text = (res.out / "cohort.md").read_text(encoding="utf-8")
    line = next(ln for ln in text.splitlines() if ln.startswith("| HY.E_inf_MPa | age_band"))
    assert "elderly - young" in line
    for fig in ("parameters_by_group", "misfit", "effects_by_group", "differences"):
        assert (res.out / f"{fig}.png").stat().st_size > 5000, fig


def test_rerun_skips_every_row(first_run, cohort_dir):
    res0, _ = first_run
    before = {sid: (res0.out / "rows" / sid / "row.json").stat().st_mtime_ns for sid in SUBJECTS}
    res = run_cohort(cohort_dir / "cohort.toml", CohortOptions(out=res0.out, workers=2,
                                                               quiet=True))
    assert res.ran == [] and sorted(res.skipped) == sorted(SUBJECTS) and res.ok
    after = {sid: (res.out / "rows" / sid / "row.json").stat().st_mtime_ns for sid in SUBJECTS}
    assert after == before


def test_changed_data_reruns_that_row_only(first_run, cohort_dir):
    res0, _ = first_run
    path = cohort_dir / "data" / "Y2.csv"
    old_key = _row_json(res0.out, "Y2").key
    text = path.read_text(encoding="utf-8")
    path.write_text(text.replace('# subject = "Y2"', '# subject = "Y2"\n# notes = "re-read"'),
                    encoding="utf-8")
    res = run_cohort(cohort_dir / "cohort.toml", CohortOptions(out=res0.out, workers=2,
                                                               quiet=True))
    assert res.ran == ["Y2"] and len(res.skipped) == 5 and res.ok
    assert _row_json(res.out, "Y2").key != old_key


def test_corrupt_data_fails_its_row_only(first_run, cohort_dir):
    res0, _ = first_run
    path = cohort_dir / "data" / "E2.csv"
    original = path.read_text(encoding="utf-8")
    lines = original.splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.startswith("time_s")) + 40
    lines[k] = "3.14,abc"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    try:
        res = run_cohort(cohort_dir / "cohort.toml", CohortOptions(out=res0.out, workers=2,
                                                                   quiet=True))
        assert res.failed == ["E2"] and not res.ok and res.ran == []
        rec = _row_json(res.out, "E2")
        assert rec.status == "failed" and "\n" not in rec.message
        assert rec.message.startswith(f"{path}:{k + 1}:"), rec.message
        for sid in set(SUBJECTS) - {"E2"}:
            assert _row_json(res.out, sid).status == "ok"
        md = (res.out / "cohort.md").read_text(encoding="utf-8")
        assert f"- `E2`: {rec.message}" in md
        # the command line's exit status says so
        from taichi_skin.cli import main
        assert main(["cohort", str(cohort_dir / "cohort.toml"), "--out", str(res0.out),
                     "--workers", "1", "--quiet"]) == 1
    finally:
        path.write_text(original, encoding="utf-8")


def test_a_killed_worker_row_runs_again_elsewhere(cohort_dir, tmp_path):
    """The cohort goes to a running cluster (the `--scheduler` path); one worker is killed
    (SIGKILL) while it runs a row: Dask runs that row on another worker, all complete."""
    from taichi_skin.cohort.engine import Engine, EngineOptions
    man = tmp_path / "kill.toml"
    man.write_text(_manifest_text(cohort_dir / "data", do='["fit"]', only={"Y1", "Y3", "E1"}),
                   encoding="utf-8")
    killed = {}
    with Engine(EngineOptions(workers=2)) as eng:
        client = eng.client

        def kill_one():
            t_end = time.time() + 120
            while time.time() < t_end and not killed:
                busy = {w: ts for w, ts in client.processing().items() if ts}
                if busy:
                    time.sleep(1.0)                   # well inside the row (compile + fit)
                    addr = next(iter(busy))
                    pid = client.run(os.getpid, workers=[addr])[addr]
                    killed.update(addr=addr, pid=pid, tasks=list(busy[addr]))
                    os.kill(pid, signal.SIGKILL)
                    return
                time.sleep(0.2)

        th = threading.Thread(target=kill_one, daemon=True)
        th.start()
        res = run_cohort(man, CohortOptions(out=tmp_path / "out",
                                            scheduler=eng.cluster.scheduler_address,
                                            quiet=True))
        th.join(5)
    assert killed, "no row was running to kill"
    assert res.ok and sorted(res.ran) == ["E1", "Y1", "Y3"], [
        (r.row_id, r.message) for r in res.records if r and r.status != "ok"]
    lost = next(t for t in killed["tasks"])
    rid = lost.split("-")[1]
    rec = _row_json(res.out, rid)
    assert rec.status == "ok" and not rec.worker.endswith(f":{killed['pid']}")


def test_compare_exit_status_follows_its_verdict(cohort_dir, tmp_path):
    """The base model against Y3's data (a hidden second Maxwell branch): a systematic misfit
    exits 1; --exit-zero keeps the old status 0."""
    from taichi_skin.cli import main
    sets = [a for k, v in SHORT.items() for a in ("--set", f"{k}={str(v).lower()}")]
    args = ["compare", str(YOUNG), str(cohort_dir / "data" / "Y3.csv"), "--lattice",
            "axi_tiny", *sets, "--out", str(tmp_path / "c"), "--quiet"]
    assert main(args) == 1
    assert main(args + ["--exit-zero"]) == 0


def test_ctrl_c_leaves_only_whole_rows(cohort_dir, tmp_path):
    """SIGINT to `taichi-skin cohort` once a first row is written: exit 130, every row folder
    on disk whole (row.json, an ok record), no .partial left."""
    import subprocess
    import sys
    man = tmp_path / "int.toml"
    man.write_text(_manifest_text(cohort_dir / "data", only=set(SUBJECTS)), encoding="utf-8")
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "taichi_skin", "cohort", str(man), "--out",
                             str(out), "--workers", "2", "--quiet"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t_end = time.time() + 240
    while time.time() < t_end and not list((out / "rows").glob("*/row.json")):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted" in err
    done = [p.parent.name for p in (out / "rows").glob("*/row.json")]
    assert 1 <= len(done) < len(SUBJECTS)
    assert sorted(p.name for p in (out / "rows").iterdir()) == sorted(done)   # no .partial
    for rid in done:
        assert _row_json(out, rid).status == "ok"
        assert (out / "rows" / rid / "fit" / "fit.json").is_file()


def test_a_csv_file_is_a_manifest(tmp_path):
    """A CSV manifest: its header table in `# key = value` lines; a short row is named."""
    text = (f'# name = "sheet"\n# groups = ["sex"]\n# defaults = {{ scene = "{YOUNG}", '
            'free = "HY.E_inf_MPa", do = "all" }\n'
            "subject,sex,data,diagnose.candidates\n"
            "S01,f,a.csv,second_maxwell;valve_lag\n")
    (tmp_path / "m.csv").write_text(text, encoding="utf-8")
    m = read_manifest(tmp_path / "m.csv")
    assert m.name == "sheet" and m.group_columns == ("sex",)
    r = m.rows[0]
    assert r.tasks == ("compare", "fit", "diagnose") and r.groups == {"sex": "f"}
    assert r.diagnose.candidates == ("second_maxwell", "valve_lag")
    (tmp_path / "m.csv").write_text(text + "S02,m\n", encoding="utf-8")
    with pytest.raises(ManifestError, match=r"m\.csv:6: row: 2 fields, the header has 4"):
        read_manifest(tmp_path / "m.csv")

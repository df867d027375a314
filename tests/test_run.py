"""A whole run through the Python door (taichi_skin.run): the in vivo protocol (9.1 s ramp,
1 s dwell, 14 s return) on the tiny lattice with large fixed steps writes every output, the
skin sinks and recovers; a run that cannot converge fails loudly and keeps its record."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

import taichi_skin
from taichi_skin.records import DEFAULT_PROBE_NAMES
from taichi_skin.solver.relax import ConvergenceError

from conftest import YOUNG

pytestmark = pytest.mark.usefixtures("taichi_runtime")

# fixed (not adaptive) large steps: 13 ramp steps of 0.7 s, 2 dwell steps of 0.5 s, then
# 7 return steps of 2 s (LARGE_STEPS, see the xfail test) or a return growing geometrically
# from 0.25 s by 1.6 per step (GROWING_RETURN: 8 steps)
LARGE_STEPS = {"lattice.preset": "tiny", "schedule.adaptive": False, "schedule.dt_ramp_s": 0.7,
               "schedule.dt_dwell_s": 0.5, "schedule.dt_return_s": 2.0}
GROWING_RETURN = {**LARGE_STEPS, "schedule.return_growth": 1.6,
                  "schedule.dt_return_first_s": 0.25}
N_STEPS = 13 + 2 + 8
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PNGS = ["load.png", "deflection.png", "cycles.png", "uz_section_end_of_dwell.png",
        "uz_top_end_of_dwell.png"]


@pytest.fixture(scope="module")
def in_vivo_run(tmp_path_factory):
    scene = taichi_skin.load_scene(YOUNG, GROWING_RETURN)
    assert (scene.schedule.ramp_s, scene.schedule.dwell_s, scene.schedule.return_s) == \
        (9.1, 1.0, 14.0)
    out = tmp_path_factory.mktemp("run") / "young_in_vivo"
    res = taichi_skin.run(scene, out=out, quiet=True)
    return res, out


def read_csv(path):
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def test_run_writes_every_output(in_vivo_run):
    res, out = in_vivo_run
    assert res.status == "ok"
    assert res.info["outdir"] == str(out)
    for name in ["timeseries.csv", "summary.json", "fields.xdmf", "lattice.vtu", "lattice.npz",
                 *PNGS]:
        assert (out / name).is_file(), name
        assert (out / name).stat().st_size > 0, name
    for name in PNGS:
        assert (out / name).read_bytes()[:8] == PNG_MAGIC, name
    for label in ("end_of_ramp", "end_of_dwell", "end_of_return"):
        assert (out / "snapshots" / f"{label}.npz").is_file(), label
    # the time series: one row per step (and t = 0), the probe columns
    header, rows = read_csv(out / "timeseries.csv")
    for p in DEFAULT_PROBE_NAMES:
        for col in (f"uz_{p}_mm", f"deflection_{p}_mm", f"szz_{p}_Pa"):
            assert col in header, col
    assert len(rows) == len(res.time_s) == 1 + N_STEPS
    t = np.array([float(r[header.index("time_s")]) for r in rows])
    assert t[0] == 0.0 and t[-1] == pytest.approx(24.1)
    assert np.all(np.diff(t) > 0)
    d_csv = np.array([float(r[header.index("deflection_top_SC_mm")]) for r in rows])
    assert np.allclose(d_csv, res.deflection_m * 1e3, rtol=1e-6, atol=1e-12)
    assert {r[header.index("phase")] for r in rows} == {"ramp", "dwell", "return"}
    # the summary
    summ = json.loads((out / "summary.json").read_text())
    assert summ["status"] == "ok"
    assert summ["max_deflection_mm"] == pytest.approx(res.deflection_m.max() * 1e3, rel=1e-6)
    areas = summ["hysteresis_area_Pa_m"]
    assert set(areas) == set(DEFAULT_PROBE_NAMES)
    assert all(np.isfinite(v) for v in areas.values())
    assert areas["top_SC"] > 0                       # a creep cycle encloses a positive area
    assert summ["n_steps"] == len(rows)
    # the fields: the three snapshots (end of ramp, dwell, return) in the XDMF series
    import meshio
    with meshio.xdmf.TimeSeriesReader(out / "fields.xdmf") as reader:
        points, _ = reader.read_points_cells()
        assert points.shape[1] == 3 and len(points) > 0
        assert reader.num_steps == 3
        times = [reader.read_data(i)[0] for i in range(reader.num_steps)]
        t_last, point_data, cell_data = reader.read_data(2)
    assert times == pytest.approx([9.1, 10.1, 24.1])
    assert point_data["displacement_m"].shape == points.shape
    assert "sigma_zz_Pa" in cell_data


def test_run_sinks_and_recovers(in_vivo_run):
    """The deflection is positive (into the skin) under load and recovers to below 5 % of its
    maximum at the end of the 14 s free return (young: creep time about 0.4 s)."""
    res, _ = in_vivo_run
    d = res.deflection_m
    load = np.array(res.phase) != "return"
    assert np.all(d[1:][load[1:]] > 0)
    assert d.max() > 1e-4                            # tenths of a millimetre on the tiny lattice
    assert res.phase[int(np.argmax(d))] in ("ramp", "dwell")
    assert abs(d[-1]) < 0.05 * d.max()
    assert np.all(np.isfinite(res.probe_szz_Pa))


def test_failing_run_raises_and_keeps_its_record(tmp_path):
    """solver.max_iterations = 2: the first step cannot converge; taichi_skin.run raises
    ConvergenceError naming the step, the time and the residual, and the time series written so
    far and summary.json (status 'failed: ...') stay on disk."""
    scene = taichi_skin.load_scene(YOUNG, {**LARGE_STEPS, "solver.max_iterations": 2})
    out = tmp_path / "failed"
    with pytest.raises(ConvergenceError) as info:
        taichi_skin.run(scene, out=out, quiet=True)
    msg = str(info.value)
    assert "step 1" in msg
    assert "t = 0.7" in msg
    assert "residual" in msg
    assert "2 iterations" in msg
    header, rows = read_csv(out / "timeseries.csv")
    assert "deflection_top_SC_mm" in header
    assert len(rows) >= 1 and float(rows[0][0]) == 0.0
    summ = json.loads((out / "summary.json").read_text())
    assert summ["status"].startswith("failed")
    assert "step 1" in summ["status"]


def test_fixed_two_second_release_step_converges():
    """The in vivo protocol with 2 s fixed return steps converges: the fixed grid puts one
    short step (min(dt_dwell, dt_return / 10)) right after the release, where the whole load
    vanishes at once, then resumes the 2 s steps."""
    # 1200 iterations a step: more than the 900 that a 0.5 s release step needs
    scene = taichi_skin.load_scene(YOUNG, {**LARGE_STEPS, "solver.max_iterations": 1200})
    res = taichi_skin.run(scene, quiet=True, write=False)
    assert res.status == "ok"
    assert abs(res.deflection_m[-1]) < 0.05 * res.deflection_m.max()


def test_quiet_prints_the_summary_line_only(tmp_path):
    """--quiet: no Taichi banner or start-up line, no progress: the one summary line."""
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-m", "taichi_skin", "run", "young_in_vivo", "--lattice",
                        "axi_tiny", "--set", "schedule.return_s=1.0", "--quiet",
                        "--out", str(tmp_path / "q")], capture_output=True, text=True, timeout=300)
    lines = (p.stdout + p.stderr).strip().splitlines()
    assert p.returncode == 0, p.stderr
    assert len(lines) == 1 and lines[0].startswith("young_in_vivo: max deflection"), lines

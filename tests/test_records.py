"""records and render: hysteresis areas against the analytic ellipse, a Recorder round
trip on a fake 3x3x3 lattice, the pictures drawn from it, and a failed run's record."""

import json
import math
import subprocess
import sys
import warnings
from types import SimpleNamespace as NS

import numpy as np
import pytest

from taichi_skin import record_readers
from taichi_skin.record_readers import read_summary, read_timeseries
from taichi_skin.records import Recorder, cycle_gap, hysteresis_area

PROBES = ["top_SC", "mid_SC", "SC_VE", "VE_DE", "mid_DE", "DE_HY", "mid_HY"]
DEPTHS = [0.0, 0.005, 0.01, 0.11, 0.61, 1.11, 6.11]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------- cycles

@pytest.mark.parametrize("lag", [0.05, 0.3, 1.0])
def test_ellipse_area_is_pi_a_b_sin_lag(lag):
    A, B = 1.2e-3, 7.3e3                        # 1.2 mm, 7.3 kPa
    th = np.linspace(0.0, 2.0 * np.pi, 2000, endpoint=False)
    u, s = A * np.sin(th), B * np.sin(th + lag)  # stress leads, deflection lags (creep)
    exact = np.pi * A * B * np.sin(lag)
    assert hysteresis_area(u, s) == pytest.approx(exact, rel=1e-4)
    # a duplicated closing point changes nothing; traversing backwards flips the sign
    th1 = np.linspace(0.0, 2.0 * np.pi, 2000)
    assert hysteresis_area(A * np.sin(th1), B * np.sin(th1 + lag)) == pytest.approx(exact, rel=1e-4)
    assert hysteresis_area(u[::-1], s[::-1]) == pytest.approx(-exact, rel=1e-4)


def test_elastic_loop_has_zero_area():
    th = np.linspace(0.0, 2.0 * np.pi, 2000, endpoint=False)
    u = 1e-3 * np.sin(th)
    assert abs(hysteresis_area(u, 5e3 * u / 1e-3)) < 1e-12
    # a nonlinear elastic path, loaded then unloaded along itself
    d = np.concatenate([np.linspace(0, 1e-3, 500), np.linspace(1e-3, 0, 500)])
    assert abs(hysteresis_area(d, 7e3 * (d / 1e-3) ** 1.5)) < 1e-9


def test_creep_cycle_is_positive_and_gap():
    # load up to 7 kPa, creep at constant load, unload at once, recover at zero load
    d = np.concatenate([np.linspace(0, 1.0, 50), np.linspace(1.0, 1.4, 50),
                        np.linspace(1.4, 0.5, 2), np.linspace(0.5, 0.05, 50)]) * 1e-3
    s = np.concatenate([np.linspace(0, 7e3, 50), np.full(50, 7e3), [7e3, 0.0], np.zeros(50)])
    # the loop is the trapezoid (0,0)-(1,7)-(1.4,7)-(0.5,0) in (mm, kPa): (0.4+0.5)/2 * 7
    # kPa*mm = 3.15 J/m2, exact for a piecewise linear path; clockwise, so positive
    assert hysteresis_area(d, s) == pytest.approx(3.15, rel=1e-12)
    assert cycle_gap(d) == pytest.approx(0.05 / 1.4)
    assert cycle_gap(np.zeros(10)) == 0.0


# --------------------------------------------------------------------------- fake lattice

def fake_lattice(n=3, L=(15e-3, 15e-3, 11.11e-3)):
    """A structured n x n x n hexahedral grid, node id (i*(ny+1)+j)*(nz+1)+k, VTK order."""
    x = L[0] * (np.linspace(0, 1, n + 1) ** 2)
    y = L[1] * (np.linspace(0, 1, n + 1) ** 2)
    z = L[2] - L[2] * (np.linspace(1, 0, n + 1) ** 2)        # fine near the top
    nx = ny = nz = n
    I, J, K = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), np.arange(nz + 1), indexing="ij")
    points = np.stack([x[I], y[J], z[K]], axis=-1).reshape(-1, 3)

    def nid(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    ci, cj, ck = (a.ravel() for a in np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz),
                                                 indexing="ij"))
    hexes = np.stack([nid(ci, cj, ck), nid(ci + 1, cj, ck), nid(ci + 1, cj + 1, ck), nid(ci, cj + 1, ck),
                      nid(ci, cj, ck + 1), nid(ci + 1, cj, ck + 1), nid(ci + 1, cj + 1, ck + 1),
                      nid(ci, cj + 1, ck + 1)], axis=1)
    layer_of_row = np.arange(nz)[::-1]                         # top cell row = layer 0
    return NS(points=points, hexes=hexes, cell_layer_id=layer_of_row[ck], x_m=x, y_m=y, z_m=z)


def fake_scene(name="fake_scene"):
    return NS(name=name, probes=NS(names=list(PROBES), depth_mm=list(DEPTHS)),
              layers=[NS(name="SC", thickness_mm=0.01), NS(name="VE", thickness_mm=0.1),
                      NS(name="DE", thickness_mm=11.0)],
              schedule=NS(ramp_s=1.0, dwell_s=0.5, return_s=2.0))


def schedule_rows():
    """(t, phase, p0) of a small creep test: ramp 1 s, dwell 0.5 s, return 2 s."""
    rows = [(0.1 * i, "ramp", 7277.0 * 0.1 * i) for i in range(1, 11)]
    rows += [(1.0 + 0.05 * i, "dwell", 7277.0) for i in range(1, 11)]
    rows += [(1.5 + 0.1 * i, "return", 0.0) for i in range(1, 21)]
    return rows


def probe_state(t, p0):
    """A creep-like probe response: elastic part with p0, a lagging part that relaxes."""
    tau = 0.4
    lag = (1 - math.exp(-t / tau)) if t <= 1.5 else (1 - math.exp(-1.5 / tau)) * math.exp(-(t - 1.5) / tau)
    scale = np.array([1.0, 0.99, 0.98, 0.95, 0.8, 0.6, 0.2])
    d = (0.8e-3 * p0 / 7277.0 + 0.3e-3 * lag) * scale         # deflection, m
    return -d, -p0 * scale                                     # u_z, sigma_zz (signed)


def fields(lat, amp):
    p = lat.points
    r = np.hypot(p[:, 0], p[:, 1])
    u = np.zeros_like(p)
    u[:, 2] = -amp * np.exp(-(r / 5e-3) ** 2) * (p[:, 2] / p[:, 2].max())
    c = np.zeros((len(lat.hexes), 6))
    cz = p[lat.hexes].mean(axis=1)
    c[:, 2] = -7277.0 * np.exp(-(np.hypot(cz[:, 0], cz[:, 1]) / 5e-3) ** 2)
    c[:, 0] = c[:, 1] = 0.5 * c[:, 2]
    c[:, 3] = 1.0                                              # yz, to check the Voigt order
    return u, c


@pytest.fixture()
def recorded(tmp_path):
    out = tmp_path / "fake_scene"
    lat = fake_lattice()
    with Recorder(out, fake_scene(), lat, xdmf_data_format="XML") as rec:
        for it, (t, ph, p0) in enumerate(schedule_rows()):
            uz, szz = probe_state(t, p0)
            rec.step(t, ph, p0, uz, szz, 10 + it, 1e-7)
            if math.isclose(t, 1.0) or math.isclose(t, 1.5) or math.isclose(t, 3.5):
                u, c = fields(lat, -uz[0])
                rec.snapshot(t, {1.0: "end_ramp", 1.5: "end dwell", 3.5: "end_return"}[round(t, 1)], u, c)
        rec.close({"wall_time_s": 1.25, "lattice_nodes": len(lat.points), "versions": {"numpy": np.__version__}})
    return out, lat


# --------------------------------------------------------------------------- round trip

def test_recorder_writes_every_file(recorded):
    out, lat = recorded
    for f in ["timeseries.csv", "summary.json", "fields.xdmf", "lattice.npz", "lattice.vtu",
              "snapshots/end_ramp.npz", "snapshots/end_dwell.npz", "snapshots/end_return.npz"]:
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["time_s", "phase", "peak_pressure_Pa"]
    assert header[3:6] == ["uz_top_SC_mm", "deflection_top_SC_mm", "szz_top_SC_Pa"]
    assert header[-2:] == ["dr_iterations", "relative_residual"]
    assert len(header) == 3 + 3 * 7 + 2


def test_read_timeseries_values(recorded):
    out, _ = recorded
    ts = read_timeseries(out)
    rows = schedule_rows()
    assert ts["probe_names"] == PROBES
    assert ts["phase"] == [r[1] for r in rows]
    np.testing.assert_allclose(ts["time_s"], [r[0] for r in rows], rtol=1e-12)
    np.testing.assert_allclose(ts["peak_pressure_Pa"], [r[2] for r in rows], rtol=1e-12)
    uz = np.array([probe_state(t, p)[0] for t, _, p in rows])
    szz = np.array([probe_state(t, p)[1] for t, _, p in rows])
    for k, n in enumerate(PROBES):
        np.testing.assert_allclose(ts[f"uz_{n}_mm"], uz[:, k] * 1e3, rtol=1e-10, atol=1e-15)
        np.testing.assert_allclose(ts[f"deflection_{n}_mm"], -uz[:, k] * 1e3, rtol=1e-10, atol=1e-15)
        np.testing.assert_allclose(ts[f"szz_{n}_Pa"], szz[:, k], rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(ts["dr_iterations"], 10 + np.arange(len(rows)))


def test_summary_contents(recorded):
    out, _ = recorded
    s = read_summary(out)
    rows = schedule_rows()
    d_top = np.array([-probe_state(t, p)[0][0] for t, _, p in rows])
    assert s["status"] == "ok" and s["scene"] == "fake_scene"
    assert s["max_deflection_mm"] == pytest.approx(d_top.max() * 1e3)
    assert s["max_deflection_time_s"] == pytest.approx(rows[int(d_top.argmax())][0])
    assert s["end_of_dwell"]["time_s"] == pytest.approx(1.5)
    assert s["end_of_dwell"]["deflection_mm"] == pytest.approx(d_top[19] * 1e3)
    assert s["end_of_return"]["time_s"] == pytest.approx(3.5)
    assert s["end_of_return"]["deflection_mm"] == pytest.approx(d_top[-1] * 1e3)
    ts = read_timeseries(out)
    for n in PROBES:
        a = hysteresis_area(ts[f"deflection_{n}_mm"] * 1e-3, -ts[f"szz_{n}_Pa"])
        assert s["hysteresis_area_Pa_m"][n] == pytest.approx(a, rel=1e-9)
        assert s["hysteresis_area_Pa_m"][n] > 0
        assert 0.0 <= s["cycle_gap"][n] < 0.2
    dr = s["dr_iterations"]
    assert list(dr) == ["ramp", "dwell", "return"]
    assert dr["ramp"]["steps"] == 10 and dr["dwell"]["steps"] == 10 and dr["return"]["steps"] == 20
    assert dr["ramp"]["max_iterations"] == 19 and dr["ramp"]["mean_iterations"] == pytest.approx(14.5)
    assert dr["return"]["total_iterations"] == sum(range(30, 50))
    assert s["wall_time_s"] == 1.25 and s["lattice_nodes"] == 64
    assert [x["label"] for x in s["snapshots"]] == ["end_ramp", "end dwell", "end_return"]
    json.dumps(s, allow_nan=False)                            # strict JSON


def test_fields_xdmf_and_snapshots_read_back(recorded):
    out, lat = recorded
    meshio = pytest.importorskip("meshio")
    with meshio.xdmf.TimeSeriesReader(out / "fields.xdmf") as r:
        pts, cells = r.read_points_cells()
        np.testing.assert_allclose(pts, lat.points)
        assert cells[0].type == "hexahedron" and cells[0].data.shape == (27, 8)
        assert r.num_steps == 3
        t, pd, cd = r.read_data(1)
    assert t == pytest.approx(1.5)
    u, c = fields(lat, -probe_state(1.5, 7277.0)[0][0])
    np.testing.assert_allclose(pd["displacement_m"], u, rtol=1e-12, atol=1e-18)
    tens = cd["cauchy_Pa"][0].reshape(-1, 3, 3)
    np.testing.assert_allclose(tens[:, 2, 2], c[:, 2])
    np.testing.assert_allclose(tens[:, 1, 2], 1.0)            # yz
    np.testing.assert_allclose(tens[:, 2, 1], 1.0)
    np.testing.assert_allclose(cd["mean_stress_Pa"][0], c[:, :3].mean(axis=1))
    np.testing.assert_array_equal(cd["layer_id"][0], lat.cell_layer_id)
    snaps = record_readers.read_snapshots(out)
    assert [s["label"] for s in snaps] == ["end_ramp", "end dwell", "end_return"]
    np.testing.assert_allclose(snaps[1]["u_m"], u)
    lz = record_readers.read_lattice(out)
    np.testing.assert_array_equal(lz["hexes"], lat.hexes)
    np.testing.assert_allclose(lz["z_m"], lat.z_m)
    assert lz["probe_names"] == PROBES


def test_hdf_fields_beside_xdmf(tmp_path, monkeypatch):
    pytest.importorskip("h5py")
    meshio = pytest.importorskip("meshio")
    monkeypatch.chdir(tmp_path)                               # meshio would put the .h5 here
    out = tmp_path / "run"
    lat = fake_lattice()
    with Recorder(out, fake_scene(), lat, xdmf_data_format="HDF") as rec:
        rec.snapshot(0.5, "a", *fields(lat, 1e-3))
    assert (out / "fields.h5").is_file() and not (tmp_path / "fields.h5").exists()
    with meshio.xdmf.TimeSeriesReader(out / "fields.xdmf") as r:
        r.read_points_cells()
        t, pd, _ = r.read_data(0)
    np.testing.assert_allclose(pd["displacement_m"], fields(lat, 1e-3)[0])


# --------------------------------------------------------------------------- render

def test_render_outputs_writes_pngs(recorded):
    from taichi_skin.render import render_outputs

    out, _ = recorded
    with warnings.catch_warnings():
        warnings.simplefilter("error")                        # no picture may fail silently
        written = render_outputs(out)
    expected = ["load.png", "deflection.png", "cycles.png"]
    for stem in ["end_ramp", "end_dwell", "end_return"]:
        expected += [f"uz_section_{stem}.png", f"uz_top_{stem}.png", f"mean_stress_section_{stem}.png"]
    assert sorted(p.name for p in written) == sorted(expected)
    for name in expected:
        data = (out / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, name


def test_records_and_render_do_not_import_taichi():
    code = ("import sys, taichi_skin; before = 'taichi' in sys.modules; "
            "import taichi_skin.records, taichi_skin.render; "
            "assert before or 'taichi' not in sys.modules, 'records/render imported taichi'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# --------------------------------------------------------------------------- failure

def test_failed_run_leaves_a_readable_record(tmp_path):
    out = tmp_path / "failing"
    lat = fake_lattice()
    with pytest.raises(RuntimeError, match="diverged"):
        with Recorder(out, fake_scene("failing"), lat, xdmf_data_format="XML") as rec:
            for t, ph, p0 in schedule_rows()[:5]:
                rec.step(t, ph, p0, *probe_state(t, p0), 42, 1e-3)
            rec.snapshot(0.5, "mid_ramp", *fields(lat, 1e-4))
            raise RuntimeError("dynamic relaxation diverged at t = 0.5 s")
    ts = read_timeseries(out)
    assert len(ts["time_s"]) == 5 and ts["phase"] == ["ramp"] * 5
    s = read_summary(out)
    assert s["status"].startswith("failed:") and "diverged" in s["status"]
    assert s["n_steps"] == 5 and s["end_of_dwell"] is None
    assert (out / "fields.xdmf").is_file() and (out / "snapshots" / "mid_ramp.npz").is_file()


def test_explicit_failure_status_and_partial_render(tmp_path):
    from taichi_skin.render import render_outputs

    out = tmp_path / "partial"
    rec = Recorder(out, fake_scene(), fake_lattice(), formats=("csv", "json"))
    for t, ph, p0 in schedule_rows()[:3]:
        rec.step(t, ph, p0, *probe_state(t, p0), 5, 1e-8)
    # render works while the run is going (no summary yet) ...
    assert {p.name for p in render_outputs(out)} == {"load.png", "deflection.png", "cycles.png"}
    rec.close({"wall_time_s": 0.1}, status="failed: out of time")
    assert read_summary(out)["status"] == "failed: out of time"
    assert not (out / "fields.xdmf").exists()
    with pytest.raises(ValueError, match="expected 7 probe values"):
        with Recorder(tmp_path / "bad", fake_scene(), fake_lattice(), formats=("csv", "json")) as bad:
            bad.step(0.0, "ramp", 0.0, [0.0] * 3, [0.0] * 7, 0, 0)
    assert read_summary(tmp_path / "bad")["status"].startswith("failed: ValueError")


def test_render_survives_a_nan_field(tmp_path):
    from taichi_skin.render import render_outputs

    out = tmp_path / "nan"
    lat = fake_lattice()
    with Recorder(out, fake_scene(), lat, formats=("csv", "json")) as rec:
        for t, ph, p0 in schedule_rows()[:4]:
            rec.step(t, ph, p0, *probe_state(t, p0), 5, 1e-8)
        u, c = fields(lat, 1e-3)
        rec.snapshot(0.4, "diverged", np.full_like(u, np.nan), np.full_like(c, np.nan))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        names = {p.name for p in render_outputs(out)}
    assert {"load.png", "deflection.png", "cycles.png"} <= names

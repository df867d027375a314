"""Misfit metrics, the residual structure test and the comparison plots."""
import json

import numpy as np
import pytest

from taichi_skin.compare import (estimate_noise, metrics, phase_of, plot_compare,
                                 structure_test, write_metrics)
from taichi_skin.curves import synth_noise
from taichi_skin.measurements import Protocol

PROTOCOL = Protocol(9.1, 1.0, 14.0, 20.0)
T = np.arange(0.0, 24.1 + 1e-9, 0.01)  # 100 Hz over the in vivo protocol


def creep(t):
    """Creep-like model curve (m): quadratic load ramp, creep, dwell, partial instant recovery."""
    load = np.clip(t / 9.1, 0.0, 1.0) ** 2
    u = 0.8e-3 * load + 0.25e-3 * load * (1.0 - np.exp(-np.clip(t, 0, None) / 2.5))
    off = t >= 10.1
    u[off] = 0.25e-3 * (1 - np.exp(-10.1 / 2.5)) * np.exp(-(t[off] - 10.1) / 2.0)
    return u


def test_phase_of():
    ph = phase_of([-0.5, 0.0, 9.0, 9.1, 10.0, 10.1, 24.0], PROTOCOL)
    assert list(ph) == ["ramp", "ramp", "ramp", "dwell", "dwell", "return", "return"]
    assert list(phase_of([9.5], {"ramp_s": 9.1, "dwell_s": 1.0})) == ["dwell"]


def test_metrics_exact_data_zero_errors():
    u = creep(T)
    m = metrics(T, u, u, PROTOCOL)
    assert m["rmse"] == 0 and m["nrmse"] == 0 and m["max_abs_error"] == 0
    assert m["e_rel"] == 0 and m["chi2_per_point"] == 0
    assert all(v == 0 for v in m["rmse_phase"].values())
    assert m["n_phase"] == {"ramp": 910, "dwell": 100, "return": 1401}


def test_metrics_offset_and_sigma():
    u = creep(T)
    m = metrics(T, u + 1e-6, u, PROTOCOL, sigma=np.full(T.size, 0.5e-6))
    assert m["rmse"] == pytest.approx(1e-6) and m["max_abs_error"] == pytest.approx(1e-6)
    assert m["chi2_per_point"] == pytest.approx(4.0)
    assert m["e_rel"] == pytest.approx(T.size * 1e-6 / np.sum(u + 1e-6))
    assert m["noise"] == pytest.approx(0.5e-6) and "sigma" in m["noise_source"]


def test_noise_estimator_recovers_half_micron():
    for seed in range(5):
        data = synth_noise(creep(T), T, 0.5, seed=seed)
        assert estimate_noise(data) * 1e6 == pytest.approx(0.5, rel=0.15)
        m = metrics(T, data, creep(T), PROTOCOL)
        assert m["noise"] * 1e6 == pytest.approx(0.5, rel=0.15)
        assert "second differences" in m["noise_source"]
        assert m["chi2_per_point"] == pytest.approx(1.0, rel=0.3)


def test_white_noise_is_consistent_with_noise():
    ph = phase_of(T, PROTOCOL)
    verdicts = [structure_test(synth_noise(np.zeros_like(T), T, 0.5, seed=s), T, ph)["verdict"]
                for s in range(20)]
    assert sum(v == "consistent with noise" for v in verdicts) >= 19, verdicts


def test_structured_residual_is_systematic():
    ph = phase_of(T, PROTOCOL)
    # a smooth 3 um misfit concentrated in the dwell and early return, plus the laser noise
    smooth = 3e-6 * np.exp(-((T - 10.5) / 1.5) ** 2)
    r = synth_noise(smooth, T, 0.5, seed=4)
    s = structure_test(r, T, ph)
    assert s["verdict"].startswith("systematic misfit")
    assert s["verdict"] in ("systematic misfit, strongest in the dwell phase",)
    assert s["lag1_autocorr"] > 0.5 and s["ljung_box_p"] < 1e-6 and abs(s["runs_z"]) > 2.58
    assert s["peak_time_s"] == pytest.approx(10.5, abs=0.5)


def test_structured_sine_residual_without_phase():
    r = synth_noise(3e-6 * np.sin(2 * np.pi * T / 8.0), T, 0.5, seed=5)
    assert structure_test(r)["verdict"] == "systematic misfit"


def test_plot_and_write_metrics(tmp_path):
    model = creep(T)
    data = synth_noise(model * 1.01, T, 0.5, seed=2)
    paths = plot_compare(tmp_path, T, data, model, PROTOCOL, "young, 1 s dwell")
    for p in paths:
        assert p.name in ("overlay.png", "residual.png")
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    m = metrics(T, data, model, PROTOCOL)
    s = structure_test(data - model, T, phase_of(T, PROTOCOL))
    js, md = write_metrics(tmp_path, m, s)
    loaded = json.loads(js.read_text())
    assert loaded["metrics"]["rmse"] == pytest.approx(m["rmse"])
    assert loaded["structure"]["verdict"] == s["verdict"]
    assert s["verdict"] in md.read_text()


def test_without_protocol(tmp_path):
    u = creep(T)
    m = metrics(T, u + 1e-6, u, None)
    assert m["rmse_phase"] == {} and m["rmse"] == pytest.approx(1e-6)
    assert len(plot_compare(tmp_path, T, u + 1e-6, u, None, "no protocol")) == 2


def test_periodic_part_found_at_its_frequency_and_not_in_noise_or_creep():
    """The least-squares periodogram of a misfit: a 0.3 um pulse at 1.2 Hz under 0.5 um of
    white noise is found (frequency, amplitude); white noise alone, a creep-like misfit and a
    breathing wave with under 3 cycles in the record are not called periodic."""
    from taichi_skin.compare import periodic_part
    rng = np.random.default_rng(3)
    t = np.round(np.arange(0.0, 6.0 + 1e-9, 0.01), 10)
    s = 0.5e-6
    noise = lambda: s * rng.standard_normal(t.size)  # noqa: E731
    p = periodic_part(t, 0.3e-6 * np.sin(2 * np.pi * 1.2 * t + 1.0) + noise(), s)
    assert p is not None and p["frequency_hz"] == pytest.approx(1.2, abs=0.01)
    assert p["amplitude_m"] == pytest.approx(0.3e-6, rel=0.25)
    assert all(periodic_part(t, noise(), s) is None for _ in range(10))
    creep = 2e-6 * np.exp(-((t - 2.0) / 0.5) ** 2) + 1e-6 * (t > 3) * np.exp(-(t - 3.0))
    assert periodic_part(t, creep + noise(), s) is None
    assert periodic_part(t, 2e-6 * np.sin(2 * np.pi * 0.3 * t) + noise(), s) is None

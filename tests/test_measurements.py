"""Measurement format: malformed files fail with one clear line; good files round-trip."""
from pathlib import Path

import numpy as np
import pytest

from taichi_skin.curves import detect_onset, resample_model, synth_noise
from taichi_skin.measurements import (MeasurementError, Measurement, Protocol, read_measurement,
                                      read_measurements, write_measurement)

DATA = Path(__file__).parent / "data" / "measurements"
GOOD = "time_s,deflection_mm\n0.0,0.0\n0.5,0.1\n1.0,0.2\n"
PROTO = "# ramp_s = 0.5\n# dwell_s = 0.25\n# return_s = 0.25\n"

# (id, file text, sidecar text or None, fragments the message must contain)
MALFORMED = [
    ("missing_required", "time_s\n0\n1\n", None, ["column 'deflection_mm'", "missing required"]),
    ("unknown_column", "time_s,deflection_mm,temp_C\n0,0,20\n1,1,20\n", None,
     ["column 'temp_C'", "unknown column", "time_s, deflection_mm"]),
    ("no_unit_time", "time,deflection_mm\n0,0\n1,1\n", None,
     ["column 'time'", "units must be in the header, e.g. time_s"]),
    ("no_unit_deflection", "time_s,deflection\n0,0\n1,1\n", None,
     ["column 'deflection'", "deflection_mm"]),
    ("wrong_unit", "time_ms,deflection_mm\n0,0\n1,1\n", None, ["column 'time_ms'", "time_s"]),
    ("duplicate_column", "time_s,deflection_mm,deflection_mm\n0,0,0\n1,1,1\n", None,
     ["column 'deflection_mm'", "duplicate"]),
    ("non_numeric", "time_s,deflection_mm\n0,0\n0.5,abc\n1,0.2\n", None,
     [":3:", "column 'deflection_mm'", "'abc'"]),
    ("empty_value", "time_s,deflection_mm\n0,0\n0.5,\n1,0.2\n", None, [":3:", "deflection_mm", "empty value"]),
    ("nan", "time_s,deflection_mm\n0,0\n0.5,nan\n1,0.2\n", None, [":3:", "not finite"]),
    ("inf", "time_s,deflection_mm\n0,0\n0.5,0.1\n1,inf\n", None, [":4:", "not finite"]),
    ("duplicate_time", "time_s,deflection_mm\n0,0\n0.5,0.1\n0.5,0.2\n", None,
     [":4:", "column 'time_s'", "duplicate time"]),
    ("time_backwards", "time_s,deflection_mm\n0,0\n0.5,0.1\n0.4,0.2\n", None,
     [":4:", "column 'time_s'", "backwards"]),
    ("empty_file", "", None, ["empty"]),
    ("comments_only", "# subject = \"S01\"\n", None, ["empty"]),
    ("header_only", "time_s,deflection_mm\n", None, [":1:", "no data rows"]),
    ("one_row", "time_s,deflection_mm\n0,0\n", None, ["only 1 data row", "at least 2"]),
    ("wrong_field_count", "time_s,deflection_mm\n0,0\n0.5,0.1,7\n1,0.2\n", None,
     [":3:", "row", "3 fields"]),
    ("flux_and_pressure", "time_s,deflection_mm,flux_nl_min,pressure_Pa\n0,0,0,0\n1,1,1,1\n",
     None, ["column 'pressure_Pa'", "both"]),
    ("negative_sigma", "time_s,deflection_mm,sigma_mm\n0,0,0.001\n1,1,-0.001\n", None,
     [":3:", "column 'sigma_mm'", "> 0"]),
    ("negative_flux", "time_s,deflection_mm,flux_nl_min\n0,0,-0.5\n1,1,1\n", None,
     [":2:", "column 'flux_nl_min'", "negative flux"]),
    ("negative_flux_meta", "# flux_nl_min = -20.0\n" + GOOD, None,
     [":1:", "key 'flux_nl_min'", "negative flux"]),
    ("unknown_meta_key", "# operator = \"me\"\n" + GOOD, None,
     [":1:", "key 'operator'", "unknown metadata key", "subject"]),
    ("unquoted_meta_string", "# subject = S01\n" + GOOD, None,
     [":1:", "key 'subject'", "quoted"]),
    ("protocol_too_long", "# ramp_s = 9.1\n# dwell_s = 1.0\n# return_s = 14.0\n" + GOOD, None,
     [":3:", "key 'return_s'", "ends after the record"]),
    ("protocol_incomplete", "# ramp_s = 0.5\n# dwell_s = 0.5\n" + GOOD, None,
     ["key 'return_s'", "incomplete"]),
    ("no_header", "0,0\n1,1\n", None, [":1:", "header"]),
    ("semicolons", "time_s;deflection_mm\n0;0\n1;1\n", None, [":1:", "comma-separated"]),
    ("comment_after_header", "time_s,deflection_mm\n0,0\n# subject = \"x\"\n1,1\n", None,
     [":3:", "before the header"]),
    ("sidecar_unknown_key", GOOD, 'subject = "S01"\nlaser = "LK-G82"\n',
     ["sidecar_unknown_key.toml", ":2:", "key 'laser'", "unknown metadata key"]),
    ("sidecar_contradicts", '# subject = "A"\n' + GOOD, 'subject = "B"\n',
     ["sidecar_contradicts.toml", "key 'subject'", "contradicts"]),
]


@pytest.mark.parametrize("name,text,sidecar,fragments", MALFORMED, ids=[c[0] for c in MALFORMED])
def test_malformed_file_fails_with_one_line(tmp_path, name, text, sidecar, fragments):
    path = tmp_path / f"{name}.csv"
    path.write_text(text)
    if sidecar is not None:
        (tmp_path / f"{name}.toml").write_text(sidecar)
    with pytest.raises(MeasurementError) as err:
        read_measurement(path)
    msg = str(err.value)
    assert "\n" not in msg
    assert f"{name}.csv" in msg or f"{name}.toml" in msg
    assert "allowed:" in msg
    for frag in fragments:
        assert frag in msg, (frag, msg)


def test_at_least_twelve_malformed_cases():
    assert len(MALFORMED) >= 12


def test_record_longer_than_protocol_only_warns(tmp_path):
    path = tmp_path / "long.csv"
    path.write_text("# ramp_s = 0.5\n# dwell_s = 0.1\n# return_s = 0.1\n"
                    + GOOD + "1.5,0.1\n2.0,0.0\n")
    with pytest.warns(UserWarning, match="after the end of the protocol"):
        m = read_measurement(path)
    assert m.time_s.size == 5  # nothing dropped


def test_write_read_round_trip(tmp_path):
    t = np.linspace(0.0, 24.1, 242)
    u = 1e-3 * np.sin(t / 8.0) ** 2
    flux = np.clip(t / 9.1, 0, 1) * 20.0
    sigma = np.full(t.size, 0.5e-6)
    meta = {"subject": 'S "7"', "site": "forearm", "ramp_s": 9.1, "dwell_s": 1.0,
            "return_s": 14.0, "flux_nl_min": 20.0, "notes": "round trip"}
    path = write_measurement(tmp_path / "sub" / "rt.csv", t, u, meta=meta, flux_nl_min=flux,
                             sigma_m=sigma)
    m = read_measurement(path)
    assert m.name == "rt" and m.meta == meta
    assert m.protocol == Protocol(9.1, 1.0, 14.0, 20.0)
    np.testing.assert_allclose(m.time_s, t, rtol=1e-11)
    np.testing.assert_allclose(m.deflection_m, u, rtol=1e-10, atol=1e-18)
    np.testing.assert_allclose(m.flux_nl_min, flux, rtol=1e-11)
    np.testing.assert_allclose(m.sigma_m, sigma, rtol=1e-11)
    assert m.pressure_Pa is None


def test_write_rejects_unknown_meta_key(tmp_path):
    with pytest.raises(MeasurementError, match="key 'operator'"):
        write_measurement(tmp_path / "x.csv", [0, 1], [0, 1e-3], meta={"operator": "me"})


def test_metadata_from_header():
    m = read_measurement(DATA / "header_meta.csv")
    assert m.meta["subject"] == "S01" and m.meta["site"] == "forearm, volar"
    assert m.protocol == Protocol(2.0, 1.0, 3.0, 20.0)
    assert m.flux_nl_min is not None and m.sigma_m is not None
    assert m.deflection_m.max() == pytest.approx(1.0375e-3)  # mm in the file, m here


def test_metadata_from_sidecar():
    m = read_measurement(DATA / "sidecar_meta.csv")
    assert m.meta["subject"] == "S02"
    assert m.protocol == Protocol(2.0, 1.0, 3.0, 20.0)
    assert m.flux_nl_min is None and m.sigma_m is None


def test_read_measurements_directory():
    ms = read_measurements(DATA)
    assert [m.name for m in ms] == ["header_meta", "sidecar_meta"]


def _creep_curve(t, t0, ramp=9.1, dwell=1.0):
    """Creep-like deflection (m) under a linear flux ramp from t0: pressure ~ flux^2."""
    s = np.clip(t - t0, 0.0, None)
    load = np.clip(s / ramp, 0.0, 1.0) ** 2
    u = 0.8e-3 * load + 0.2e-3 * load * (1.0 - np.exp(-s / 2.0))
    off = s >= ramp + dwell
    u[off] = 0.2e-3 * (1 - np.exp(-(ramp + dwell) / 2.0)) * np.exp(-(s[off] - ramp - dwell) / 2.0)
    return u


def test_onset_from_deflection_of_shifted_curve():
    t = np.arange(0.0, 25.0, 0.01)
    u = synth_noise(_creep_curve(t, 0.37), t, 0.5, seed=3)
    shift, sentence = detect_onset(Measurement("shifted", "shifted.csv", t, u))
    assert shift == pytest.approx(0.37, abs=0.03)
    assert "deflection" in sentence and "not applied" in sentence


def test_onset_from_flux_column():
    t = np.arange(0.0, 25.0, 0.01)
    flux = np.where(t < 0.37 + 10.1, np.clip((t - 0.37) / 9.1, 0, 1) * 20.0, 0.0)
    m = Measurement("f", "f.csv", t, _creep_curve(t, 0.37), flux_nl_min=flux)
    shift, sentence = detect_onset(m)
    assert shift == pytest.approx(0.37, abs=0.005)
    assert "flux_nl_min" in sentence


def test_onset_not_applied():
    t = np.arange(0.0, 25.0, 0.01)
    u = _creep_curve(t, 0.5)
    m = Measurement("n", "n.csv", t.copy(), u.copy())
    detect_onset(m)
    np.testing.assert_array_equal(m.time_s, t)


def test_synth_noise_level_and_drift():
    t = np.arange(0.0, 20.0, 0.01)
    clean = np.zeros_like(t)
    noisy = synth_noise(clean, t, 0.5, seed=1)
    assert np.std(noisy) * 1e6 == pytest.approx(0.5, rel=0.05)
    drift = synth_noise(clean, t, 0.0, drift_um_per_s=2.0)
    assert drift[-1] * 1e6 == pytest.approx(2.0 * t[-1])
    np.testing.assert_array_equal(synth_noise(clean, t, 0.5, seed=1), noisy)
    # AR(1) laser noise: the same std, the asked lag-1 correlation; white at corr = 0
    ar = synth_noise(clean, t, 0.5, seed=1, corr=0.6) * 1e6
    assert np.std(ar) == pytest.approx(0.5, rel=0.1)
    assert np.corrcoef(ar[1:], ar[:-1])[0, 1] == pytest.approx(0.6, abs=0.05)
    np.testing.assert_array_equal(synth_noise(clean, t, 0.5, seed=1, corr=0.0), noisy)
    with pytest.raises(ValueError, match="allowed 0 <= corr < 1"):
        synth_noise(clean, t, 0.5, corr=1.0)


def test_resample_model():
    mt = np.linspace(0, 10, 11)
    out = resample_model(mt, 2 * mt, [0.5, 9.5])
    np.testing.assert_allclose(out, [1.0, 19.0])
    with pytest.raises(ValueError, match="covers"):
        resample_model(mt, mt, [-0.1, 5.0])
    with pytest.raises(ValueError, match="covers"):
        resample_model(mt, mt, [5.0, 10.5])


def test_cubic_read_of_long_steps_keeps_the_kink_and_the_jump():
    """A creep curve on adaptive-like steps (quadratic ramp, a dwell relaxing with tau on the
    stepper's ladder, a jump at the release, a relaxing return), read at 100 Hz: the phase-wise
    monotone cubic is several times closer to the true curve than straight lines, the jump is
    read linearly, and on the paper's 1 s return steps (the whole relaxation inside one step)
    it does not overshoot the step values."""
    from taichi_skin.curves import smooth_segments
    tau, ramp = 0.15, 2.0

    def true(t, rel):
        t = np.asarray(t, float)
        return np.where(t <= ramp, (t / ramp) ** 2,
                        np.where(t <= rel, 1.0 + 0.3 * (1 - np.exp(-(t - ramp) / tau)),
                                 0.4 * np.exp(-(t - rel) / tau)))
    dwell = ramp + np.cumsum([0.075, 0.072, 0.08, 0.097, 0.122, 0.164, 0.226, 0.164])
    rel = dwell[-1]
    mt = np.r_[np.linspace(0, ramp, 9), dwell, rel + 0.001,
               rel + 0.001 + np.cumsum(0.01 * 1.4 ** np.arange(12))]
    ph = ["ramp"] * 9 + ["dwell"] * 8 + ["return"] * 13
    assert smooth_segments(ph) == [(0, 8), (8, 16), (17, 29)]
    T = np.arange(0, mt[-1], 0.01)
    lin = resample_model(mt, true(mt, rel), T)
    cub = resample_model(mt, true(mt, rel), T, ph)
    jump = (T > rel) & (T < rel + 0.001)
    err = lambda u: np.abs(u - true(T, rel))[~jump].max()
    assert err(cub) < 0.25 * err(lin)
    np.testing.assert_allclose(cub[jump], lin[jump])          # linear across the release only
    # the paper's fixed return steps: 0.001 s, then 1 s each
    mt = np.r_[0.0, 1.0, 2.0, rel, rel + 0.001, rel + 1.001, rel + 2.001, rel + 3.001]
    ph = ["ramp"] * 3 + ["dwell", "return", "return", "return", "return"]
    u = true(mt, rel)
    T = np.linspace(rel + 0.001, mt[-1], 500)
    read = resample_model(mt, u, T, ph)
    assert np.all(np.diff(read) <= 1e-15) and read.min() >= u[-1] - 1e-15
    with pytest.raises(ValueError, match="phases"):
        resample_model(mt, u, T, ph[:-1])


def test_write_rejects_bad_data_and_leaves_no_file(tmp_path):
    path = tmp_path / "bad.csv"
    with pytest.raises(MeasurementError, match="column 'time_s'"):
        write_measurement(path, [0.0, 0.0], [0.0, 1e-3])
    assert not path.exists()


# ---------------------------------------------------------------- isolated laser spikes
T6 = np.round(np.arange(0.0, 6.0 + 1e-9, 0.01), 10)


def _creep(t, lag_s=0.0):
    """A creep-like record: 2 s ramp, 1 s dwell, a release at 3 s (optionally through a
    first-order lag: a sharp but monotone transient), recovery with 0.3 s and 3 s parts."""
    u = np.where(t < 2, 1e-3 * (t / 2) ** 1.3, 1e-3 * (1 + 0.03 * (t - 2)))
    x = np.maximum(t - 3, 0)
    drop = 1.0 - np.exp(-x / lag_s) if lag_s else (t >= 3).astype(float)
    rec = 0.4e-3 * np.exp(-x / 0.3) + 0.2e-3 * np.exp(-x / 3)
    return np.where(t >= 3, u * (1 - drop) + rec * drop, u)


def test_no_spikes_in_clean_records():
    """Noise-free, white (0.2-2 um), AR(1) (lag-1 0.6, 0.9), quantised to 1 um, a pulse, a
    valve-lagged release, 1 kHz sampling: nothing is taken for a spike."""
    from taichi_skin.spikes import find_spikes
    t1k = np.round(np.arange(0.0, 6.0 + 1e-9, 0.001), 10)
    cases = [("noise-free", T6, _creep(T6)), ("noise-free lag", T6, _creep(T6, 0.03))]
    for seed in range(5):
        for noise, corr in ((0.2, 0), (0.5, 0), (2.0, 0), (0.5, 0.6), (0.5, 0.9)):
            cases.append((f"{noise} um corr {corr}", T6,
                          synth_noise(_creep(T6), T6, noise, 0.0, seed, corr=corr)))
        y = synth_noise(_creep(T6, 0.03), T6, 0.5, 0.0, seed)
        cases += [("lag", T6, y), ("quantised", T6, np.round(y / 1e-6) * 1e-6),
                  ("pulse", T6, y + 1.5e-6 * np.sin(2 * np.pi * 1.1 * T6)),
                  ("1 kHz", t1k, synth_noise(_creep(t1k), t1k, 0.5, 0.0, seed))]
    for what, t, u in cases:
        mask, thr = find_spikes(u, t)
        assert not mask.any(), (what, t[mask])
        assert np.isfinite(thr) and thr > 0


def test_spikes_found_features_kept():
    """Runs of 1-3 samples, up or down, on the ramp, the dwell and the return are found; a
    decaying ringing after the release and a 10-sample dropout are features, not spikes."""
    from taichi_skin.spikes import find_spikes
    y = synth_noise(_creep(T6), T6, 0.5, 0.0, 3)
    where = {50: 1, 120: 2, 250: 1, 330: 3, 420: 1, 560: 2}       # first sample: run length
    spiked = y.copy()
    for k, (i, n) in enumerate(where.items()):
        spiked[i:i + n] += (-1) ** k * 20e-6
    mask, thr = find_spikes(spiked, T6)
    expect = np.zeros(T6.size, bool)
    for i, n in where.items():
        expect[i:i + n] = True
    assert np.array_equal(mask, expect), (T6[mask], T6[expect])
    assert 5e-6 < thr < 8e-6                                       # 12 sigma of 0.5 um
    ring = y.copy()
    k = np.arange(20)
    ring[301:321] += 20e-6 * (-1.0) ** k * np.exp(-k / 8)
    drop = y.copy()
    drop[400:410] = 0.0
    for what, u in (("ringing", ring), ("dropout", drop)):
        assert not find_spikes(u, T6)[0].any(), what


def test_spikes_close_together_are_found():
    """Two spikes 10-12 samples apart, of the same or opposite signs (blind trial seed 41 #0:
    a 3-sample run of -74 um and, 10 samples on, a single sample of -43 um, both kept before
    as a 'cluster', which spoiled the fit), are found; the ringing beside them is kept
    (test_spikes_found_features_kept)."""
    from taichi_skin.spikes import find_spikes
    for seed, (gap, signs) in enumerate([(10, (-1, -1)), (11, (1, -1)), (12, (-1, 1))]):
        u = synth_noise(_creep(T6), T6, 0.5, 0.0, seed)
        u[61:64] += signs[0] * 30e-6
        u[63 + gap] += signs[1] * 20e-6
        expect = np.zeros(T6.size, bool)
        expect[61:64] = expect[63 + gap] = True
        mask, _ = find_spikes(u, T6)
        assert np.array_equal(mask, expect), (gap, signs, T6[mask ^ expect])


def test_spikes_on_a_steep_slope_are_found():
    """Runs of 2-3 samples of 15 um (30 sigma) at the steep end of the ramp and in the fast
    recovery after a lagged release (0.12 and 0.3 s after it, past the 30 ms bend), in the
    direction the curve moves: monotone there, so the running median alone passes them (the
    detector before the chord test missed all four). Found, five noise draws; the lagged
    release beside them is not marked."""
    from taichi_skin.spikes import find_spikes
    where = {170: (3, 1), 190: (2, 1), 312: (2, -1), 330: (3, -1)}   # run length, sign
    for seed in range(5):
        u = synth_noise(_creep(T6, 0.03), T6, 0.5, 0.0, seed)
        expect = np.zeros(T6.size, bool)
        for i, (n, sign) in where.items():
            u[i:i + n] += sign * 15e-6
            expect[i:i + n] = True
        mask, _ = find_spikes(u, T6)
        assert np.array_equal(mask, expect), (seed, T6[mask ^ expect])


def test_screen_spikes_drops_lists_and_keeps(tmp_path):
    """screen_spikes leaves the spikes out of every column and lists them; drop=False keeps
    them listed; a screened record is not screened again; a CSV is screened when read."""
    from taichi_skin.spikes import screen_spikes, spikes_words
    y = synth_noise(_creep(T6), T6, 0.5, 0.0, 4)
    y[[100, 400]] += [30e-6, -25e-6]
    m = Measurement("s", "<s>", T6.copy(), y, flux_nl_min=np.full(T6.size, 5.0),
                    sigma_m=np.full(T6.size, 0.5e-6), protocol=Protocol(2, 1, 3, 5.0))
    c = screen_spikes(m)
    assert c.time_s.size == T6.size - 2 and c.sigma_m.size == c.flux_nl_min.size == c.time_s.size
    assert np.allclose(c.spikes["time_s"], [1.0, 4.0]) and c.spikes["dropped"]
    assert 1.0 not in c.time_s and c.protocol is m.protocol
    assert screen_spikes(c) is c
    words = spikes_words(c)
    assert "2 isolated spikes" in words and "left out" in words and "1, 4 s" in words, words
    k = screen_spikes(m, drop=False)
    assert k.time_s.size == T6.size and "kept" in spikes_words(k)
    clean = screen_spikes(Measurement("c", "<c>", T6.copy(), synth_noise(_creep(T6), T6, 0.5)))
    assert spikes_words(clean) == "" and clean.spikes["time_s"].size == 0
    path = write_measurement(tmp_path / "spiky.csv", T6, y, meta={"ramp_s": 2.0, "dwell_s": 1.0,
                                                                  "return_s": 3.0})
    assert read_measurement(path).time_s.size == T6.size - 2
    assert read_measurement(path, drop_spikes=False).time_s.size == T6.size


def test_heavy_tails_are_not_dropped_as_spikes():
    """More than 5 % of the samples standing out is heavy-tailed noise: kept, and said."""
    from taichi_skin.spikes import screen_spikes, spikes_words
    y = synth_noise(_creep(T6), T6, 0.5, 0.0, 5)
    idx = np.arange(10, 590, 15)                      # 39 of 601 samples, 6.5 %
    y[idx] += 20e-6 * (-1.0) ** np.arange(idx.size)
    c = screen_spikes(Measurement("h", "<h>", T6.copy(), y))
    assert c.time_s.size == T6.size and not c.spikes["dropped"]
    assert "heavy-tailed" in spikes_words(c)

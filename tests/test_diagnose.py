"""The missing-physics diagnosis, blind, on synthetic data (docs/effects.md).

Young subject, tiny lattice, a short fixed-step protocol (2 s ramp, 1 s dwell, 3 s return),
100 Hz, 0.5 um white noise; free parameters HY.E_inf_MPa, all.E1_MPa, all.eta_d_MPa_s. Each
data set is the model with one effect hidden in it at a realistic size (its RMS change of the
curve >= 5x the noise). The diagnosis does not know which: it ranks all eight built-in
effects. Asserted per hidden effect: the base residual is flagged systematic, the top-ranked
effect is the hidden one, and with it added (free parameters and effect parameter at the
linearised estimate, one model run) the RMSE is <= 1.3x the noise. Control: the model without
a hidden effect gives "no effect needed" for 5 noise seeds.

Cost: the model is the same for every data set, so one ensemble solve (base, 3 Jacobian
members, 25 effect columns, and the hidden truths as extra members) serves them all, and one
more solve confirms the top 3 candidates of every case at once (confirm_mode "linear": each
evaluated at its linearised estimate, the first also at 8 trial points along its nonlinear
parameter). The base is diagnosed at the true base parameters (the linearisation point of a
fit: the diagnosis re-fits the free parameters linearly itself). fit.py refits, the whole
blind pipeline with a base fit and the error floor, the other four effects and two effects
at once are in the slow matrix (pytest -m slow), on the coarse lattice
(TAICHI_SKIN_SLOW_LATTICE overrides it).
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
YOUNG = ROOT / "scenes" / "young_in_vivo.toml"

RAMP, DWELL, RETURN = 2.0, 1.0, 3.0
SHORT = {"lattice.preset": "tiny", "schedule.ramp_s": RAMP, "schedule.dwell_s": DWELL,
         "schedule.return_s": RETURN, "schedule.adaptive": False, "schedule.dt_ramp_s": 0.2,
         "schedule.dt_dwell_s": 0.25, "schedule.return_growth": 1.35,
         "schedule.dt_return_first_s": 0.01}
FREE = ["HY.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"]
NOISE = 0.5e-6
T = np.round(np.arange(0.0, RAMP + DWELL + RETURN + 1e-9, 0.01), 10)
# realistic sizes, away from the fingerprints' own levels and scan points
HIDDEN = {"second_maxwell": {"E2_MPa": 3e-4, "tau2_s": 3.0},
          "standoff_jet": {"n": 1.0},
          "valve_lag": {"tau_valve_s": 0.03},
          "sensor_drift": {"drift_um_per_s": -0.8}}
# volumetric relaxation 20x faster than the deviatoric one: below the ratio's off value
FAST_VC = {"tau_v_ratio": 0.05}
SLOW_HIDDEN = {"strain_stiffening": {"beta": 6.0},
               "pretension": {"sigma_x_kPa": 4.0, "sigma_y_kPa": 4.0},
               "volumetric_creep": {"tau_v_ratio": 6.0},
               "incomplete_recovery": {"flow_um_per_s": 3.0}}


# the slow matrix runs on the coarse lattice (the "coarse-lattice scene"); the fast
# tests on the tiny one, to keep the suite within its budget
SLOW_LATTICE = os.environ.get("TAICHI_SKIN_SLOW_LATTICE", "coarse")


def _scene(lattice="tiny"):
    import taichi_skin
    return taichi_skin.load_scene(YOUNG, {**SHORT, "lattice.preset": lattice})


def _meas(u, seed, name):
    from taichi_skin.curves import synth_noise
    from taichi_skin.measurements import Measurement, Protocol
    return Measurement(name, f"<synthetic {name}>", T.copy(), synth_noise(u, T, NOISE * 1e6,
                                                                         0.0, seed),
                       protocol=Protocol(RAMP, DWELL, RETURN, 20.0))


def _opts(mode, **kw):
    """The options of a diagnosis confirmed in `mode`, without the floor unless asked."""
    from taichi_skin.diagnose import DiagnoseOptions
    return DiagnoseOptions(confirm_mode=mode, **{"floor": False, **kw})


def _cf(kind, mode="fit", **fields):
    """A hand-made confirmation entry (mode "fit" unless given)."""
    from taichi_skin.diagnose import Confirmation
    return Confirmation(kind, mode, **fields)


def _nan(x):
    return math.nan if x is None else x


def _truths(fp, names):
    return {n: r.deflection_at(T) for n, r in zip(names, fp.extra[0])}


@pytest.fixture(scope="module")
def model():
    """Fingerprints of the base model (all eight candidates) with the truths solved along."""
    from taichi_skin import diagnose as dg
    template = _meas(np.zeros_like(T), 0, "template")
    extra = [{}] + [{"effects": [{"kind": k, **v}]} for k, v in HIDDEN.items()] + [
        {"effects": [{"kind": "volumetric_creep", **FAST_VC}]}]
    fp = dg.fingerprints(_scene(), [template], FREE, extra_members=extra)
    assert all(r.status == "ok" for r in fp.extra[0])
    return fp, _truths(fp, ["none", *HIDDEN, "fast_volumetric_creep"])


@pytest.fixture(scope="module")
def cases(model):
    """Each hidden effect's data, its analysis, and (one solve for all) the confirmations."""
    from taichi_skin import diagnose as dg
    fp, truths = model
    data, anas = {}, {}
    for i, kind in enumerate(HIDDEN):
        data[kind] = _meas(truths[kind], 11 + i, kind)
        anas[kind] = dg.analyse(fp, [data[kind]])
    confs = dg.confirm(fp, [anas[k] for k in HIDDEN], _opts("linear"))
    return {k: (data[k], anas[k], c) for k, c in zip(HIDDEN, confs)}


def test_hidden_sizes_are_realistic(model):
    """>= 5x the noise in RMS, and not a scaled copy of the base curve."""
    _, truths = model
    for kind in HIDDEN:
        d = truths[kind] - truths["none"]
        assert np.sqrt(np.mean(d ** 2)) >= 5 * NOISE, kind
        assert np.sqrt(np.mean(d ** 2)) <= 0.05 * truths["none"].max(), kind


@pytest.mark.parametrize("kind", HIDDEN)
def test_hidden_effect_found(cases, kind):
    from taichi_skin import diagnose as dg
    m, ana, confs = cases[kind]
    assert ana.systematic, ana.per_measurement[0]["structure"]
    ranking = ana.ranking
    assert ranking[0].kind == kind, [(r.kind, round(r.explained, 4)) for r in ranking]
    assert ranking[0].explained > 0.9
    assert len(confs) >= 3
    v = dg.verdict(ana, confs)
    assert v.code == "missing_physics" and v.winner == kind, v.text
    win = next(c for c in confs if c.kind == kind)
    assert win.rmse_m <= 1.3 * NOISE, (win.rmse_m, win.values)
    assert win.delta_bic < -100
    others = [c for c in confs if c.kind != kind and c.status == "ok"]
    assert all(c.delta_bic > win.delta_bic for c in others)
    # the effect's parameters come back near the truth
    for k, v_true in HIDDEN[kind].items():
        if k in win.values:
            assert win.values[k] == pytest.approx(v_true, rel=0.2), (k, win.values)


def test_fast_volumetric_creep_is_found_below_off(model):
    """tau_v << tau_d saturates (the bulk relaxes at once), so it is no mirror image of a slow
    volumetric creep: its own columns below off rank it first, the estimate lies below 1
    and one model run at it reaches the noise. The ratio itself is weakly determined by a
    protocol whose steps are longer than tau_v: no closeness to 0.05 is asserted."""
    from taichi_skin import diagnose as dg
    fp, truths = model
    d = truths["fast_volumetric_creep"] - truths["none"]
    assert np.sqrt(np.mean(d ** 2)) >= 5 * NOISE
    ana = dg.analyse(fp, [_meas(truths["fast_volumetric_creep"], 29, "fast_vc")])
    assert ana.systematic
    top = ana.ranking[0]
    assert top.kind == "volumetric_creep", [(r.kind, r.explained) for r in
                                               ana.ranking]
    assert top.estimate["tau_v_ratio"] < 0.3
    confs = dg.confirm(fp, [ana], _opts("linear"))[0]
    v = dg.verdict(ana, confs)
    assert v.code == "missing_physics" and v.winner == "volumetric_creep", v.text
    win = next(c for c in confs if c.kind == "volumetric_creep")
    assert win.rmse_m <= 1.3 * NOISE and win.values["tau_v_ratio"] < 0.3


def test_no_hidden_effect_no_effect_needed(model):
    """Five noise seeds on the base model: "no effect needed" (the fingerprints reused)."""
    from taichi_skin import diagnose as dg
    fp, truths = model
    for seed in range(5):
        ana = dg.analyse(fp, [_meas(truths["none"], 100 + seed, f"noise_{seed}")])
        v = dg.verdict(ana)
        assert v.code == "no_effect_needed", (seed, v.text)
        assert ana.rmse_lin_m < 1.1 * NOISE


def _ar1(phi, seed, sigma=NOISE):
    """Correlated laser noise (a sensor's internal filter): AR(1) of marginal std sigma."""
    from taichi_skin.curves import synth_noise
    return synth_noise(np.zeros_like(T), T, sigma * 1e6, 0.0, seed, corr=phi)


def _with_noise(u, noise, name):
    from taichi_skin.measurements import Measurement, Protocol
    return Measurement(name, f"<synthetic {name}>", T.copy(), u + noise,
                       protocol=Protocol(RAMP, DWELL, RETURN, 20.0))


def test_correlated_noise_alone_needs_no_effect(model):
    """AR(1) noise (lag-1 0.3 to 0.85) fools the white-noise estimate from second differences
    (0.6 of the truth at 0.6) and the structure test; prewhitened it is noise: "no effect
    needed", said as correlated noise. A smooth misfit of the noise's size does not pass."""
    from taichi_skin import diagnose as dg
    fp, truths = model
    for i, phi in enumerate((0.3, 0.6, 0.85)):
        ana = dg.analyse(fp, [_with_noise(truths["none"], _ar1(phi, 60 + i), f"ar_{phi}")])
        assert ana.systematic, phi                  # the white-noise test is fooled
        v = dg.verdict(ana)
        assert v.code == "no_effect_needed" and "correlated noise" in v.text, v.text
        p = ana.correlated_noise["per_measurement"][0]
        assert abs(p["phi"] - phi) < 0.1 and abs(p["sigma_m"] / NOISE - 1) < 0.2, p
    smooth = 0.6 * NOISE * np.sin(2 * np.pi * T / T[-1])
    cn = dg.correlated_noise([smooth + _ar1(0.0, 70)], [T])
    assert not cn["consistent"], cn


def test_an_effect_under_correlated_noise_reaches_it(model, cases):
    """A valve lag hidden under AR(1) noise (lag-1 0.6): named, and what its refit leaves is
    recognised as the correlated noise, so it counts as reaching the noise."""
    from taichi_skin import diagnose as dg
    fp, truths = model
    ana = dg.analyse(fp, [_with_noise(truths["valve_lag"], _ar1(0.6, 42), "valve_ar")])
    confs = dg.confirm(fp, [ana], _opts("linear"))[0]
    v = dg.verdict(ana, confs)
    assert v.code == "missing_physics" and v.winner == "valve_lag", v.text
    assert v.complete and "correlated noise" in v.text, v.text
    assert "neither refit reaches the noise" not in v.text, v.text


def _pulse(amp_m=1.5e-6, f_hz=1.1):
    """Physiological motion that no candidate models: the pulse seen by the laser."""
    return amp_m * np.sin(2 * np.pi * f_hz * T + 0.7)


def test_effect_outside_the_catalogue_is_unexplained_not_claimed(model):
    """A pulse artefact (1.1 Hz, 1.5 um) on the base model: no candidate is named; the
    verdict says unexplained and finds the periodic part at its frequency."""
    from taichi_skin import diagnose as dg
    fp, truths = model
    ana = dg.analyse(fp, [_meas(truths["none"] + _pulse(), 7, "pulse")])
    v = dg.verdict(ana)
    assert v.code == "unexplained", v.text
    (per,) = v.periodic
    assert per["frequency_hz"] == pytest.approx(1.1, abs=0.02)
    assert per["amplitude_m"] == pytest.approx(1.5e-6, rel=0.1)
    assert "periodic part at 1.1 Hz" in v.text and "pulse" in v.text, v.text


def test_partial_explanation_is_said_and_its_rest_drawn(model, tmp_path):
    """A valve lag with a pulse on top: the valve lag is named, but its refit stays above
    the noise, so the verdict says the misfit is explained in part only, names the periodic
    rest, and draws it (unexplained.png)."""
    from taichi_skin import diagnose as dg
    fp, truths = model
    m = _meas(truths["valve_lag"] + _pulse(1.0e-6), 8, "valve_pulse")
    res = dg.diagnose(fp.scene, [m], FREE, fp=fp, options=_opts("linear"),
                      out=tmp_path / "diag")
    assert res.code == "missing_physics" and res.winner == "valve_lag", res.verdict
    assert res.complete is False
    assert "part of the misfit only" in res.verdict and "periodic part at 1.1" in res.verdict
    assert (tmp_path / "diag" / "unexplained.png").stat().st_size > 0
    alone = dg.diagnose(fp.scene, [_meas(truths["valve_lag"], 5, "valve")], FREE, fp=fp,
                        options=_opts("linear"), out=tmp_path / "alone")
    assert alone.complete is True and "part of the misfit only" not in alone.verdict
    assert not (tmp_path / "alone" / "unexplained.png").exists()


def test_laser_spikes_are_left_out_not_taken_for_physics(model, tmp_path):
    """Six isolated spikes of 10-30 um (speckle, a hair) on the control and on a hidden valve
    lag. Kept (--keep-spikes), they leave the valve lag's refit at 4x the noise ("part of
    the misfit only": another effect would be sought) and the control white but 4x the
    noise; left out (the default), the control needs no effect and the valve lag's refit
    reaches the noise. Both verdicts list the spikes."""
    from taichi_skin import diagnose as dg
    from taichi_skin.measurements import screen_spikes
    fp0, truths = model
    rng = np.random.default_rng(9)
    at = rng.choice(T.size, 6, replace=False)
    spikes = np.zeros_like(T)
    spikes[at] = 20e-6 * rng.choice([-1, 1], 6) * (0.5 + rng.random(6))
    data = {k: _meas(truths[k] + spikes, 21, k) for k in ("none", "valve_lag")}
    kept = screen_spikes(data["valve_lag"], drop=False)
    res = dg.diagnose(fp0.scene, [kept], FREE, fp=fp0, options=_opts("linear"),
                      out=tmp_path / "kept")
    assert res.winner == "valve_lag" and res.complete is False, res.verdict
    assert "6 isolated spikes" in res.verdict and "kept" in res.verdict, res.verdict
    ana = dg.analyse(fp0, [screen_spikes(data["none"], drop=False)])
    assert "heavy-tailed" in dg.verdict(ana).text
    screened = [screen_spikes(m) for m in data.values()]
    for m in screened:
        assert sorted(m.spikes["time_s"]) == sorted(T[at]), m.spikes["time_s"]
    # on the times that are left; four candidates keep the solve short (the ranking over
    # all eight is the other tests')
    fp = dg.fingerprints(_scene(), [screened[0]], FREE, options=dg.DiagnoseOptions(
        candidates=["valve_lag", "second_maxwell", "standoff_jet", "sensor_drift"]))
    control = dg.diagnose(fp.scene, [screened[0]], FREE, fp=fp, options=_opts("linear"),
                          out=tmp_path / "control")
    assert control.code == "no_effect_needed", control.verdict
    assert "6 isolated spikes" in control.verdict and "left out" in control.verdict
    assert "heavy-tailed" not in control.verdict
    valve = dg.diagnose(fp.scene, [screened[1]], FREE, fp=fp, options=_opts("linear"),
                        out=tmp_path / "valve")
    assert valve.winner == "valve_lag" and valve.complete is True, valve.verdict
    assert valve.ladder[-1][1] <= 1.3 * NOISE


@pytest.mark.slow
@pytest.mark.parametrize("kind", HIDDEN)
def test_hidden_effect_refit_with_fit(model, cases, kind):
    """The winner refitted with fit.fit (free parameters + the effect's) from the linear
    estimate: RMSE at the noise, the parameters at the truth."""
    from taichi_skin import diagnose as dg
    m, ana, _ = cases[kind]
    conf = dg.confirm(model[0], ana, _opts("fit", max_iter=6), kinds=[kind])[0]
    assert conf.status == "ok", conf.status
    assert conf.rmse_m <= 1.1 * NOISE
    assert conf.delta_bic < -100
    for k, v_true in HIDDEN[kind].items():
        assert conf.values[k] == pytest.approx(v_true, rel=0.05), conf.values


def test_report_files_and_words(model, tmp_path):
    """diagnose() end to end on the fingerprints (no new solve: confirmation off): the report,
    its pictures and the verdict sentence."""
    from taichi_skin import diagnose as dg
    fp, truths = model
    m = _meas(truths["valve_lag"], 5, "valve_data")
    res = dg.diagnose(fp.scene, [m], FREE, fp=fp, options=_opts("none"),
                      out=tmp_path / "diag")
    assert res.code == "missing_physics" and res.winner == "valve_lag"
    assert "free return" in res.verdict and "valve lag" in res.verdict.lower()
    assert "explains" in res.verdict and "noise" in res.verdict
    for f in ("report.md", "residual.png", "explained.png", "ladder.png", "diagnose.json"):
        assert (tmp_path / "diag" / f).stat().st_size > 0, f
    text = (tmp_path / "diag" / "report.md").read_text()
    assert "valve_lag" in text and "(v) Numerical error floor" in text


def test_verdict_rules_pure():
    """The verdict's refusal and fallback rules on a hand-made analysis."""
    from taichi_skin import diagnose as dg
    from dataclasses import replace
    from taichi_skin.diagnose import Analysis, RankEntry, rules
    from taichi_skin.diagnose.floor import Floor, FloorVariant
    st = {"verdict": "systematic misfit, strongest in the return phase", "lag1_autocorr": 0.97,
          "rms": 8e-6, "noise": 0.5e-6, "rms_over_noise_phase": {"ramp": 2, "return": 16},
          "ljung_box_p": 0.0, "runs_z": -20.0, "rejected_by": ["Ljung-Box", "runs"]}
    row = RankEntry("second_maxwell", "A second, slower Maxwell branch", explained=0.94,
                    explained_excess=0.99, delta_bic_lin=-5000.0, rmse_pred_m=0.52e-6)
    t = np.linspace(0.0, 1.0, 600)
    r = 8e-6 * np.sqrt(2.0) * np.sin(2 * np.pi * t)          # RMS 8 um
    ana = Analysis(n_points=600, noise_m=0.5e-6, chi2_lin=600 * 256.0, rmse_lin_m=8e-6,
                   systematic=True, per_measurement=[{"structure": st}], ranking=[row],
                   residual_lin=[r], sigma=[np.full(600, 0.5e-6)])
    assert dg.verdict(ana).code == "missing_physics"
    # a floor of 5 um whose curve has the residual's shape explains it: refused
    along = Floor({"lattice": FloorVariant("lattice", change_perp_m=0.625 * r)}, floor_m=5e-6)
    v = dg.verdict(ana, None, along)
    assert v.code == "below_floor" and "floor" in v.text
    assert v.facts.rule == "floor" and v.facts.floor_m == 5e-6
    assert dg.floor_share(ana, along).explained > 0.999
    # as large but of another shape (orthogonal): the residual is not numerics
    other = Floor({"lattice": FloorVariant("lattice", change_perp_m=5e-6 * np.sqrt(2.0)
                                           * np.sin(4 * np.pi * t))}, floor_m=5e-6)
    v = dg.verdict(ana, None, other)
    assert v.code == "missing_physics" and "not numerics" in v.text, v.text
    # a floor curve that would need more than 2x its size to explain the residual: not enough
    small = Floor({"lattice": FloorVariant("lattice", change_perp_m=0.2 * r)}, floor_m=5e-6)
    assert dg.floor_share(ana, small).rms_after_m == pytest.approx(
        0.6 * np.sqrt(np.mean(r ** 2)), rel=1e-6)
    assert dg.verdict(ana, None, small).code == "missing_physics"
    conf = [_cf("second_maxwell", delta_bic=-4000.0, mode="fit", rmse_m=0.52e-6,
                base_rmse_m=7.9e-6, free_added=["tau2_s"], values={"tau2_s": 210.0},
                std_error={"tau2_s": 15.0}, units={"tau2_s": "s"})]
    v = dg.verdict(ana, conf)
    assert "7.90 um -> 0.52 um" in v.text and "tau2_s = 210 +- 15 s" in v.text
    assert v.alternatives == []
    # a rival that comes as close when neither reaches the noise is named with the winner
    near = [replace(conf[0], rmse_m=0.75e-6, delta_bic=-4900.0),
            replace(conf[0], kind="volumetric_creep", rmse_m=0.84e-6, delta_bic=-4800.0),
            replace(conf[0], kind="incomplete_recovery", rmse_m=1.6e-6, delta_bic=-4000.0)]
    v = dg.verdict(ana, near)
    assert v.winner == "second_maxwell" and v.alternatives == ["volumetric_creep"]
    assert "Not separable" in v.text and "volumetric_creep" in v.text
    assert dg.verdict(ana, [replace(near[0], rmse_m=0.55e-6), near[1]]).alternatives == []
    # linearised refits only: a rival predicted at the noise by the linear analysis is not
    # rejected by a winner whose own linearised refit stays above it (the two-round case)
    ir = replace(row, kind="incomplete_recovery", rmse_pred_m=0.98e-6)
    lin = [replace(conf[0], kind="incomplete_recovery", mode="linear", rmse_m=0.93e-6,
                delta_bic=-39921.0),
           replace(conf[0], mode="linear", rmse_m=1.16e-6, delta_bic=-38694.0)]
    v = dg.verdict(replace(ana, ranking=[row, ir]), lin)
    assert v.winner == "incomplete_recovery" and v.alternatives == ["second_maxwell"]
    assert v.complete is False and "confirm fit" in v.text, v.text
    v = dg.verdict(replace(ana, ranking=[row, ir]), [replace(c, mode="fit") for c in lin])
    assert v.alternatives == []                   # fit refits: their RMSEs decide
    assert dg.verdict(ana, [replace(conf[0], delta_bic=+3.0)]).code == "unexplained"
    # parameters the data see alike (their own columns equal): an unequal pair is said to
    # be determined as a pair only
    pt = replace(row, kind="pretension", interchangeable=[["sigma_x_kPa", "sigma_y_kPa"]])
    unequal = replace(conf[0], kind="pretension", free_added=["sigma_x_kPa", "sigma_y_kPa"],
                   values={"sigma_x_kPa": 1.0, "sigma_y_kPa": 20.0}, std_error={},
                   units={"sigma_x_kPa": "kPa", "sigma_y_kPa": "kPa"})
    text = dg.verdict(replace(ana, ranking=[pt]), [unequal]).text
    assert "sigma_x_kPa and sigma_y_kPa act alike" in text, text
    equal = replace(unequal, values={"sigma_x_kPa": 5.0, "sigma_y_kPa": 5.0})
    assert "act alike" not in dg.verdict(replace(ana, ranking=[pt]), [equal]).text
    art = dg.verdict(replace(ana, ranking=[replace(row, artefact=True)]), conf)
    assert "measurement artefact" in art.text and "Most likely missing" not in art.text
    weak = replace(ana, ranking=[replace(row, explained=0.3, explained_excess=0.3)])
    assert dg.verdict(weak).code == "unexplained"
    # ... a linear screening that a large, nonlinear effect defeats: the confirmation still
    # runs (the misfit is 16x the noise), and a model with the effect that reaches the noise
    # names it; one that does not leaves the misfit unexplained
    assert rules.screened_out(dg.verdict(weak).code, weak)
    assert not rules.screened_out(dg.verdict(ana).code, ana)
    v = dg.verdict(weak, conf)
    assert v.code == "missing_physics" and v.winner == "second_maxwell"
    assert "as a linear fingerprint, under the screening's 50%" in v.text, v.text
    assert v.complete is True
    assert dg.verdict(weak, [replace(conf[0], rmse_m=1.6e-6)]).code == "unexplained"
    assert dg.verdict(replace(ana, systematic=False)).code == "no_effect_needed"


def test_confirm_auto_refits_only_when_no_linear_estimate_reaches_the_noise():
    """confirm_auto (its linear and fit steps faked: no solve): the linear confirmation
    stands when its best (lowest BIC) entry is within 1.3x the noise; otherwise the same
    candidates are refitted with fit.py, and a refit that fails keeps its linear figures."""
    from dataclasses import replace
    from taichi_skin.diagnose import Analysis, DiagnoseOptions, rules
    from taichi_skin.diagnose.confirm import confirm_auto
    calls = []
    lin_rmse = {}

    def step(fp, ana, options, kinds=None, on_entry=None):
        mode = options.confirm_mode
        calls.append((mode, kinds))
        assert options.jacobian_lattice == (None if mode == "linear" else "tiny")
        if mode == "linear":
            return [_cf(kind=k, status="ok", mode="linear", rmse_m=r, delta_bic=-100.0 / r)
                    for k, r in lin_rmse.items()]
        return [_cf(kind="a", status="ok", mode="fit", rmse_m=0.5e-6, delta_bic=-900.0),
                _cf(kind="b", status="refit failed: diverged", mode="fit", rmse_m=math.nan)]

    ana = Analysis(noise_m=0.5e-6)
    auto = DiagnoseOptions(confirm_mode="auto")
    tiny = DiagnoseOptions(confirm_mode="auto", jacobian_lattice="tiny")
    lin_rmse.update(a=0.6e-6, b=2e-6)                       # decisive: a reaches the noise
    out = confirm_auto(None, ana, auto, step=step)
    assert [c[0] for c in calls] == ["linear"] and [e.mode for e in out] == ["linear"] * 2
    calls.clear()
    lin_rmse.update(a=0.8e-6, b=0.9e-6)                     # not decisive: refits
    out = confirm_auto(None, ana, tiny, step=step)
    assert calls == [("linear", None), ("fit", ["a", "b"])]
    assert [(e.kind, e.mode) for e in out] == [("a", "fit"), ("b", "linear")]
    calls.clear()
    lin_rmse.clear()
    lin_rmse.update(a=0.6e-6, b=0.9e-6, c=3e-6)    # a reaches the noise, b is close: refit both
    out = confirm_auto(None, ana, tiny, step=step)
    assert calls == [("linear", None), ("fit", ["a", "b"])]
    assert [(e.kind, e.mode) for e in out] == [("a", "fit"), ("b", "linear"),
                                                      ("c", "linear")]
    # a candidate the linear step could not evaluate (out of range) but the ranking predicts
    # near the noise: not decisive, refitted with the winner
    oor = _cf(kind="p", status="linear estimate out of range", rmse_m=math.nan,
               rmse_pred_m=0.7e-6)
    ok = [_cf(kind="a", status="ok", rmse_m=0.6e-6, delta_bic=-300.0)]
    assert not rules.linear_decisive(ok + [oor], 0.5e-6)
    assert rules.refit_kinds(ok + [oor], 0.5e-6) == ["a", "p"]
    assert rules.linear_decisive(ok + [replace(oor, rmse_pred_m=1.2e-6)], 0.5e-6)
    assert not rules.linear_decisive([_cf(kind="a", status="ok", rmse_m=math.nan)], 0.5e-6)
    assert not rules.linear_decisive([], 0.5e-6)
    # evaluated far worse than the ranking predicted (the linearisation failed there, as for
    # a standoff exponent of 1.28 in a blind trial): only a refit can tell, with the winner
    poor = _cf(kind="s", status="ok", rmse_m=2.3e-6, delta_bic=-100.0, rmse_pred_m=0.8e-6)
    assert not rules.linear_decisive(ok + [poor], 0.5e-6)
    assert rules.refit_kinds(ok + [poor], 0.5e-6) == ["a", "s"]
    assert rules.linear_decisive(ok + [replace(poor, rmse_pred_m=1.5e-6)], 0.5e-6)


def test_untrustworthy_linear_ranks_are_confirmed_beyond_the_top():
    """When even the first candidate explains less than half of the residual, up to two
    more beyond the top 3 are confirmed whose linear estimate extrapolates a strongly
    nonlinear fingerprint far beyond its levels (a pre-tension of 24 kPa from columns of at
    most 5 kPa, nonlinearity 1.5); not a nonlinear one within its levels, not a linear one
    far out, and none when the first explains most of the residual."""
    from dataclasses import replace
    from taichi_skin import diagnose as dg
    from taichi_skin.diagnose import Analysis, RankEntry, rules
    from taichi_skin.diagnose.families import level_of_estimate

    def row(kind, ef, level, eta):
        return RankEntry(kind, explained=ef, level_of_estimate=level,
                         nonlinearity=[{"eta": eta}, {"eta": eta / 2}])
    ranking = [row("a", 0.16, 0.5, 0.1), row("b", 0.15, 0.3, 0.7), row("c", 0.07, 0.1, 0.0),
               row("d", 0.05, 0.9, 0.0), row("p", 0.04, 4.8, 1.5), row("v", 0.03, 0.003, 2.7),
               row("f", 0.02, 6.0, 0.1), row("q", 0.01, 3.0, 0.9), row("r", 0.01, 9.0, 2.0),
               row("x", 0.0, 0.0, 0.0), RankEntry("bad", status="failed")]
    ana = Analysis(ranking=ranking)
    assert [r.kind for r in rules.chosen(ana, 3)] == ["a", "b", "c", "p", "q"]
    ana.ranking = [replace(ranking[0], explained=0.9)] + ranking[1:]
    assert [r.kind for r in rules.chosen(ana, 3)] == ["a", "b", "c"]
    assert [r.kind for r in rules.chosen(ana, 3, kinds=["p"])] == ["p"]
    from taichi_skin.effects import effect_class
    c = dg.Candidate("pretension", effect_class("pretension"), "", ["sigma_x_kPa", "sigma_y_kPa"],
                     [], [], [])
    assert level_of_estimate(c, {"sigma_x_kPa": 24.2, "sigma_y_kPa": 24.2}) == \
        pytest.approx(24.2 / 5.0)
    c = dg.Candidate("volumetric_creep", effect_class("volumetric_creep"), "", ["tau_v_ratio"],
                     [], [], [])
    assert level_of_estimate(c, {"tau_v_ratio": 100.0}) == pytest.approx(2.0)
    assert level_of_estimate(c, {"tau_v_ratio": 0.1}) == pytest.approx(1.0)


def _refit_context(scene, ana, **options):
    """A RefitContext on a stand-in of the fingerprints (scene, free names and parameters:
    what a refit reads of them), no data (fit.fit is faked)."""
    from types import SimpleNamespace
    from taichi_skin import fit as fitmod
    from taichi_skin.diagnose import DiagnoseOptions
    from taichi_skin.diagnose.refit import RefitContext
    fp = SimpleNamespace(scene=scene, free=FREE, params=[fitmod.resolve_free(scene, n)
                                                         for n in FREE])
    return RefitContext(fp, ana, [], DiagnoseOptions(**{"max_iter": 8, **options}))


def test_refit_ties_restarts_and_never_reports_worse_than_the_base(monkeypatch):
    """confirm's refit (no solve: fit.fit faked): parameters that the chosen column moved
    together are fitted as one tied value; a refit ending above the base chi2 (the extended
    model nests the base, so it was stopped in a bad region) is run again from the effect
    switched on a little at the base's free values; when both end above, the entry reports
    the base point (effect off, "no_gain", Delta BIC = +k ln N) and the verdict rejects it."""
    from dataclasses import replace
    from types import SimpleNamespace
    from taichi_skin import diagnose as dg, fit as fitmod
    from taichi_skin.diagnose.candidates import clip_values, kind_for_scene
    from taichi_skin.diagnose.refit import refit
    from taichi_skin.diagnose.solves import with_effect
    from taichi_skin.scene_overrides import apply_overrides
    scene = _scene()
    c = dg.build_candidates(["pretension"])[0]
    row = dg.RankEntry("pretension", estimate={"sigma_x_kPa": 7.0, "sigma_y_kPa": 7.0},
                       dtheta_ln=[0.1, 0.0, 0.0], tied=[["sigma_x_kPa", "sigma_y_kPa"]])
    N = 600
    ana = dg.Analysis(n_points=N, chi2_actual=1000.0, rmse_actual_m=3e-7, noise_m=3e-7,
                      residual_actual=[np.zeros(N)])
    ctx = _refit_context(scene, ana)
    fp = ctx.fp
    tied = "effects.0.sigma_x_kPa+effects.0.sigma_y_kPa"
    chi2_of_start, calls, jac = {}, [], []

    seen = []

    def fake_fit(sc, ms, free, start=None, bounds=None, **kw):
        calls.append((list(free), dict(start), sc.layers[-1].E_inf_MPa))
        jac.append(kw["options"].jacobian_lattice)
        seen.append(kw.get("start_models"))
        x = start[tied]
        return SimpleNamespace(chi2=chi2_of_start(x), rmse=3e-7 * math.sqrt(
            chi2_of_start(x) / 1000.0), values={tied: x, **{n: 1.0 for n in FREE}},
            std_error={tied: 0.1}, warnings=[], n_evaluations=5, status=2,
            per_measurement=[SimpleNamespace(data=np.zeros(N), model=np.zeros(N))], scene=sc)

    monkeypatch.setattr(fitmod, "fit", fake_fit)
    chi2_of_start = lambda x: 800.0 if x < 1.0 else 1200.0   # noqa: E731  only a small start
    e = refit(ctx, c, row)
    assert [f[-1] for f, _, _ in calls] == [tied, tied]           # one tied value, two starts
    assert calls[0][1][tied] == pytest.approx(7.0)                # the linear estimate first
    assert calls[1][1][tied] < 1.0                                # then switched on a little
    assert calls[1][2] == pytest.approx(scene.layers[-1].E_inf_MPa)   # at the base's values
    assert calls[0][2] == pytest.approx(scene.layers[-1].E_inf_MPa * math.exp(0.1))
    assert e.status == "ok" and not e.no_gain and e.chi2 == 800.0
    assert e.values["sigma_x_kPa"] == e.values["sigma_y_kPa"] < 1.0
    assert e.tied == [["sigma_x_kPa", "sigma_y_kPa"]]
    calls.clear()
    chi2_of_start = lambda x: 1500.0                            # noqa: E731  never better
    e = refit(ctx, c, row)
    assert len(calls) == 2 and e.no_gain and e.chi2 == 1000.0
    assert e.rmse_m == 3e-7 and e.values == {"sigma_x_kPa": 0.0, "sigma_y_kPa": 0.0}
    assert e.delta_bic == pytest.approx(2 * math.log(N))
    assert set(jac) == {None}                    # the cheaper Jacobian only when asked for
    cheap = _refit_context(scene, ana, jacobian_lattice="tiny")
    refit(cheap, c, row)
    assert jac[-1] == "tiny"
    # a refit starting at the linearised path's point takes that member's curves as its
    # first evaluation (built as confirm_linear builds the member), with the cheap Jacobian
    est, dth = {"sigma_x_kPa": 3.5, "sigma_y_kPa": 3.5}, [0.05, 0.0, 0.0]
    spec = {"kind": kind_for_scene(c.kind, Path(scene.source).parent),
            **clip_values(c, est)}
    curves = [np.ones(N)]
    lin = _cf("pretension", mode="linear", chi2=900.0,
              point={"estimate": est, "dtheta_ln": dth},
              scene_overrides=with_effect(fp.scene, fp.params, dth, spec), model=curves)
    chi2_of_start = lambda x: 800.0                             # noqa: E731
    seen.clear()
    refit(cheap, c, row, lin=lin)
    assert seen[0] is curves and len(seen) == 1                 # reused, one start enough
    seen.clear()
    refit(ctx, c, row, lin=lin)                                 # exact Jacobian: no reuse
    assert seen == [None]
    seen.clear()
    other = replace(lin, point={"estimate": est, "dtheta_ln": [0.06, 0.0, 0.0]})
    refit(cheap, c, row, lin=other)
    assert seen == [None]                                       # another point: solved
    # a tied name is one free parameter over both keys, refused where their values differ
    sc2 = apply_overrides(scene, {"effects": [{"kind": "pretension", "sigma_x_kPa": 3.0,
                                               "sigma_y_kPa": 3.0}]})
    assert fitmod.resolve_free(sc2, tied).keys == ("effects.0.sigma_x_kPa",
                                                   "effects.0.sigma_y_kPa")
    sc3 = apply_overrides(scene, {"effects": [{"kind": "pretension", "sigma_x_kPa": 3.0,
                                               "sigma_y_kPa": 4.0}]})
    with pytest.raises(fitmod.FitError, match="tied keys differ"):
        fitmod.resolve_free(sc3, tied)


def test_a_far_nonlinear_estimate_is_profiled_before_its_refit(monkeypatch):
    """profile (fit.fit faked): the effect held at 0.5, 1, 2, 4 ... x typical up to 1.5x
    the linear estimate's size, the free parameters refitted at each from the previous
    size's values (a continuation); it stops where the model fails or the misfit rises and
    returns the best point. profiled_refit profiles the joint direction and, for a tied
    pair, each alone, then refits from the best point (untied when an alone one won)."""
    from dataclasses import replace
    from types import SimpleNamespace
    from taichi_skin import diagnose as dg, fit as fitmod
    from taichi_skin.diagnose.candidates import level_value
    from taichi_skin.diagnose.refit import profile, profiled_refit
    from taichi_skin.diagnose.words import status_words
    scene = _scene()
    ana = dg.Analysis(n_points=1000, noise_m=3e-7, chi2_actual=1000.0, rmse_actual_m=3e-7,
                      residual_actual=[np.zeros(1000)])
    ctx = _refit_context(scene, ana)
    c = dg.build_candidates(["pretension"])[0]
    row = dg.RankEntry("pretension", estimate={"sigma_x_kPa": 27.0, "sigma_y_kPa": 27.0},
                       dtheta_ln=[0.1, 0.0, 0.0], level_of_estimate=5.4,
                       tied=[["sigma_x_kPa", "sigma_y_kPa"]])
    seen = []

    def fake_fit(sc, ms, free, start=None, bounds=None, **kw):
        e = sc.effects[-1].params
        sx, sy = e["sigma_x_kPa"], e["sigma_y_kPa"]
        hy = sc.layers[-1].E_inf_MPa
        seen.append((sx, sy, hy, list(free), dict(start or {})))
        if sx + sy > 45.0:
            raise fitmod.FitError("the model fails at the start values: diverged")
        chi2 = 1000.0 - 3.0 * min(sy, 20.0) + sx + 2.0 * max(sy - 20.0, 0)    # best: 0 / 20
        return SimpleNamespace(chi2=chi2, rmse=math.sqrt(chi2 / 1000.0) * 3e-7,
                               values={n: (hy * 0.9 if n == "HY.E_inf_MPa" else 1.0)
                                       for n in free}, std_error={n: 0.1 for n in free},
                               warnings=[], n_evaluations=1, status=2, per_measurement=[],
                               scene=sc)
    monkeypatch.setattr(fitmod, "fit", fake_fit)
    pt = profile(ctx, c, row, ["sigma_y_kPa"])
    ys = [y for _, y, _, _, _ in seen]
    assert ys == pytest.approx([2.5, 5.0, 10.0, 20.0, 40.0])          # 16 x > 1.5 x 5.4
    assert all(f == FREE for *_, f, _ in seen)               # only the free parameters
    hys = [h for _, _, h, _, _ in seen]
    assert hys[1:] == pytest.approx([0.9 * h for h in hys[:-1]])    # each from the last
    assert pt["values"]["sigma_y_kPa"] == 20.0 and pt["lead"] == ["sigma_y_kPa"]
    assert pt["values"]["sigma_x_kPa"] == pytest.approx(
        level_value(c.cls.params["sigma_x_kPa"], dg.LEVELS[-1]))    # a little on
    seen.clear()
    pt = profile(ctx, c, row, ["sigma_x_kPa", "sigma_y_kPa"])
    assert [x for x, _, _, _, _ in seen] == pytest.approx([2.5, 5.0, 10.0, 20.0, 40.0])
    assert pt["scale"] == 4.0 and pt["chi2"] == 960.0        # 40 + 40 failed: stopped there
    seen.clear()
    pt = profile(ctx, c, row, ["sigma_x_kPa"])
    assert len(seen) == 2 and pt["scale"] == 0.5             # rose: stopped
    seen.clear()     # an estimate below off: profiled on that side, within the bounds
    lo = c.cls.params["sigma_y_kPa"].lower        # where a compression wrinkles the skin
    pt = profile(ctx, c, replace(row, estimate={"sigma_x_kPa": -9.0, "sigma_y_kPa": -9.0},
                                 level_of_estimate=1.8), ["sigma_y_kPa"])
    assert lo > -2.5 and seen == [] and pt is None    # 0.5 x typical is -2.5 kPa: beyond
    # the refit from the best point (sigma_y alone at 4 x typical): one start, untied, at
    # that point's effect values and free parameters (four profile steps of HY x 0.9)
    e = profiled_refit(ctx, c, row, None)
    refits = [s for s in seen if len(s[3]) > len(FREE)]
    assert len(refits) == 1
    sx, sy, hy, free, start = refits[0]
    assert free[len(FREE):] == ["effects.0.sigma_x_kPa", "effects.0.sigma_y_kPa"]   # untied
    assert sy == 20.0 and start["effects.0.sigma_y_kPa"] == 20.0
    assert hy == pytest.approx(scene.layers[-1].E_inf_MPa * 0.9 ** 4)
    assert e.untied and e.profiled["lead"] == ["sigma_y_kPa"]
    assert "from a profile of its size: best at 4 x typical of sigma_y_kPa" in status_words(
        _cf("pretension", untied=True, profiled=dict(e.profiled, rmse_m=3e-7)))
    seen.clear()                                # seen alike: one alone direction only
    profiled_refit(ctx, c, replace(row, interchangeable=[["sigma_x_kPa", "sigma_y_kPa"]]), None)
    assert any(x > y for x, y, *_ in seen) and not any(y > x for x, y, *_ in seen)


def test_a_pair_short_of_the_noise_revises_its_first_choice(monkeypatch, tmp_path):
    """Stepwise revision (fit faked, the diagnosis a stand-in): when two rounds named two
    effects and the pair still falls short of the noise, round 1's effect is dropped (the
    free names re-indexed), the model with round 2's alone refitted and diagnosed again; a
    different winner whose pair ends lower replaces round 1's, else the greedy answer
    stands."""
    from types import SimpleNamespace
    from taichi_skin import fit as fitmod
    from taichi_skin.diagnose import DiagnoseOptions, rules
    from taichi_skin.diagnose.loop import revise_first, without_effect
    from taichi_skin.scene_overrides import apply_overrides
    sc2 = apply_overrides(_scene(), {"effects": [
        {"kind": "sensor_drift", "drift_um_per_s": 1.0}, {"kind": "standoff_jet", "n": 1.5}]})
    free2 = FREE + ["effects.0.drift_um_per_s", "effects.1.n"]
    sc, free = without_effect(sc2, free2, 0)
    assert [e.kind for e in sc.effects] == ["standoff_jet"] and len(sc2.effects) == 2
    assert free == FREE + ["effects.0.n"]
    assert without_effect(sc2, ["effects.1.a+effects.1.b", "effects.0.c"], 0)[1] == \
        ["effects.0.a+effects.0.b"]
    noise = 0.5e-6

    def result(winner, last, code="missing_physics", scene=sc2):
        return SimpleNamespace(code=code, winner=winner, scene_with_winner=scene,
                               free_with_winner=free2, ladder=[("base", 9e-6), ("x", last)],
                               analysis=SimpleNamespace(noise_m=noise), verdict="v.",
                               replaces=None,
                               report=None)
    greedy = [result("sensor_drift", 3e-6), result("standoff_jet", 1.2e-6)]
    assert rules.pair_short(greedy)
    assert not rules.pair_short([greedy[0], result("standoff_jet", 0.6e-6)])    # at the noise
    assert not rules.pair_short(greedy[:1])
    seen = {}
    monkeypatch.setattr(fitmod, "fit", lambda sc, ms, free, **kw: seen.update(
        fit=(len(sc.effects), list(free))) or SimpleNamespace(rmse=2e-6, overrides={}))
    again = {"r": result("incomplete_recovery", 0.55e-6)}

    def fake_diagnose(sc, ms, free, options=None, out=None, ladder=None):
        seen["diagnose"] = ([e.kind for e in sc.effects], list(free), ladder)
        return again["r"]
    opts = DiagnoseOptions(confirm_mode="fit", max_iter=8, floor=False)
    rev = revise_first(greedy, [], tmp_path, opts, run=fake_diagnose)
    assert seen["fit"] == (1, FREE + ["effects.0.n"])
    assert seen["diagnose"][0] == ["standoff_jet"]
    assert seen["diagnose"][2][-1] == ("base + standoff_jet", 2e-6)    # the ladder goes on
    assert rev.replaces == "sensor_drift" and rev.verdict.startswith("Stepwise revision")
    again["r"] = result("sensor_drift", 0.55e-6)                 # the same choice: kept
    assert revise_first(greedy, [], tmp_path, opts, run=fake_diagnose) is None
    again["r"] = result("incomplete_recovery", 1.3e-6)           # no lower: kept
    assert revise_first(greedy, [], tmp_path, opts, run=fake_diagnose) is None
    again["r"] = result(None, 2e-6, code="no_effect_needed", scene=None)
    assert revise_first(greedy, [], tmp_path, opts, run=fake_diagnose) is None


class _FakeRefitter:
    """A stand-in of confirm.Refitter for confirm.refine_refits (no solve): its refits are
    refit(row, which, prior, rival, untie), its profiles profiled(row, rival)."""

    def __init__(self, refit, profiled=None):
        self._refit, self._profiled = refit, profiled

    def refit(self, row, which, *, prior=None, rival=None, untie=False, from_path=False):
        return self._refit(row, tuple(which), prior, rival, untie)

    def profiled(self, row, rival):
        return self._profiled(row, rival)


def _refine(rows, noise, refit, profiled=None):
    """confirm mode "fit"'s refits of `rows` (the kinds, or ranking rows) with faked refits."""
    from taichi_skin.diagnose import RankEntry
    from taichi_skin.diagnose.confirm import refine_refits
    rows = [r if isinstance(r, RankEntry) else RankEntry(r) for r in rows]
    return refine_refits(rows, noise, _FakeRefitter(refit, profiled))


def test_confirm_profiles_only_an_untrustworthy_loser_and_keeps_the_better():
    """confirm mode "fit" (refits and profiles faked): a candidate whose linear rank is
    untrustworthy (estimate > 2x typical, nonlinearity > 0.5) and that lost is profiled;
    the profiled refit replaces it only when it is better; a failed one changes nothing;
    the winner, and a trustworthy loser, are not profiled."""
    from taichi_skin.diagnose import RankEntry
    noise = 0.5e-6
    far = {"level_of_estimate": 5.0, "nonlinearity": [{"eta": 1.5}]}
    chi2s = {"w": 900.0, "p": 1000.0, "t": 1100.0}

    def fake_refit(row, which, prior, rival, untie):
        chi2 = chi2s[row.kind]
        return _cf(row.kind, rmse_m=noise, chi2=chi2, delta_bic=chi2 - 1200.0)
    rows = [RankEntry("w", **far), RankEntry("p", **far), RankEntry("t")]
    profiled, answer = [], {}

    def fake_profiled(row, rival):
        profiled.append(row.kind)
        return answer["p"]
    for alt, chi2 in ((_cf("p", chi2=800.0, delta_bic=-400.0, rmse_m=noise), 800.0),
                      (_cf("p", chi2=1050.0, delta_bic=-150.0, rmse_m=noise), 1000.0),
                      (_cf("p", status="refit failed: diverged"), 1000.0), (None, 1000.0)):
        profiled.clear()
        answer["p"] = alt
        out = {e.kind: e for e in _refine(rows, noise, fake_refit, fake_profiled)}
        assert profiled == ["p"] and out["p"].chi2 == chi2
    # a winner at the noise (rmse_m <= 1.3 noise) and this loser beyond 2x its chi2: a tie
    # at best, not profiled
    profiled.clear()
    answer["p"] = None
    chi2s["p"] = 1900.0
    _refine(rows, noise, fake_refit, fake_profiled)
    assert profiled == []
    chi2s["p"] = 1700.0                                      # within 2x: profiled
    _refine(rows, noise, fake_refit, fake_profiled)
    assert profiled == ["p"]


def test_interchangeable_amplitudes_are_those_with_equal_own_columns():
    """interchangeable: two amplitude parameters whose own ("alone") columns give the same
    curve within 1e-3 (sigma_x, sigma_y on the axis of a lattice symmetric in x and y)."""
    from taichi_skin import diagnose as dg
    from taichi_skin.diagnose.families import interchangeable
    c = dg.build_candidates(["pretension"])[0]
    alone = [col for col in c.columns if len(col.amp) == 1]
    f = np.sin(np.linspace(0.0, 3.0, 50))
    assert interchangeable(c, {id(alone[0]): f, id(alone[1]): f * (1 + 5e-4)}) == \
        [["sigma_x_kPa", "sigma_y_kPa"]]
    assert interchangeable(c, {id(alone[0]): f, id(alone[1]): f * 1.01}) == []
    sm = dg.build_candidates(["second_maxwell"])[0]               # one amplitude: none
    assert interchangeable(sm, {id(col): f for col in sm.columns}) == []


def test_second_refit_start_only_where_it_can_change_the_answer():
    """confirm mode "fit" (refits faked): every candidate is refitted from its preferred
    start; the other start follows for a refit that ended above the base (no_gain) or
    failed, and, while no candidate has reached the noise, for those that fell short of it.
    Once one reaches the noise, a rival short of it gets no second start (it cannot become
    the answer by being stuck: it would have to beat a fit at the noise)."""
    noise = 0.5e-6
    calls, rivals = [], []

    def run(rmse_first):
        calls.clear()
        rivals.clear()

        def fake_refit(row, which, prior, rival, untie):
            calls.append((row.kind, which, prior is not None))
            rivals.append((row.kind, which, rival))
            r = rmse_first[row.kind]
            r = 0.9 * (r or 2 * noise) if which == (1,) else r
            e = _cf(row.kind, rmse_m=r or 2 * noise)
            e.chi2 = 1000.0 * (e.rmse_m / noise) ** 2
            if r is None:
                e.no_gain = True
            return e
        return _refine(list(rmse_first), noise, fake_refit)

    run({"a": 0.55e-6, "b": 1.5e-6, "c": None})      # a reaches the noise; c ended above
    assert [c for c in calls if c[1] == (1,)] == [("c", (1,), True)]
    # a, once at the noise, is the later refits' rival (they stop when out of its reach)
    chi2_a = pytest.approx(1000.0 * 1.1 ** 2)
    assert rivals == [("a", (0,), None), ("b", (0,), chi2_a), ("c", (0,), chi2_a),
                      ("c", (1,), chi2_a)]
    out = run({"a": 0.9e-6, "b": 1.5e-6, "c": 2e-6})  # none reaches: all get the other start
    assert sorted(c[0] for c in calls if c[1] == (1,)) == ["a", "b", "c"]
    assert all(c[2] for c in calls if c[1] == (1,))    # each against its first fit
    assert all(r is None for *_, r in rivals)          # and with no rival to stop it
    assert [e.rmse_m for e in out] == pytest.approx([0.81e-6, 1.35e-6, 1.8e-6])


def test_a_tied_refit_that_loses_is_run_untied_from_a_one_sided_start(monkeypatch):
    """A pre-tension of 1 / 20 kPa on the axis: its tied refit (sigma_x = sigma_y) cannot
    reach it, and an untied one started equal cannot leave sigma_x = sigma_y (the axis
    response is symmetric in them, so their difference has no first-order effect there).
    A tied refit that is not the BIC winner is run once more untied, the parameter whose
    own column explains most started at that column's estimate, the other a little on; the
    better of the two is kept (marked untied, the tied one's RMSE beside it)."""
    from types import SimpleNamespace
    from taichi_skin import diagnose as dg, fit as fitmod
    from taichi_skin.diagnose.candidates import level_value
    from taichi_skin.diagnose.refit import refit, untied_start
    c = dg.build_candidates(["pretension"])[0]
    lab = {col.amp: col.label for col in c.columns if len(col.amp) == 1}
    row = dg.RankEntry(
        "pretension", estimate={"sigma_x_kPa": 7.0, "sigma_y_kPa": 7.0},
        dtheta_ln=[0.1, 0.0, 0.0], tied=[["sigma_x_kPa", "sigma_y_kPa"]],
        singles=[{"column": lab[("sigma_x_kPa",)], "explained": 0.5, "coef": 3.0},
                 {"column": lab[("sigma_y_kPa",)], "explained": 0.6, "coef": 2.0}])
    start = untied_start(c, row, {"sigma_x_kPa": 7.0, "sigma_y_kPa": 7.0})
    level = level_value(c.cls.params["sigma_y_kPa"], dg.SCAN_LEVEL)
    assert start["sigma_y_kPa"] == pytest.approx(2.0 * level)       # the better single
    assert start["sigma_x_kPa"] == pytest.approx(
        level_value(c.cls.params["sigma_x_kPa"], dg.LEVELS[-1]))  # a little on
    # refit untie=True: each parameter its own free name, from the base's free values
    scene = _scene()
    N = 600
    ana = dg.Analysis(n_points=N, chi2_actual=1000.0, rmse_actual_m=3e-7, noise_m=3e-7,
                      residual_actual=[np.zeros(N)])
    ctx = _refit_context(scene, ana)
    calls = []

    def fake_fit(sc, ms, free, start=None, bounds=None, **kw):
        calls.append((list(free), dict(start), sc.layers[-1].E_inf_MPa))
        return SimpleNamespace(chi2=700.0, rmse=2.5e-7, values={**start, **{n: 1.0 for n in FREE}},
                               std_error={k: 0.1 for k in start}, warnings=[], n_evaluations=5,
                               status=2, per_measurement=[SimpleNamespace(
                                   data=np.zeros(N), model=np.zeros(N))], scene=sc)
    monkeypatch.setattr(fitmod, "fit", fake_fit)
    e = refit(ctx, c, row, untie=True)
    assert len(calls) == 1 and calls[0][0][len(FREE):] == ["effects.0.sigma_x_kPa",
                                                            "effects.0.sigma_y_kPa"]
    assert calls[0][1]["effects.0.sigma_y_kPa"] == pytest.approx(start["sigma_y_kPa"])
    assert calls[0][2] == pytest.approx(scene.layers[-1].E_inf_MPa)
    assert e.untied and e.tied == [] and e.values["sigma_y_kPa"] != \
        e.values["sigma_x_kPa"]
    # a start where the model fails is moved halfway toward a little on, at most twice
    calls.clear()
    real_fit = fake_fit

    def failing_fit(sc, ms, free, start=None, bounds=None, **kw):
        if start["effects.0.sigma_y_kPa"] > 0.4 * start_y:
            calls.append((list(free), dict(start), None))
            raise fitmod.FitError("the model fails at the start values: diverged")
        return real_fit(sc, ms, free, start, bounds, **kw)
    start_y, little = start["sigma_y_kPa"], start["sigma_x_kPa"]
    monkeypatch.setattr(fitmod, "fit", failing_fit)
    e = refit(ctx, c, row, untie=True)
    ys = [cl[1]["effects.0.sigma_y_kPa"] for cl in calls]
    assert ys == pytest.approx([start_y, 0.5 * (start_y + little),
                                0.25 * (start_y + 3 * little)])
    assert e.status == "ok" and e.start["sigma_y_kPa"] == pytest.approx(start_y)
    start_y = 0.0                                            # never runs: reported failed
    calls.clear()
    e = refit(ctx, c, row, untie=True)
    assert len(calls) == 3 and e.status.startswith("refit failed")
    monkeypatch.setattr(fitmod, "fit", fake_fit)
    # confirm: only a tied entry that is not the winner; the better refit kept
    noise = 0.5e-6
    log = []

    def run(bic, untied_chi2):
        log.clear()

        def fake_refit(row, which, prior, rival, untie):
            kind = row.kind
            log.append((kind, untie))
            chi2 = untied_chi2 if untie else 1000.0 + bic[kind]
            return _cf(kind, rmse_m=noise, chi2=chi2, delta_bic=chi2 - 1100.0,
                       tied=[] if untie or kind != "p" else [["sigma_x_kPa", "sigma_y_kPa"]],
                       untied=untie)
        return {e.kind: e for e in _refine(list(bic), noise, fake_refit)}
    out = run({"v": -50.0, "p": -10.0}, 900.0)         # the tied one loses: untied, wins
    assert ("p", True) in log and out["p"].untied and out["p"].chi2 == 900.0
    assert out["p"].tied_refit_rmse_m == noise
    out = run({"v": -50.0, "p": -10.0}, 995.0)         # untied no better: the tied kept
    assert ("p", True) in log and not out["p"].untied and out["p"].chi2 == 990.0
    run({"v": -5.0, "p": -10.0}, 900.0)                # the tied one wins: left as it is
    assert ("p", True) not in log


def test_a_refit_stopped_by_its_limit_within_reach_runs_on():
    """confirm mode "fit" (refits faked): a refit behind the best that hit its evaluation
    limit (fit status 0) and whose Gauss-Newton forecast comes within 10 BIC units of the
    best runs on once from where it stopped (and may win); one whose forecast is far, or
    that converged, does not; one still unsettled after that is named beside the winner."""
    from types import SimpleNamespace
    from taichi_skin.diagnose import rules
    noise = 0.5e-6
    first = {"a": (-100.0, 2, 1000.0), "b": (-80.0, 0, 1060.0), "c": (-60.0, 0, 1139.0),
             "d": (-70.0, 2, 1000.0)}          # delta_bic, fit status, chi2 forecast
    calls = []

    def fake_refit(row, which, prior, rival, untie):
        kind = row.kind
        calls.append((kind, which))
        dbic, st, fc = first[kind] if which != (2,) else (after, 2 if after < -100 else 0, 1060.0)
        chi2 = 1100.0 + (dbic + 100.0)
        return _cf(kind, rmse_m=noise, chi2=chi2, delta_bic=dbic,
                   fit=SimpleNamespace(status=st, chi2=chi2, chi2_forecast=fc))
    after = -105.0                               # run on, it overtakes the first
    out = _refine(list(first), noise, fake_refit)
    assert [c for c in calls if c[1] == (2,)] == [("b", (2,))]
    b = next(e for e in out if e.kind == "b")
    assert b.resumed and not b.unsettled and b.delta_bic == -105.0
    calls.clear()
    after = -82.0                                # run on, still at its limit, still in reach
    out = _refine(list(first), noise, fake_refit)
    b = next(e for e in out if e.kind == "b")
    assert b.unsettled
    win = next(e for e in out if e.kind == "a")
    assert [cf.kind for cf in rules.inseparable(win, out, noise)] == ["b"]


def test_rivals_that_both_reach_the_noise_are_reported_inseparable():
    """Two confirmed effects that both reach the noise with BICs less than 10 apart explain
    the data equally well: the verdict names the rival; 10 or more apart, the data decide;
    a rival above the noise is no rival when the winner reaches it."""
    from dataclasses import replace
    from taichi_skin.diagnose import rules
    noise = 0.5e-6
    win = _cf(kind="second_maxwell", rmse_m=0.50e-6, delta_bic=-800.0)
    near = _cf(kind="volumetric_creep", rmse_m=0.51e-6, delta_bic=-795.0)
    far = _cf(kind="volumetric_creep", rmse_m=0.55e-6, delta_bic=-700.0)
    above = _cf(kind="strain_stiffening", rmse_m=0.9e-6, delta_bic=-799.0)
    assert rules.inseparable(win, [win, near, above], noise) == [near]
    assert rules.inseparable(win, [win, far, above], noise) == []
    # neither reaches the noise: a rival within 1.2x the winner's RMSE is as plausible
    w2 = replace(win, rmse_m=2e-6)
    assert rules.inseparable(w2, [w2, replace(above, rmse_m=2.3e-6)], noise) != []


def test_candidate_columns():
    """Every built-in effect gets columns at 1, 1/4, 1/16 of its typical size; a time-like
    shape parameter (tau2) is scanned over the protocol's time scales; amplitude params are
    those that switch the effect on by themselves."""
    from taichi_skin import diagnose as dg
    cands = {c.kind: c for c in dg.build_candidates(None, None, [(RAMP, DWELL, RETURN)])}
    assert len(cands) == 8
    sm = cands["second_maxwell"]
    assert sm.amp == ["E2_MPa"] and sm.shape == ["tau2_s"]
    taus = sorted(col.shape["tau2_s"] for col in sm.columns if col.shape)
    assert taus[0] <= 0.3 and taus[-1] >= 20 and len(taus) == 5
    assert cands["pretension"].amp == ["sigma_x_kPa", "sigma_y_kPa"]
    for c in cands.values():
        levels = sorted({col.level for col in c.columns if not col.shape and len(col.amp) ==
                         len(c.amp) and col.level > 0})
        assert levels == [0.0625, 0.25, 1.0], c.kind
    # a ratio with off = 1 and room on both sides is switched on below off as well
    vc = sorted(col.values["tau_v_ratio"] for col in cands["volumetric_creep"].columns)
    assert vc[0] == pytest.approx(0.1) and vc[1] == pytest.approx(10 ** -0.25) and vc[-1] == 10
    assert all(col.level > 0 for k, c in cands.items() if k != "volumetric_creep"
               for col in c.columns)


def test_fingerprints_on_a_cheaper_lattice_keep_the_base_curve_on_the_scenes():
    """jacobian_lattice: the residual's base curve is the scene lattice's; the Jacobian and
    the effect columns are the cheaper lattice's own, scaled by the least-squares ratio of
    the two base curves; a measurement-side column stays exact (the scene lattice's base)."""
    from taichi_skin import diagnose as dg
    from taichi_skin.diagnose.fingerprints import observe_post_hoc
    from taichi_skin.forward import solve_members
    template = _meas(np.zeros_like(T), 0, "template")
    kinds = ["second_maxwell", "sensor_drift"]
    cheap = dg.fingerprints(_scene(), [template], FREE,
                            options=dg.DiagnoseOptions(candidates=kinds))
    fp = dg.fingerprints(_scene("coarse"), [template], FREE, options=dg.DiagnoseOptions(
        candidates=kinds, jacobian_lattice="tiny"))
    assert fp.column_lattice == "tiny" and cheap.column_lattice is None
    assert fp.scene.lattice.preset == "coarse"
    run = solve_members(fp.scene, [{}])[0]
    assert np.max(np.abs(fp.base[0] - run.deflection_at(T))) < 1e-9
    uc, ut = fp.base[0], cheap.base[0]
    assert np.max(np.abs(uc - ut)) > 0.05 * uc.max()          # the lattices differ
    scale = fp.column_scale[0]
    assert scale == pytest.approx(uc @ ut / (ut @ ut), rel=1e-12) and scale > 1.05
    assert np.allclose(fp.jac[0], scale * cheap.jac[0], rtol=0, atol=1e-12)
    for ca, cb in zip(fp.candidates, cheap.candidates):
        for x, y in zip(ca.columns, cb.columns):
            want = (observe_post_hoc(ca.cls, x.values, run, fp.scene, template)
                    if ca.cls.hook == "measurement" else scale * y.curve[0])
            assert np.allclose(x.curve[0], want, rtol=0, atol=1e-12), x.label
    with pytest.raises(dg.DiagnoseError, match="jacobian_lattice: unknown preset 'huge'"):
        dg.fingerprints(_scene(), [template], FREE, options=dg.DiagnoseOptions(
            candidates=kinds, jacobian_lattice="huge"))


def test_cli_one_line_error(tmp_path, capsys):
    """taichi-skin diagnose with an unknown free parameter: one line, exit 2 (no solve)."""
    from taichi_skin.cli import main
    from taichi_skin.measurements import write_measurement
    p = write_measurement(tmp_path / "d.csv", T, np.zeros_like(T) + 1e-6,
                          meta={"ramp_s": RAMP, "dwell_s": DWELL, "return_s": RETURN})
    rc = main(["diagnose", str(YOUNG), str(p), "--free", "HY.E_nope_MPa", "--lattice", "tiny",
               "--no-floor", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "HY.E_nope_MPa" in err, err


# ------------------------------------------------------------------- the slow matrix
@pytest.fixture(scope="module")
def model_all():
    from taichi_skin import diagnose as dg
    template = _meas(np.zeros_like(T), 0, "template")
    hidden = {**HIDDEN, **SLOW_HIDDEN}
    extra = [{}] + [{"effects": [{"kind": k, **v}]} for k, v in hidden.items()]
    extra.append({"effects": [{"kind": "second_maxwell", **HIDDEN["second_maxwell"]},
                              {"kind": "valve_lag", **HIDDEN["valve_lag"]}]})
    fp = dg.fingerprints(_scene(SLOW_LATTICE), [template], FREE, extra_members=extra)
    return fp, _truths(fp, ["none", *hidden, "two"])


@pytest.mark.slow
@pytest.mark.parametrize("kind", [*HIDDEN, *SLOW_HIDDEN])
def test_matrix_all_seven(model_all, kind, capsys):
    """Each of the seven effects hidden: flagged, ranked, confirmed (mode auto: linear, and
    fit.py refits of the top 3 where no linear estimate reaches the noise). Printed: the
    ranking, for the record of which effects the short protocol can tell apart."""
    from taichi_skin import diagnose as dg
    fp, truths = model_all
    m = _meas(truths[kind], 21, kind)
    ana = dg.analyse(fp, [m])
    confs = dg.confirm(fp, ana, _opts("auto", max_iter=8))
    v = dg.verdict(ana, confs)
    raw = np.sqrt(np.mean((truths[kind] - truths["none"]) ** 2))
    with capsys.disabled():
        print(f"\n[{kind}] raw RMS {raw * 1e6:.2f} um, after linear base refit "
              f"{ana.rmse_lin_m * 1e6:.2f} um; verdict {v.code} {v.winner}")
        for r in ana.ranking[:4]:
            print(f"   {r.rank}. {r.kind:20s} EF {r.explained:.4f}")
        for c in confs:
            print(f"   confirm {c['kind']:20s} ({c['mode']}) "
                  f"RMSE {c.rmse_m * 1e6:.3f} um "
                  f"dBIC {_nan(c.delta_bic):+.1f} {c.values}")
    assert raw >= 5 * NOISE
    assert ana.systematic or ana.rmse_lin_m < 1.1 * NOISE   # absorbed by the refit
    if ana.rmse_lin_m >= 2 * NOISE:        # what the base cannot absorb must be found
        assert ana.systematic
        # the ranking's first, or the refits' choice where they overrule it
        assert kind in (ana.ranking[0].kind, v.winner), ana.ranking[0].kind
        assert v.code == "missing_physics" and v.winner == kind, v.text
        win = next(c for c in confs if c.kind == kind)
        assert win.rmse_m <= 1.3 * NOISE, (win.rmse_m, win.values)


@pytest.mark.slow
def test_two_effects_in_two_rounds(model_all, tmp_path):
    """second_maxwell and valve_lag hidden at once: diagnose_loop finds both (confirmation
    auto: linearised refits, fit.py refits where those do not reach the noise; in round 2
    the linearised ones do not: the slow branch's tau2 equals the 3 s return and is held
    against a linear valve lag, so incomplete_recovery came out ahead with linear refits
    only, the second Maxwell branch named beside it)."""
    from taichi_skin import diagnose as dg
    fp, truths = model_all
    m = _meas(truths["two"], 31, "two_effects")
    res = dg.diagnose_loop(fp.scene, [m], FREE, rounds=2, fit_base=False,
                           options=_opts("auto"), out=tmp_path / "loop")
    found = [r.winner for r in res]
    assert set(found) == {"second_maxwell", "valve_lag"}, [r.verdict for r in res]
    assert res[-1].ladder[-1][1] <= 1.3 * NOISE, res[-1].ladder
    assert (tmp_path / "loop" / "ladder.png").exists()


@pytest.mark.slow
def test_blind_pipeline_with_fit(tmp_path):
    """The whole pipeline: synthetic data with a hidden valve lag, fit.fit of the base, then
    diagnose with fit.py refits of the top 3 and the error floor (steps and solver)."""
    from taichi_skin import diagnose as dg
    from taichi_skin.fit import FitOptions, fit
    from taichi_skin.scene_overrides import apply_overrides
    from taichi_skin.simulate import Simulation
    scene = _scene(SLOW_LATTICE)
    truth = Simulation(scene, [{}, {"effects": [{"kind": "valve_lag", **HIDDEN["valve_lag"]}]}],
                       quiet=True).run()[1]
    m = _meas(truth.deflection_at(T), 41, "valve_blind")
    start = apply_overrides(scene, {"layers.HY.E_inf_MPa": 0.0022})    # not the truth
    fr = fit(start, [m], FREE, options=FitOptions(max_iter=8))
    fitted = apply_overrides(start, fr.overrides)
    res = dg.diagnose(fitted, [m], FREE, out=tmp_path / "blind",
                      options=_opts("fit", floor=("steps", "solver"), max_iter=8))
    assert res.code == "missing_physics" and res.winner == "valve_lag", res.verdict
    win = next(c for c in res.confirmations if c.kind == "valve_lag")
    assert win.rmse_m <= 1.3 * NOISE
    assert res.floor.floor_m < 0.5 * NOISE
    assert len(res.confirmations) >= 3


@pytest.mark.slow
def test_cli_diagnose(tmp_path, capsys):
    from taichi_skin.cli import main
    from taichi_skin.measurements import write_measurement
    from taichi_skin.simulate import Simulation
    truth = Simulation(_scene(), [{}, {"effects": [{"kind": "valve_lag",
                                                     **HIDDEN["valve_lag"]}]}],
                       quiet=True).run()[1]
    u = truth.deflection_at(T)
    from taichi_skin.curves import synth_noise
    p = write_measurement(tmp_path / "valve.csv", T, synth_noise(u, T, 0.5, 0.0, 3),
                          meta={"ramp_s": RAMP, "dwell_s": DWELL, "return_s": RETURN,
                                "flux_nl_min": 20.0})
    scene_file = tmp_path / "scene.toml"
    from taichi_skin.scene_toml import scene_to_toml
    scene_file.write_text(scene_to_toml(_scene()), encoding="utf-8")
    rc = main(["diagnose", str(scene_file), str(p), "--free", *FREE, "--no-floor",
               "--confirm", "linear", "--out", str(tmp_path / "d"), "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0 and "valve_lag" in out and "report" in out, out
    assert (tmp_path / "d" / "report.md").exists()

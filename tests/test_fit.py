"""Parameter fitting: round trip on synthetic data, joint fits of two protocols, the start at
the truth, trial-set ranking, the written outputs and the command line.

Short protocol (2 s ramp, dwell, 3 s return, adaptive steps) on the tiny lattice, 50 Hz data
with 0.5 um white noise, the young set with eta_d raised to 2e-3 MPa s (tau_d = 1 s, a creep
time of ~2.5 s) so that HY.E_inf, E1 and eta_d are all identifiable on it. Every model run of
this file goes through two Simulations (one per dwell, 4 members each) that the fit module
keeps for the process: the kernels compile twice in all.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from taichi_skin import fit as F
from taichi_skin import forward
from taichi_skin.curves import synth_noise
from taichi_skin.measurements import Measurement, Protocol, read_measurement, write_measurement
from taichi_skin.scene import load_scene

ROOT = Path(__file__).resolve().parents[1]
YOUNG = ROOT / "scenes" / "young_in_vivo.toml"
TRUTH = {"HY.E_inf_MPa": 0.002, "all.E1_MPa": 2.9e-3, "all.eta_d_MPa_s": 2e-3}
FREE = list(TRUTH)
NOISE_UM = 0.5
RATE_HZ = 50.0
RAMP, RETURN = 2.0, 3.0
DWELL_A, DWELL_B = 1.0, 2.5


@pytest.fixture(scope="module")
def scene():
    ov = {"name": "fit_test", "lattice.preset": "tiny", "schedule.ramp_s": RAMP,
          "schedule.dwell_s": DWELL_A, "schedule.return_s": RETURN, "schedule.adaptive": True}
    ov.update({f"layers.{l}.eta_d_MPa_s": TRUTH["all.eta_d_MPa_s"] for l in ("SC", "VE", "DE", "HY")})
    return load_scene(YOUNG, ov)


def _synth(tmp, scene, dwell, seed):
    """Synthetic measurement of the true parameters on (RAMP, dwell, RETURN), written and read."""
    t = np.arange(0.0, RAMP + dwell + RETURN + 1e-9, 1.0 / RATE_HZ)
    proto = Protocol(RAMP, dwell, RETURN, scene.jet.flux_nl_min)
    blank = Measurement("blank", "", t, np.zeros_like(t), protocol=proto)
    # 1 + 3 members: the fits below reuse this Simulation and its compiled kernels
    u = F.predict(scene, [blank], TRUTH, n_members=1 + len(FREE))[0]
    meta = {"subject": "synthetic", "ramp_s": RAMP, "dwell_s": dwell, "return_s": RETURN,
            "flux_nl_min": scene.jet.flux_nl_min, "notes": f"{NOISE_UM} um noise, seed {seed}"}
    path = write_measurement(tmp / f"dwell_{dwell:g}s.csv", t, synth_noise(u, t, NOISE_UM, seed=seed),
                             meta=meta)
    return read_measurement(path)


@pytest.fixture(scope="module")
def data(scene, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fit_data")
    return {"A": _synth(tmp, scene, DWELL_A, seed=11), "B": _synth(tmp, scene, DWELL_B, seed=12)}


@pytest.fixture(scope="module")
def fits_at_truth(scene, data):
    """Fits started at the true values: dwell A alone, dwell B alone, both jointly."""
    return {k: F.fit(scene, ms, FREE, options=F.FitOptions(max_iter=6))
            for k, ms in (("A", [data["A"]]), ("B", [data["B"]]), ("AB", [data["A"], data["B"]]))}


@pytest.fixture(scope="module")
def fit_off(scene, data, tmp_path_factory):
    """Round trip: the fit of dwell A from a start 30 % off, with dwell B as holdout."""
    start = {"HY.E_inf_MPa": 1.3 * TRUTH["HY.E_inf_MPa"], "all.E1_MPa": 0.7 * TRUTH["all.E1_MPa"],
             "all.eta_d_MPa_s": 1.3 * TRUTH["all.eta_d_MPa_s"]}
    out = tmp_path_factory.mktemp("fit_out")
    res = F.fit(scene, [data["A"]], FREE, start=start, holdout=[data["B"]], out=out,
                options=F.FitOptions(max_iter=15))
    return res, out


def test_names_units_and_paper_sets(scene):
    p = F.resolve_free(scene, "all.E1_MPa")
    assert p.keys == tuple(f"layers.{l}.E1_MPa" for l in ("SC", "VE", "DE", "HY"))
    assert p.value == 2.9e-3 and p.unit == "MPa"
    assert F.resolve_free(scene, "HY.E_inf_MPa").keys == ("layers.HY.E_inf_MPa",)
    assert F.resolve_free(scene, "jet.peak_pressure_Pa").value == pytest.approx(7278, rel=1e-3)
    assert F.unit_of("layers.HY.eta_d_MPa_s") == "MPa s" and F.unit_of("jet.width_mm") == "mm"
    with pytest.raises(F.FitError, match="layers differ"):
        F.resolve_free(scene, "all.E_inf_MPa")           # E_i differ per layer
    with pytest.raises(F.FitError, match="shared by the ensemble"):
        F.resolve_free(scene, "schedule.dwell_s")
    with pytest.raises(F.FitError, match="not a layer key"):
        F.resolve_free(scene, "HY.E_MPa")
    young = F.paper_sets("young")
    assert list(young) == ["set2", "set3", "set5"]
    assert young["set3"]["layers.DE.E_inf_MPa"] == 0.04
    assert young["set5"]["layers.SC.E1_MPa"] == 2.9e-3 and young["set5"]["layers.HY.nu"] == 0.45
    elderly = F.paper_sets("elderly")
    assert list(elderly) == ["set101", "set102", "set111"]
    assert elderly["set111"]["layers.VE.eta_d_MPa_s"] == 0.02
    assert F.paper_relative_errors("elderly")["set111"] == 0.0311


def test_fit_options_hold_the_defaults_and_are_frozen():
    """FitOptions: the fit's defaults in one frozen value, varied by dataclasses.replace."""
    import dataclasses
    o = F.FitOptions()
    assert (o.lattice, o.max_iter, o.tolerance, o.step, o.ftol, o.xtol, o.gtol) == \
        (None, 20, F.FIT_TOLERANCE, F.FD_STEP, 1e-4, 1e-4, 1e-8)
    assert (o.check_lattice, o.jacobian_lattice, o.rival_chi2, o.settle_gain, o.quiet) == \
        (None, None, None, F.SETTLE_GAIN, True)
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.max_iter = 3
    assert dataclasses.replace(o, max_iter=3).max_iter == 3 and o.max_iter == 20


def test_round_trip_from_30_percent_off(fit_off):
    res, _ = fit_off
    for name, true in TRUTH.items():
        v, se = res.values[name], res.std_error[name]
        assert se / v < 0.10, (name, v, se)
        assert abs(v - true) < 2 * se, (name, v, se, true)
    assert res.verdict == "consistent with noise", res.verdict
    assert res.status > 0 and res.n_evaluations <= 15
    rmse = [i.rmse_m for i in res.iterations]
    assert rmse[-1] < 0.05 * rmse[0]                     # the error falls ...
    assert rmse[-1] * 1e6 == pytest.approx(NOISE_UM, rel=0.2)   # ... to the noise
    assert not [w for w in res.warnings if "bound" in w or "ill-conditioned" in w], res.warnings
    # holdout: the other dwell predicted from the fitted values, down to the noise
    assert res.holdout[0].metrics["rmse"] * 1e6 == pytest.approx(NOISE_UM, rel=0.3)


def test_outputs_rerun_the_fit(fit_off, scene):
    res, out = fit_off
    for f in ("fitted_scene.toml", "parameters.csv", "correlation.csv", "fit.md", "fit.json",
              "error_per_iteration.png"):
        assert (out / f).is_file(), f
    again = load_scene(out / "fitted_scene.toml")
    assert again == res.scene                           # the TOML is the fitted scene
    assert again.layer("HY").E_inf_MPa == res.values["HY.E_inf_MPa"]
    assert {l.E1_MPa for l in again.layers} == {res.values["all.E1_MPa"]}
    assert again.solver.tolerance == F.FIT_TOLERANCE
    rows = list(csv.DictReader(open(out / "parameters.csv")))
    assert [r["name"] for r in rows] == FREE
    assert rows[2]["unit"] == "MPa s" and float(rows[2]["std_error"]) > 0
    corr = list(csv.reader(open(out / "correlation.csv")))
    assert corr[0] == ["parameter", *FREE] and float(corr[1][1]) == 1.0
    name = res.per_measurement[0].name
    for f in ("overlay.png", "residual.png", "metrics.json", "metrics.md", "scene.toml", "model.csv"):
        assert (out / "compare" / name / f).is_file(), f
    assert (out / "holdout" / res.holdout[0].name / "overlay.png").is_file()
    js = json.loads((out / "fit.json").read_text())
    assert js["n_evaluations"] == res.n_evaluations and js["verdict"] == res.verdict
    assert "Correlation" in (out / "fit.md").read_text()


def test_joint_fit_of_two_dwells_narrows_eta_d(fits_at_truth):
    se = {k: r.std_error["all.eta_d_MPa_s"] for k, r in fits_at_truth.items()}
    assert se["AB"] < min(se["A"], se["B"]), se
    joint = fits_at_truth["AB"]
    assert joint.n_solves == 2 * joint.n_evaluations          # one ensemble per protocol
    assert len(joint.per_measurement) == 2
    for name, true in TRUTH.items():
        assert abs(joint.values[name] - true) < 2.5 * joint.std_error[name], name


def test_start_at_truth_converges_fast_to_the_noise(fits_at_truth):
    res = fits_at_truth["A"]
    assert res.status > 0 and res.n_evaluations <= 4, (res.n_evaluations, res.message)
    assert res.rmse * 1e6 == pytest.approx(NOISE_UM, rel=0.2)
    assert res.reduced_chi2 == pytest.approx(1.0, rel=0.3)   # the noise estimate weighs right
    assert res.n_member_runs == res.n_evaluations * (1 + len(FREE))
    for name, true in TRUTH.items():
        assert res.values[name] == pytest.approx(true, rel=3 * res.std_error[name] / true)


def test_a_fit_stops_when_a_rival_is_out_of_reach(fit_off, fits_at_truth, scene, data):
    """rival_chi2: the 30 %-off fit against a rival 100x better than the noise allows stops
    (this Gauss-Newton converges in a few steps: where it would have ended) at an accepted
    iterate, marked; against a reachable rival (its own optimum) a fit runs as without one."""
    res, _ = fit_off
    # converged: the Gauss-Newton forecast at the end has (almost) nothing left to gain
    assert res.chi2 - 1.0 < res.chi2_forecast <= res.chi2 * (1 + 1e-12)
    start = {k: res.start[k] for k in FREE}
    stop = F.fit(scene, [data["A"]], FREE, start=start,
                 options=F.FitOptions(max_iter=15, rival_chi2=0.01 * res.chi2,
                                      settle_gain=None))   # (it settles, else)
    assert stop.status == F.STATUS_OUT_OF_REACH and "out of reach" in stop.message
    assert any("stopped without converging" in w for w in stop.warnings)
    assert 2 <= len(stop.iterations) and stop.n_evaluations < 15     # before its limit
    assert stop.rmse == stop.iterations[-1].rmse_m             # the last accepted iterate
    assert stop.chi2 > 2 * 0.01 * res.chi2
    near = F.fit(scene, [data["A"]], FREE,
                 options=F.FitOptions(max_iter=6, rival_chi2=fits_at_truth["A"].chi2))
    assert near.status > 0 and near.n_evaluations == fits_at_truth["A"].n_evaluations
    for k, v in fits_at_truth["A"].values.items():      # reruns agree to round-off
        assert near.values[k] == pytest.approx(v, rel=1e-9), k


def test_start_models_replace_the_first_solve(scene, data):
    """The start's curves handed in (the diagnosis's path solve) give the same first
    evaluation as solving it, one ensemble solve fewer; a wrong shape is refused."""
    m = data["A"]
    base = forward.loop_scene(scene, None, F.FIT_TOLERANCE)
    params = [F.resolve_free(base, n) for n in FREE]
    p0 = np.array([TRUTH[n] for n in FREE])
    g = forward.protocol_groups(base, [m])
    solved = F.Problem(g, params, p0, jacobian_groups=g)
    ev = solved.evaluate(np.zeros(len(FREE)))
    reused = F.Problem(g, params, p0, jacobian_groups=g, start_models={id(m): ev.models[0]})
    ev2 = reused.evaluate(np.zeros(len(FREE)))
    assert ev2.reused and not ev.reused
    assert reused.n_solves == solved.n_solves - 1 == 1           # the Jacobian's alone
    assert np.array_equal(ev2.r, ev.r)
    # the Jacobian's ensemble, solved again: the same to within the solver's tolerance over
    # the step (tol / h = 1e-8 / 1e-3 = 1e-5 of the largest entry; asserted 10x tighter).
    # Not bit-equal: the multithreaded force sums round differently from run to run
    # (measured 1.4e-10 and, in a later CI run, 1.03e-8)
    dJ = np.abs(ev2.J_cheap - ev.J_cheap).max() / np.abs(ev.J_cheap).max()
    assert dJ < 0.1 * F.FIT_TOLERANCE / F.FD_STEP, dJ
    with pytest.raises(F.FitError, match="start_models: one curve per measurement"):
        F.fit(scene, [m], FREE, start_models=[np.zeros(3)])


def test_a_negative_parameter_keeps_its_sign(scene, data):
    """A signed effect parameter below 0 (a downward sensor drift) is fitted as
    ln(p / p_start): from -0.2 um/s it comes back at the data's -0.6 um/s; bounds must lie on
    its side of 0 (the defaults do)."""
    from taichi_skin.scene_overrides import apply_overrides
    m = data["A"]
    drift = lambda d: apply_overrides(scene, {"effects": [  # noqa: E731
        {"kind": "sensor_drift", "drift_um_per_s": d}]})
    u = F.predict(drift(-0.6), [m])[0]
    noisy = Measurement("drift", "", m.time_s, synth_noise(u, m.time_s, NOISE_UM, seed=5),
                        protocol=m.protocol)
    name = "effects.0.drift_um_per_s"
    start = drift(-0.2)                   # the fixture's scene holds the true material
    fr = F.fit(start, [noisy], [name], options=F.FitOptions(max_iter=8))
    v, se = fr.values[name], fr.std_error[name]
    assert v < 0 and se > 0 and abs(v + 0.6) < max(4 * se, 0.01), (v, se, fr.message)
    assert fr.bounds[name][0] < v < fr.bounds[name][1] <= 0
    with pytest.raises(F.FitError, match="on its own side of 0"):
        F.fit(start, [noisy], [name], bounds={name: (-1.0, 0.5)},
              options=F.FitOptions(max_iter=1))


def test_default_bounds_of_an_effect_stay_inside_its_param_bounds(scene):
    """A fitted scene file must load again (scene files are checked against the effects'
    Param bounds): a drift from 1 um/s may go up to 50 um/s, its Param's upper bound, not to
    1 x 100."""
    from taichi_skin.scene_overrides import apply_overrides
    sc = apply_overrides(scene, {"effects": [{"kind": "sensor_drift", "drift_um_per_s": 1.0}]})
    name = "effects.0.drift_um_per_s"
    bounds = F.effect_default_bounds(sc, [F.resolve_free(sc, name)], {name: 1.0})
    assert bounds == {name: pytest.approx((0.01, 50.0))}
    assert F.effect_default_bounds(sc, [F.resolve_free(sc, name)], {name: -0.2}) == \
        {name: pytest.approx((-20.0, -0.002))}                 # inside: the usual defaults


def test_a_fit_settles_where_its_forecast_gains_nothing(fit_off, scene, data):
    """settle_gain: the 30 %-off fit stops at the first accepted iterate whose Gauss-Newton
    forecast gains less than 0.1 x the reduced chi2, evaluations earlier than the optimiser's
    own ftol (that tests a gain made) and at the same optimum to well inside its errors."""
    res, _ = fit_off
    assert res.status == F.STATUS_SETTLED and "settled" in res.message, res.message
    dof = len(res.per_measurement[0].t) - len(FREE)
    assert res.chi2 - res.chi2_forecast < F.SETTLE_GAIN * res.chi2 / dof
    free_run = F.fit(scene, [data["A"]], FREE, start={k: res.start[k] for k in FREE},
                     options=F.FitOptions(max_iter=15, settle_gain=None))
    assert free_run.status in (1, 2, 3, 4) and free_run.n_evaluations > res.n_evaluations
    for k in FREE:
        assert abs(res.values[k] - free_run.values[k]) < 0.5 * res.std_error[k], k


def _check_reach(chi2_path, J, r, max_iter, n_ev, rival):
    """check_reach at an accepted iterate: its chi2 history, Jacobian and residual there,
    after n_ev of max_iter evaluations."""
    ev = F.Evaluation(index=n_ev - 1, x=np.zeros(J.shape[1]), values=[], ok=True, r=r,
                      chi2=float(r @ r), J=J)
    F.check_reach(ev, chi2_path, rival, max_iter - n_ev)


def test_out_of_reach_needs_both_the_forecast_and_the_pace():
    """check_reach: the Gauss-Newton optimum |r + J d|^2 and the pace (chi2 - evaluations
    left x last gain) must both stay above 2x the rival's chi2 for the fit to stop."""
    rng = np.random.default_rng(3)
    J = rng.normal(size=(200, 2))
    stuck = rng.normal(size=200) * 3.0                 # a misfit J cannot absorb: chi2 ~ 1800
    stuck -= J @ np.linalg.lstsq(J, stuck, rcond=None)[0]
    c = float(stuck @ stuck)
    with pytest.raises(F.OutOfReach, match="out of reach"):   # slow pace, forecast far above
        _check_reach([c + 5.0, c], J, stuck, 8, 4, rival=200.0)
    _check_reach([c + 2000.0, c], J, stuck, 8, 4, rival=200.0)    # a large last gain: go on
    movable = stuck + J @ np.array([5.0, -3.0])        # J can take it back to chi2 c
    _check_reach([float(movable @ movable) + 5.0, float(movable @ movable)], J,
                 movable, 8, 4, rival=0.6 * c)         # forecast c < 2 x rival: go on
    _check_reach([c], J, stuck, 8, 1, rival=200.0)     # the start alone: no pace yet


def test_evaluate_sets_ranks_the_truth_first(scene, data):
    sets = {"truth": TRUTH, "stiffer_HY": {**TRUTH, "HY.E_inf_MPa": 0.0024},
            "slow": {**TRUTH, "all.eta_d_MPa_s": 6e-3}}
    rows = F.evaluate_sets(scene, [data["A"]], sets)
    by = {r.name: r for r in rows}
    assert by["truth"].rank_rmse == 1 and by["truth"].rmse_m * 1e6 < 0.6
    assert by["truth"].abs_e_rel < by["stiffer_HY"].abs_e_rel
    assert [r.rank_e_rel for r in rows] == [1, 2, 3]
    assert by["stiffer_HY"].e_rel > 0                       # a stiffer model deflects less
    assert "truth" in F.format_sets(rows)


def test_cli_fit(scene, data, tmp_path, capsys):
    from taichi_skin.cli import main
    from taichi_skin.scene_toml import scene_to_toml
    path = tmp_path / "scene.toml"
    path.write_text(scene_to_toml(scene))      # the same scene: the kept Simulation is reused
    rc = main(["fit", str(path), data["A"].path, "--free", ",".join(FREE), "--lattice", "tiny",
               "--max-iter", "1", "--check-lattice", "coarse", "--out", str(tmp_path / "out"),
               "--quiet"])
    text = capsys.readouterr().out
    assert rc == 0
    assert all(name in text for name in FREE) and "verdict:" in text
    assert (tmp_path / "out" / "fit.md").is_file()
    # the final check on a finer lattice: the tiny lattice is far too stiff in SC bending
    # (-40 % on the small-strain deflection), so the check must flag a lattice bias
    assert "check on the coarse lattice" in text and "lattice bias" in text, text
    md = (tmp_path / "out" / "fit.md").read_text()
    assert "## Check on the coarse lattice" in md
    check = json.loads((tmp_path / "out" / "fit.json").read_text())["lattice_check"]
    assert check["rows"][0]["max_deflection_change"] > 0.1
    rc = main(["fit", str(path), data["A"].path, "--free", "HY.E_MPa", "--lattice", "tiny"])
    assert rc == 2 and "not a layer key" in capsys.readouterr().err


def test_check_lattice_default_is_the_next_finer():
    """taichi-skin fit --check-lattice finer (default): one preset above the fit's."""
    import taichi_skin
    from taichi_skin.cli import _check_lattice
    from taichi_skin.scene_overrides import apply_overrides
    sc = taichi_skin.load_scene(ROOT / "scenes" / "young_in_vivo.toml")
    got = [_check_lattice("finer", apply_overrides(sc, {"lattice.preset": p}))
           for p in ("tiny", "coarse", "standard", "fine")]
    assert got == ["coarse", "standard", "fine", None]
    assert _check_lattice("none", sc) is None and _check_lattice("fine", sc) == "fine"


@pytest.mark.slow
def test_jacobian_from_a_cheaper_lattice(scene, tmp_path):
    """Coarse-lattice data fitted on the coarse lattice with the Jacobian from the tiny one
    (scaled, secant-corrected): it ends where fit promises to settle, checked with the exact
    coarse Jacobian at the result: the Gauss-Newton forecast from there gains under
    SETTLE_GAIN x the reduced chi2 (the optimum within sqrt(0.1) = 0.32 standard errors,
    Mahalanobis; the fit itself judged it with the cheap Jacobian), and the RMSE is at the
    noise. (Until session 17 this asked 0.2 standard errors per parameter, a bound older
    than the settle rule; with the scaled cheap Jacobian the fit settled at 0.23, 0.05 and
    0.07 of them.)"""
    from taichi_skin.scene_overrides import apply_overrides
    coarse = apply_overrides(scene, {"lattice.preset": "coarse"})
    m = _synth(tmp_path, coarse, DWELL_A, seed=21)
    start = {"HY.E_inf_MPa": 1.3 * TRUTH["HY.E_inf_MPa"], "all.E1_MPa": 0.7 * TRUTH["all.E1_MPa"],
             "all.eta_d_MPa_s": 1.3 * TRUTH["all.eta_d_MPa_s"]}
    res = F.fit(coarse, [m], FREE, start=start,
                options=F.FitOptions(max_iter=15, jacobian_lattice="tiny"))
    assert res.status > 0, res.message
    assert res.rmse * 1e6 == pytest.approx(NOISE_UM, rel=0.2)
    assert res.fit_overrides["jacobian_lattice"] == "tiny"
    assert any("Jacobian from the tiny lattice" in w for w in res.warnings)
    # the exact Jacobian (coarse, forward differences) at the fitted values
    base = forward.loop_scene(coarse, None, F.FIT_TOLERANCE)
    params = [F.resolve_free(base, n) for n in FREE]
    p = np.array([res.values[n] for n in FREE])
    prob = F.Problem(forward.protocol_groups(base, [m]), params, p)
    ev = prob.evaluate(np.zeros(len(FREE)))
    step = -np.linalg.lstsq(ev.J, ev.r, rcond=None)[0]             # in ln p
    se_ln = np.array([res.std_error[n] / res.values[n] for n in FREE])
    gain = ev.chi2 - F.gauss_newton_optimum(ev.J, ev.r)
    dof = ev.r.size - len(FREE)
    assert gain < F.SETTLE_GAIN * ev.chi2 / dof, (gain, ev.chi2 / dof, step, se_ln)
    # and its standard errors near the exact Jacobian's (measured: 0.83-1.13 of them)
    cov = F.uncertainty(ev.J, ev.r, len(FREE)).covariance_log
    assert np.all(np.abs(np.log(se_ln / np.sqrt(np.diag(cov)))) < math.log(1.33)), se_ln


def test_a_cheap_jacobian_is_scaled_by_the_ratio_of_the_two_lattices_curves(scene, data):
    """A stiffer cheap lattice whose curve and changes are both half the fit lattice's: its
    Jacobian handed to the optimiser is the fit lattice's (scaled by 2, the least-squares
    ratio of the two nominal curves), not half of it."""
    m = data["A"]
    base = forward.loop_scene(scene, None, F.FIT_TOLERANCE)
    params = [F.resolve_free(base, n) for n in FREE]
    p0 = np.array([TRUTH[n] for n in FREE])
    g = forward.protocol_groups(base, [m])
    s = forward.measurement_sigma(m)[0]
    t = m.time_s
    fine = 1e-3 * np.sin(np.pi * t / t[-1]) ** 2                  # any curve and changes
    d = [1e-6 * (j + 1) * (t / t[-1]) ** (j + 1) for j in range(len(FREE))]

    def solve(groups, members):
        if len(members) == 1:                                     # the fit lattice's run
            return [[fine / s]], []
        return [[0.5 * fine / s]] + [[0.5 * (fine + dj) / s] for dj in d], []
    prob = F.Problem(g, params, p0, jacobian_groups=g, solve=solve)
    ev = prob.evaluate(np.zeros(len(FREE)))
    assert ev.cheap_scale == pytest.approx(2.0, rel=1e-12)
    want = np.column_stack([-(dj / s) / F.FD_STEP for dj in d])
    # to rounding: the columns are differences of curves 1e3x larger than the changes
    assert np.allclose(ev.J_cheap, want, rtol=0, atol=1e-9 * np.abs(want).max())

"""A diagnosis whose solves fail or that is interrupted (docs/effects.md, "Failed candidates
and partial reports").

A user effect (written into tmp_path, as a user would write one) is a second Maxwell branch
that ruptures above E2 = 1.5e-4 MPa: its modulus turns hugely negative there and the solve
diverges at the first step. Its fingerprints (E2 <= 1e-4 MPa) run; the data hide the
built-in second Maxwell branch at E2 = 3e-4 MPa, so the user effect's linear estimate lies
beyond its rupture and its confirmation diverges. Tiny lattice, the 8-step protocol of
conftest.SHORT_SCHEDULE (1 s ramp, 0.5 s dwell, 1 s return), 100 Hz, 0.5 um noise.
"""
from __future__ import annotations

import numpy as np
import pytest

from conftest import SHORT_SCHEDULE, YOUNG

FREE = ["HY.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"]
T = np.round(np.arange(0.0, 2.5 + 1e-9, 0.01), 10)
HIDDEN = {"E2_MPa": 3e-4, "tau2_s": 1.0}

USER_EFFECT = '''
"""A second Maxwell branch whose network ruptures when it is too stiff."""
from pathlib import Path

import numpy as np

from taichi_skin.effects import Param
from taichi_skin.effects.builtin import SecondMaxwell

E2_RUPTURE_MPA = 1.5e-4
CTRL_C = Path(__file__).with_name("ctrl_c")   # while it exists, the user presses Ctrl-C


class RupturingMaxwell(SecondMaxwell):
    """A second Maxwell branch that ruptures above E2 = 1.5e-4 MPa (its modulus turns hugely
    negative: the solve diverges). Off: E2 = 0."""
    name = "rupturing_maxwell"
    params = {"E2_MPa": Param("MPa", 0.0, 1e-6, 1.0, 1e-4),
              "tau2_s": Param("s", 100.0, 0.05, 1e5, 100.0)}

    def term(self):
        t = super().term()
        self.G2 = self.G2 * np.where(self.v["E2_MPa"] > E2_RUPTURE_MPA, -1e4, 1.0)[:, None]
        return t

    def set_step(self, dt):
        if CTRL_C.exists() and np.any(self.v["E2_MPa"] > E2_RUPTURE_MPA):
            raise KeyboardInterrupt
        super().set_step(dt)
'''


def _meas(u, seed, name):
    from taichi_skin.curves import synth_noise
    from taichi_skin.measurements import Measurement, Protocol
    return Measurement(name, f"<synthetic {name}>", T.copy(), synth_noise(u, T, 0.5, 0.0, seed),
                       protocol=Protocol(1.0, 0.5, 1.0, 20.0))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """The user effect's file, the scene, and fingerprints of [it, second_maxwell] with the
    truth (the built-in branch at HIDDEN) solved along."""
    import taichi_skin
    from taichi_skin import diagnose as dg
    folder = tmp_path_factory.mktemp("user_effect")
    (folder / "rupture.py").write_text(USER_EFFECT, encoding="utf-8")
    kind = f"{folder / 'rupture.py'}:RupturingMaxwell"
    scene = taichi_skin.load_scene(YOUNG, {**SHORT_SCHEDULE, "lattice.preset": "tiny"})
    fp = dg.fingerprints(scene, [_meas(np.zeros_like(T), 0, "template")], FREE,
                         options=dg.DiagnoseOptions(candidates=[kind, "second_maxwell"]),
                         extra_members=[{"effects": [{"kind": "second_maxwell", **HIDDEN}]}])
    assert fp.extra[0][0].status == "ok" and not fp.failed
    return folder, kind, fp, fp.extra[0][0].deflection_at(T)


@pytest.fixture(scope="module")
def diverged(setup, tmp_path_factory):
    """The diagnosis of the hidden branch, the user effect among the candidates."""
    from taichi_skin import diagnose as dg
    folder, kind, fp, truth = setup
    out = tmp_path_factory.mktemp("diverged")
    res = dg.diagnose(fp.scene, [_meas(truth, 3, "hidden_branch")], FREE, fp=fp,
                      options=dg.DiagnoseOptions(confirm_mode="linear", floor=False),
                      out=out / "diag")
    return res, out / "diag"


def test_a_candidate_that_diverges_is_named_and_the_others_judged(setup, diverged):
    """The user effect ranks with the built-in branch (the same fingerprints), but its
    confirmation diverges: recorded with its message and values, the diagnosis goes on and
    names the built-in branch, and the verdict and report say which one could not be
    evaluated and why."""
    folder, kind, fp, truth = setup
    res, out = diverged
    assert {r.kind for r in res.ranking[:2]} == {kind, "second_maxwell"}
    assert res.code == "missing_physics" and res.winner == "second_maxwell", res.verdict
    conf = {c.kind: c for c in res.confirmations}
    assert conf["second_maxwell"].status == "ok"
    assert conf[kind].status.startswith("the model with this effect failed")
    (lost,) = res.failed
    assert lost.kind == kind and lost.stage == "linear confirmation"
    assert "diverged" in lost.message and lost.values["E2_MPa"] > 1.5e-4, lost
    assert f"Could not be evaluated, so the verdict is on the others: {kind}" in res.verdict
    assert lost.message in res.verdict
    report = (out / "report.md").read_text()
    assert report.startswith("# Diagnosis of") and "## Solves that failed" in report
    assert lost.message in report and f"E2_MPa = {lost.values['E2_MPa']:.4g}" in report


def test_a_floor_check_that_failed_is_named_beside_the_verdict(diverged):
    """A floor check whose run failed (as error_floor records it) is named after the
    verdict, which the checks that ran decide; the candidates' failure stays named."""
    from taichi_skin import diagnose as dg
    res, _ = diverged
    check = dg.FailedSolve("floor", "lattice tiny -> coarse", {},
                           "member 0 (young_in_vivo): diverged at step 3")
    floor = dg.Floor({"steps": dg.FloorVariant("fixed steps halved", rms_m=1e-9,
                                               max_abs_m=2e-9, rms_after_refit_m=1e-9),
                      "lattice": dg.FloorVariant(check.kind, failed=check)}, floor_m=1e-9)
    v = dg.verdict(res.analysis, res.confirmations, floor)
    assert v.code == "missing_physics" and v.winner == "second_maxwell", v.text
    assert v.text.endswith(" The numerical floor leaves out a check that failed: "
                           f"{check.words()}."), v.text
    assert v.failed == [res.failed[0].kind, check.kind]
    assert dg.failures(res.analysis, res.confirmations, floor) == res.failed + [check]


def test_an_interrupted_diagnosis_leaves_its_ranking_on_disk(setup, tmp_path):
    """Ctrl-C as the confirmation's first solve starts (the user effect raises
    KeyboardInterrupt in its first step, inside the solver, past its rupture): the
    KeyboardInterrupt goes on, and report.md holds the ranking and says it was
    interrupted. (Another noise seed than the test above: an identical solve would be
    taken from the process's memo of solves.)"""
    from taichi_skin import diagnose as dg
    folder, kind, fp, truth = setup
    (folder / "ctrl_c").touch()
    try:
        with pytest.raises(KeyboardInterrupt):
            dg.diagnose(fp.scene, [_meas(truth, 4, "interrupted")], FREE, fp=fp,
                        options=dg.DiagnoseOptions(confirm_mode="linear", floor=False),
                        out=tmp_path / "diag")
    finally:
        (folder / "ctrl_c").unlink()
    report = (tmp_path / "diag" / "report.md").read_text()
    assert report.startswith("# Partial diagnosis of")
    assert ("the diagnosis was interrupted (KeyboardInterrupt) during the confirmation; "
            "no verdict") in report
    ranking = report.split("## (ii)")[1].split("## (iii)")[0]
    rows = [line for line in ranking.splitlines() if line.startswith("| 1 |")
            or line.startswith("| 2 |")]
    assert len(rows) == 2 and any(kind in r for r in rows) and \
        any("second_maxwell" in r for r in rows), ranking
    assert not (tmp_path / "diag" / "explained.png").exists()      # pictures: at the end


def test_a_single_run_that_diverges_is_a_failed_model_not_a_solver_exception(setup):
    """fit.fit with the Jacobian from another lattice runs its residual as a single run,
    which raises where an ensemble member only fails (the diagnosis of issue 32 ended so):
    the fit takes it as a failed model, as for an ensemble member; at a trial point the
    optimiser steps back from it, at the start it is fit's FitError, which the diagnosis's
    refits record (and start again nearer the effect switched off). The start here is
    beyond the rupture, so the coarse Jacobian lattice is never solved."""
    from taichi_skin.fit import FitError, FitOptions, fit
    from taichi_skin.scene_overrides import apply_overrides
    folder, kind, fp, truth = setup
    sc = apply_overrides(fp.scene, {"effects": [{"kind": kind, "E2_MPa": 2e-4,
                                                 "tau2_s": HIDDEN["tau2_s"]}]})
    with pytest.raises(FitError, match="the model fails at the start values.*diverged"):
        fit(sc, [_meas(truth, 5, "hidden_branch")], ["effects.0.E2_MPa"],
            options=FitOptions(max_iter=2, jacobian_lattice="coarse"))


def test_auto_keeps_the_linear_figures_of_a_refit_that_failed_and_says_so():
    """confirm_auto with its linear and fit steps faked: a candidate whose refit failed
    keeps its linear figures, the failure beside them (refit_failed), and every entry is
    handed to on_entry as it ends."""
    from taichi_skin import diagnose as dg
    from taichi_skin.diagnose.confirm import confirm_auto
    failure = dg.FailedSolve("refit", "b", {"E2_MPa": 2e-4}, "the model fails at the start "
                             "values: [(0, 'member 0: diverged at step 1')]")

    def fake(fp, ana, options, kinds=None, on_entry=None):
        if options.confirm_mode == "linear":
            out = [dg.Confirmation(k, "linear", rmse_m=r, delta_bic=-100.0)
                   for k, r in (("a", 0.9e-6), ("b", 1.0e-6))]
        else:                             # neither reaches the noise linearly: refits
            out = [dg.Confirmation("a", "fit", rmse_m=0.5e-6, delta_bic=-900.0),
                   dg.Confirmation("b", "fit", status=f"refit failed: {failure.message}",
                                   rmse_m=float("nan"), failed=failure)]
        for i in range(len(out)):
            on_entry(out[:i + 1])
        return out
    seen = []
    out = confirm_auto(None, dg.Analysis(noise_m=0.5e-6),
                       dg.DiagnoseOptions(confirm_mode="auto"), on_entry=seen.append, step=fake)
    assert [(e.kind, e.mode) for e in out] == [("a", "fit"), ("b", "linear")]
    assert out[1].status == "ok" and out[1].refit_failed is failure
    assert [len(s) for s in seen] == [1, 2, 2, 2] and seen[-1] == out
    assert dg.failures(dg.Analysis(), out) == [failure]

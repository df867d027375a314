"""Adaptive (rate-driven) time steps against a fine fixed-step reference (fast-solver issue 4).

A 3600 s free return must cost tens of steps, not thousands, and the deflection history must
stay within 0.2 % of the fine fixed-step reference. The default suite runs the tiny lattice;
the coarse-lattice version (the issue's statement) is marked slow.
"""
import numpy as np
import pytest

import taichi_skin as ts
from taichi_skin.simulate import Simulation

FINE = {"schedule.adaptive": False, "schedule.dt_ramp_s": 0.02, "schedule.dt_dwell_s": 0.005,
        "schedule.return_growth": 1.03, "schedule.dt_return_first_s": 0.0005}


def _compare(subject, lattice):
    base = {"lattice.preset": lattice, "schedule.dwell_s": 1.0, "schedule.return_s": 3600.0}
    scene = ts.load_scene(f"scenes/{subject}_in_vivo.toml", dict(base, **{"schedule.adaptive": True}))
    ra = Simulation(scene, quiet=True).run()[0]
    rf = Simulation(ts.load_scene(f"scenes/{subject}_in_vivo.toml", dict(base, **FINE)),
                    quiet=True).run()[0]
    assert ra.status == "ok" and rf.status == "ok"
    ref = rf.deflection_at(ra.time_s)
    dev = np.abs(ra.deflection_m - ref).max() / rf.deflection_m.max()
    n_return = int(np.sum(np.array(ra.phase) == "return"))
    return dev, n_return, len(rf.time_s) - 1


@pytest.mark.parametrize("subject", ["young", "elderly"])
def test_adaptive_matches_fine_fixed_steps_tiny(subject):
    dev, n_return, n_fixed = _compare(subject, "tiny")
    assert dev < 2e-3, f"adaptive deviates by {dev:.2e} of the max deflection"
    assert n_return < 100 and n_fixed > 1000


@pytest.mark.slow
@pytest.mark.parametrize("subject", ["young", "elderly"])
def test_adaptive_matches_fine_fixed_steps_coarse(subject):
    dev, n_return, _ = _compare(subject, "coarse")
    assert dev < 2e-3 and n_return < 100


def test_quadratic_predictor_is_exact_on_a_parabola():
    """The adaptive stepper's predictor (the start of each relaxation, its gap the error
    estimate) reproduces any quadratic in time exactly on unequal steps."""
    from taichi_skin.stepping import quadratic_extrapolation
    u = lambda t: np.array([1.0 - 2.0 * t + 3.0 * t * t, 0.5 * t * t])
    t0, t1, t2, t3 = 0.3, 0.45, 0.9, 1.7
    pred = quadratic_extrapolation(u(t0), u(t1), u(t2), t1 - t0, t2 - t1, t3 - t2)
    np.testing.assert_allclose(pred, u(t3), rtol=1e-13)

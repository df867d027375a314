"""Fast versions of the verification study (studies/verification.py, docs/verification.md):
(a) the homogeneous slab against the closed form, (b) the correspondence principle, (d) the
stratum corneum in large deflection. Coarse / tiny lattices; the tolerances are stated for
the lattice used, from the study's own figures, not loosened to fit:

- (a) level 0 (6 x 6 x 9 cells) is 2.1 % above the laterally infinite closed form, level 1
  (the coarse preset) 0.26 % above; the 15 mm box itself is 0.5 % stiffer than the infinite
  layer (measured with a 45 mm box in the study), so the test asserts the trend (level 1 at
  least 4x closer than level 0, both above) and a 0.6 % band at level 1, not a fixed 10 %.
- (b) separable Zener, small strain, tiny lattice, dt = 0.01 s: measured 0.03 %; asserted
  0.1 % in each phase (the brief's goal is 0.5 %).
- (d) coarse lattice, young relaxed, 7277 Pa: see test_sc_large_deflection.

Each Simulation compiles its kernels (~15 s), so the cases share runs as ensemble members.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies"))

import verification as V  # noqa: E402

P0 = V.P0


@pytest.fixture(scope="module")
def coarse_small():
    """Coarse lattice (= family level 1), small strain, static: young relaxed with and
    without SC at 7277 Pa, and the homogeneous slab at 1000 Pa, as three members."""
    young = V.subject_moduli("young", relaxed=True)
    members = [young,
               {**young, "layers.SC.E_inf_MPa": V.YOUNG["E"]["VE"]},
               {**V.moduli({n: V.SLAB_E_MPA for n in V.LAYERS}), "jet.peak_pressure_Pa": V.SLAB_P0}]
    sc = V.scene({**V.family(1), **V.static_schedule(1), "solver.kinematics": "small",
                  "jet.peak_pressure_Pa": P0, "solver.tolerance": 1e-8,
                  "solver.residual_floor_N": 1e-14, **young})
    sim = V.simulation(sc, members)
    res, _ = V.run_sim(sim)
    x, w = V.top_profile(sim, b=2)
    return dict(with_sc=res[0].deflection_m[-1], no_sc=res[1].deflection_m[-1],
                slab=res[2].deflection_m[-1], slab_x=x, slab_w=w)


@pytest.fixture(scope="module")
def coarse_large():
    young = V.subject_moduli("young", relaxed=True)
    members = [young, {**young, "layers.SC.E_inf_MPa": V.YOUNG["E"]["VE"]}]
    sc = V.scene({"lattice.preset": "coarse", **V.static_schedule(5), "solver.kinematics": "large",
                  "jet.peak_pressure_Pa": P0, **young})
    res, _ = V.run_sim(V.simulation(sc, members))
    return dict(with_sc=res[0].deflection_m[-1], no_sc=res[1].deflection_m[-1])


@pytest.fixture(scope="module")
def slab_level0():
    sim = V.simulation(V.scene(V.slab_overrides(0)))
    res, _ = V.run_sim(sim)
    x, w = V.top_profile(sim, b=0)
    return dict(w0=res[0].deflection_m[-1], x=x, w=w)


def test_slab_converges_to_the_closed_form(coarse_small, slab_level0):
    w_closed = V.slab_analytic(0.0)
    e0 = slab_level0["w0"] / w_closed - 1
    e1 = coarse_small["slab"] / w_closed - 1
    assert 0.01 < e0 < 0.035, e0            # level 0: +2.1 %
    assert 0.0 < e1 < 0.006, e1             # level 1 (coarse): +0.26 %
    assert abs(e1) < abs(e0) / 4            # observed order ~1.8 on refining by 2


def _profile_error(x, w):
    k = x <= 10e-3 + 1e-12
    wa = np.atleast_1d(V.slab_analytic(x[k]))
    return np.max(np.abs(w[k] - wa)) / wa[0]


def test_slab_surface_profile(coarse_small, slab_level0):
    """Profile along y = 0, r <= 10 mm, against the closed form. The largest error sits on the
    flank of the Gaussian (r = 1.3-1.9 mm), where the cells are too coarse for its slope:
    measured 4.9 % of w(0) on level 0 and 1.50 % on level 1 (coarse), so the error falls
    under refinement (factor 3.3); at r >= 4 mm both are 0.7 %, the 15 mm box effect."""
    e0 = _profile_error(slab_level0["x"], slab_level0["w"])
    e1 = _profile_error(coarse_small["slab_x"], coarse_small["slab_w"])
    assert e1 < e0 / 2.5, (e0, e1)
    assert e1 < 0.02, e1


def test_correspondence_principle():
    out = V.part_b("tiny", dt=0.01)
    for c in out["cases"]:
        for phase, err in c["max_rel_error"].items():
            assert err < 1e-3, (c["name"], phase, err)
    assert abs(out["inst_over_long"] - out["inst_expected"]) < 1e-6
    assert out["elastic_linearity"] < 1e-5


def _sc_small(preset):
    young = V.subject_moduli("young", relaxed=True)
    sc = V.scene({"lattice.preset": preset, **V.static_schedule(1), "solver.kinematics": "small",
                  "jet.peak_pressure_Pa": P0, "solver.tolerance": 1e-8,
                  "solver.residual_floor_N": 1e-14, **young})
    res, _ = V.run_sim(V.simulation(sc))
    return res[0].deflection_m[-1]


def _layered_closed_form():
    return V.analytic.central_deflection(P0, V.A_MM * 1e-3, V.analytic.skin_layers(
        [V.YOUNG["E"][n] for n in V.LAYERS]))


def test_sc_small_strain_converges_to_layered_closed_form(coarse_small):
    """Small strain, young relaxed, against the laterally infinite four-layer closed form
    (analytic.central_deflection, 1.2167 mm). The 10 um, 14 MPa stratum corneum bends, and
    trilinear cells as thin as it but 0.35-1 mm wide are too stiff in bending: measured
    -39.8 % on tiny, -7.2 % on coarse, -1.6 % on standard (the 15 mm box itself: +0.5 %).
    Asserted: below the closed form, approaching it by more than 4x from tiny to coarse."""
    an = _layered_closed_form()
    e_tiny = _sc_small("tiny") / an - 1
    e_coarse = coarse_small["with_sc"] / an - 1
    assert e_tiny < e_coarse < 0, (e_tiny, e_coarse)
    assert abs(e_coarse) < abs(e_tiny) / 4, (e_tiny, e_coarse)


@pytest.mark.slow
def test_sc_small_strain_standard_lattice():
    """The standard lattice: within 2.5 % of the closed form (measured -1.6 %)."""
    assert abs(_sc_small("standard") / _layered_closed_form() - 1) < 0.025


@pytest.mark.slow      # 260 s on 2 cores (coarse, large strain, 5 load steps, 2 members)
def test_sc_large_deflection(coarse_small, coarse_large):
    """The SC's 14 MPa film stiffens the large-deflection response (membrane action):
    large strain deflects less than small strain with the SC, and removing the SC matters
    more in large than in small strain."""
    ws, wl = coarse_small["with_sc"], coarse_large["with_sc"]
    ns, nl = coarse_small["no_sc"], coarse_large["no_sc"]
    assert wl < ws
    assert (nl / wl) > (ns / ws)
    assert abs(wl * 1e3 - W_LARGE_COARSE_MM) < 0.01 * W_LARGE_COARSE_MM

W_LARGE_COARSE_MM = 1.008

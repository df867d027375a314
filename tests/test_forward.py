"""The forward layer (taichi_skin.forward): ensemble solves through the process's kept
Simulations, bit-identical to fresh ones; members swapped in by Simulation.set_members;
protocol groups and the measurement's sigma."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from taichi_skin import forward
from taichi_skin.measurements import Measurement, Protocol
from taichi_skin.scene import load_scene
from taichi_skin.simulate import Simulation

ROOT = Path(__file__).resolve().parents[1]
SHORT = {"lattice.preset": "axi_tiny", "schedule.ramp_s": 1.0, "schedule.dwell_s": 0.5,
         "schedule.return_s": 1.0}
STIFF = {"layers.HY.E_inf_MPa": 0.004}


@pytest.fixture(scope="module")
def scene():
    return load_scene(ROOT / "scenes" / "young_in_vivo.toml", SHORT)


def _curves(runs):
    return [r.deflection_m.copy() for r in runs]


def test_a_kept_simulation_gives_a_fresh_ones_curves(scene):
    forward.CACHE.clear()
    first = _curves(forward.solve_members(scene, [{}, STIFF]))
    swapped = _curves(forward.solve_members(scene, [STIFF, {}]))     # the kept one, reused
    forward.CACHE.clear()
    fresh = _curves(forward.solve_members(scene, [STIFF, {}]))
    for a, b in zip(swapped, fresh):
        assert np.array_equal(a, b)
    assert np.max(np.abs(first[1] - swapped[0])) < 1e-3 * np.max(first[1])   # same member
    assert np.max(first[1]) < 0.95 * np.max(first[0])                        # stiffer: less


def test_fewer_members_than_a_kept_simulation_are_padded(scene):
    forward.CACHE.clear()
    forward.solve_members(scene, [{}, STIFF])
    one = forward.solve_members(scene, [STIFF])
    assert len(one) == 1
    forward.CACHE.clear()
    alone = forward.solve_members(scene, [STIFF])
    assert np.max(np.abs(one[0].deflection_m - alone[0].deflection_m)) < \
        1e-4 * np.max(alone[0].deflection_m)


def test_members_with_an_effect_the_kept_simulation_lacks_get_their_own(scene):
    forward.CACHE.clear()
    forward.solve_members(scene, [{}])
    lagged = [{"effects": [{"kind": "valve_lag", "tau_valve_s": 0.3}]}]
    runs = forward.solve_members(scene, lagged)
    forward.CACHE.clear()
    fresh = forward.solve_members(scene, lagged)
    assert np.array_equal(runs[0].deflection_m, fresh[0].deflection_m)
    base = forward.solve_members(scene, [{}])[0]
    t = np.linspace(0.0, 2.5, 51)
    lag = runs[0].deflection_at(t) - base.deflection_at(t)
    assert np.max(np.abs(lag)) > 0.05 * np.max(base.deflection_at(t))   # the lag is there


def test_set_members_refuses_another_lattice_and_a_wrong_count(scene):
    sim = Simulation(scene, [{}], quiet=True)
    with pytest.raises(ValueError, match="members must share"):
        sim.set_members([{"lattice.preset": "axi_coarse"}])
    with pytest.raises(ValueError, match="members must share"):
        sim.set_members([{"schedule.dwell_s": 2.0}])
    with pytest.raises(ValueError, match="2 members for a Simulation of 1"):
        sim.set_members([{}, {}])


def test_protocol_groups_share_one_solve_per_protocol(scene):
    t = np.linspace(0.0, 2.5, 26)
    mk = lambda name, dwell: Measurement(name, "<test>", t, 1e-5 * np.sin(t) ** 2,  # noqa: E731
                                         protocol=Protocol(1.0, dwell, 1.0, 20.0))
    groups = forward.protocol_groups(scene, [mk("a", 0.5), mk("b", 0.5), mk("c", 0.2)])
    assert [[m.name for m in g.measurements] for g in groups] == [["a", "b"], ["c"]]
    assert groups[1].scene.schedule.dwell_s == 0.2
    assert groups[0].scene.jet.flux_nl_min == 20.0


def test_measurement_sigma_from_the_column_or_the_data():
    t = np.linspace(0.0, 10.0, 1001)
    rng = np.random.default_rng(3)
    u = 1e-3 * (1 - np.exp(-t)) + 5e-7 * rng.standard_normal(t.size)
    s, how = forward.measurement_sigma(Measurement("m", "<test>", t, u))
    assert how.startswith("estimated") and s[0] == pytest.approx(5e-7, rel=0.15)
    s, how = forward.measurement_sigma(Measurement("m", "<test>", t, u, sigma_m=np.full(t.size, 2e-6)))
    assert how == "sigma_mm column" and s[0] == 2e-6
    s, how = forward.measurement_sigma(Measurement("m", "<test>", t, 1e-3 * (1 - np.exp(-t))))
    assert how.startswith("noise-free") and s[0] == pytest.approx(1e-9, rel=0.01)

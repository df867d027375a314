"""The effect plug-ins (docs/physics.md section 8, docs/effects.md).

- nesting: every built-in effect at its off value gives the base model's deflection history
  to 1e-9 (relative), all in one ensemble solve (base + each effect at off + each effect on);
- each effect switched on changes the response the way its docstring says;
- incomplete_recovery against its closed form: the laser sees c * int p / p_peak dt more;
- a user effect from a file next to the scene (`kind = "my_effect.py:Crosslinks"`, a stress
  hook compiled into the kernels), and one-line errors for an unknown kind or parameter.

Young subject, tiny lattice, short fixed-step protocol (2 s ramp, 1 s dwell, 3 s return,
30 steps: the return starts at 10 ms and grows), so that the whole file runs in minutes on two
shared cores. The DR tolerance is 1e-9 and its absolute floor 1e-11 N (the peak load vector
has a norm of 2.7e-3 N on this lattice: the default floor of 1e-9 N would stop the solves at
~4e-7 of it; 1e-12 N is below the f64 round-off of the residual), so that the solver's own
noise stays below the 1e-9 of the nesting check: members of one ensemble iterate on their
own (their own l_max estimate), so equal inputs agree to the tolerance, not bit for bit.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
YOUNG = ROOT / "scenes" / "young_in_vivo.toml"

RAMP, DWELL, RETURN = 2.0, 1.0, 3.0
RELEASE = RAMP + DWELL
SHORT = {"lattice.preset": "tiny", "schedule.ramp_s": RAMP, "schedule.dwell_s": DWELL,
         "schedule.return_s": RETURN, "schedule.adaptive": False, "schedule.dt_ramp_s": 0.2,
         "schedule.dt_dwell_s": 0.25, "schedule.return_growth": 1.35,
         "schedule.dt_return_first_s": 0.01, "solver.tolerance": 1e-9,
         "solver.residual_floor_N": 1e-11}

KINDS = ("second_maxwell", "strain_stiffening", "pretension", "volumetric_creep",
         "standoff_jet", "valve_lag", "incomplete_recovery", "sensor_drift")
# switched on at sizes that change the response clearly (a few % to tens of %)
ON = {"second_maxwell": {"E2_MPa": 1e-3, "tau2_s": 2.0},
      "strain_stiffening": {"beta": 10.0},
      "pretension": {"sigma_x_kPa": 5.0, "sigma_y_kPa": 5.0},
      "volumetric_creep": {"tau_v_ratio": 10.0},
      "standoff_jet": {"n": 2.0},
      "valve_lag": {"tau_valve_s": 0.05},
      "incomplete_recovery": {"flow_um_per_s": 1.0},
      "sensor_drift": {"drift_um_per_s": -0.4}}


def _off(kind):
    from taichi_skin.effects import effect_class
    return {k: p.off for k, p in effect_class(kind).params.items()}


@pytest.fixture(scope="module")
def runs():
    """One ensemble: base, every effect explicitly at its off values, every effect on."""
    import taichi_skin
    from taichi_skin.simulate import Simulation
    scene = taichi_skin.load_scene(YOUNG, SHORT)
    members = [{}]
    members += [{"effects": [{"kind": k, **_off(k)}]} for k in KINDS]
    members += [{"effects": [{"kind": k, **ON[k]}]} for k in KINDS]
    res = Simulation(scene, members, quiet=True).run()
    assert all(r.status == "ok" for r in res), [r.status for r in res]
    base = res[0]
    off = dict(zip(KINDS, res[1:1 + len(KINDS)]))
    on = dict(zip(KINDS, res[1 + len(KINDS):]))
    return base, off, on


def at(res, t):
    return float(np.interp(t, res.time_s, res.deflection_m))


def dwell_creep(res):
    return at(res, RELEASE) - at(res, RAMP)


@pytest.mark.parametrize("kind", KINDS)
def test_off_value_is_the_base_model(runs, kind):
    base, off, _ = runs
    d0, d = base.deflection_m, off[kind].deflection_m
    assert np.array_equal(off[kind].time_s, base.time_s)
    rel = float(np.max(np.abs(d - d0)) / np.max(np.abs(d0)))
    assert rel <= 1e-9, f"{kind} at its off values differs from the base by {rel:.3g}"


def test_second_maxwell_more_dwell_creep_slower_recovery(runs):
    """A second, slower branch (tau2 = 2 s against tau_d = 0.15 s): it is still relaxing in
    the dwell (more creep) and its overstress holds the skin down after the release."""
    base, _, on = runs
    sm = on["second_maxwell"]
    assert dwell_creep(sm) > 1.1 * dwell_creep(base)
    frac = lambda r, t: at(r, t) / r.deflection_m.max()  # noqa: E731  (of the peak, left)
    assert frac(sm, RELEASE + 0.5) > 1.5 * frac(base, RELEASE + 0.5)
    assert frac(sm, RELEASE + 1.0) > 3.0 * frac(base, RELEASE + 1.0)


def test_strain_stiffening_smaller_max_deflection(runs):
    base, _, on = runs
    assert on["strain_stiffening"].deflection_m.max() < 0.99 * base.deflection_m.max()


def test_pretension_smaller_deflection(runs):
    base, _, on = runs
    d, d0 = on["pretension"].deflection_m, base.deflection_m
    assert d.max() < 0.9 * d0.max()
    loaded = base.time_s <= RELEASE
    assert np.all(d[loaded][1:] < d0[loaded][1:])


def test_volumetric_creep_slower_drainage(runs):
    """tau_v = 10 tau_d: the volumetric Maxwell part relaxes later, so the skin sinks less under
    the jet (less volumetric creep by the end of the dwell) and recovers more slowly after the
    release (the drained volume comes back over tau_v): poroelastic-like."""
    base, _, on = runs
    vc = on["volumetric_creep"]
    assert vc.deflection_m.max() < base.deflection_m.max()
    assert at(vc, RELEASE + 1.0) > 1.5 * at(base, RELEASE + 1.0)
    assert at(vc, RELEASE + RETURN) > at(base, RELEASE + RETURN)


def test_standoff_jet_smaller_deflection(runs):
    """The gap grows as the skin sinks, so the stagnation pressure falls: p (h0/(h0+w))^n."""
    base, _, on = runs
    d, d0 = on["standoff_jet"].deflection_m, base.deflection_m
    assert d.max() < 0.95 * d0.max()
    # the relative loss grows with the deflection (a load that depends on w, not a scale)
    early, late = 0.5, RAMP
    loss = lambda t: 1 - at(on["standoff_jet"], t) / at(base, t)  # noqa: E731
    assert loss(late) > loss(early) > 0


def test_valve_lag_delays_the_release(runs):
    base, _, on = runs
    vl = on["valve_lag"]
    for t in (RELEASE + 0.01, RELEASE + 0.05):
        assert at(vl, t) > at(base, t) + 20e-6
    assert at(vl, RAMP) < at(base, RAMP)          # the ramp is delayed too


def test_incomplete_recovery_closed_form(runs):
    """u_obs = u + c int_0^t p/p_peak ds: after the release the excess is c (ramp/3 + dwell)
    for a flux ramp linear in time (p ~ t^2)."""
    base, _, on = runs
    ir = on["incomplete_recovery"]
    c = ON["incomplete_recovery"]["flow_um_per_s"] * 1e-6
    excess = ir.deflection_m[-1] - base.deflection_m[-1]
    assert ir.deflection_m[-1] > 0
    assert excess == pytest.approx(c * (RAMP / 3 + DWELL), rel=1e-3)
    # the solid itself is unchanged (a measurement-side effect)
    np.testing.assert_allclose(-ir.probe_uz_m[:, 0], base.deflection_m, rtol=0,
                               atol=1e-8 * base.deflection_m.max())


def test_sensor_drift_grows_through_the_return(runs):
    """u_obs = u + d t: the excess is d t at every recorded time (either sign), still growing
    after the release, where incomplete recovery stays flat; the solid is unchanged."""
    base, _, on = runs
    sd = on["sensor_drift"]
    d = ON["sensor_drift"]["drift_um_per_s"] * 1e-6
    # the two solids are one model converged to the solver tolerance by separate members
    # (their iterations may part at round-off): equal to 1e-9 of the peak, not bitwise
    np.testing.assert_allclose(sd.deflection_m - base.deflection_m, d * sd.time_s, rtol=1e-9,
                               atol=1e-9 * base.deflection_m.max())
    ir = on["incomplete_recovery"]
    late = sd.time_s > RELEASE + 0.5
    assert np.ptp((ir.deflection_m - base.deflection_m)[late]) < 1e-12
    np.testing.assert_allclose(-sd.probe_uz_m[:, 0], base.deflection_m, rtol=0,
                               atol=1e-8 * base.deflection_m.max())


USER_EFFECT = '''
"""A user effect: extra crosslinks, a second elastic shear network in every layer."""
from taichi_skin.effects import Effect, Param


class Crosslinks(Effect):
    """Crosslinked collagen: an extra elastic shear network, rotated Kirchhoff stress
    2 G_c dev H in every layer (a stiffer skin). Off: G_c = 0."""
    name = "crosslinks"
    hook = "stress"
    params = {"G_kPa": Param("kPa", 0.0, 1e-3, 100.0, 0.1)}

    def term(self):
        import taichi as ti
        B, real = self.ctx.n_members, self.ctx.real
        G = self.v["G_kPa"] * 1e3

        @ti.data_oriented
        class Term:
            def __init__(self):
                self.G = ti.field(real, B)
                self.G.from_numpy(G)

            @ti.func
            def stress(self, b, e, g, lay, H, devH, lnJ, mode: ti.template()):
                return 2.0 * self.G[b] * devH

        return Term()
'''


def _scene_file(tmp_path, effects_toml):
    lines = [f'extends = "{YOUNG.as_posix()}"', 'name = "user_effect"']
    sections = {}
    for key, val in SHORT.items():
        sec, k = key.split(".")
        sections.setdefault(sec, []).append(f"{k} = {val!r}".replace("True", "true")
                                            .replace("False", "false").replace("'", '"'))
    for sec, items in sections.items():
        lines += [f"[{sec}]", *items]
    lines.append(effects_toml)
    p = tmp_path / "scene.toml"
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return p


def test_user_effect_from_a_file(tmp_path):
    """[[effects]] kind = "my_effect.py:Crosslinks", resolved next to the scene file."""
    import taichi_skin
    from taichi_skin.simulate import Simulation
    (tmp_path / "my_effect.py").write_text(USER_EFFECT, encoding="utf-8")
    path = _scene_file(tmp_path, '[[effects]]\nkind = "my_effect.py:Crosslinks"\nG_kPa = 0.1')
    scene = taichi_skin.load_scene(path)
    assert scene.effects[0].kind == "my_effect.py:Crosslinks"
    # member 0: the scene as written (with its folder); member 1: the effect removed
    with_, without = Simulation(scene, [{}, {"effects": []}], quiet=True).run()
    assert with_.status == without.status == "ok"
    d1, d0 = with_.deflection_m, without.deflection_m
    assert d1.max() < 0.97 * d0.max()           # a stiffer skin (HY: G = 0.69 kPa)
    assert d1[-1] == pytest.approx(d0[-1], abs=1e-3 * d0.max())


def test_user_effect_path_survives_member_overrides(tmp_path):
    import taichi_skin
    from taichi_skin.effects import build_effects
    from taichi_skin.scene_overrides import apply_overrides
    (tmp_path / "my_effect.py").write_text(USER_EFFECT, encoding="utf-8")
    path = _scene_file(tmp_path, '[[effects]]\nkind = "my_effect.py:Crosslinks"\nG_kPa = 0.5')
    scene = taichi_skin.load_scene(path)
    member = apply_overrides(scene, {"effects.0.G_kPa": 0.1})
    effects = build_effects([member], None)      # resolves the kind, builds no kernels
    assert effects[0].v["G_kPa"][0] == 0.1


@pytest.mark.parametrize("spec, words", [
    ({"kind": "no_such_effect"}, ("unknown effect 'no_such_effect'", "allowed:",
                                  "second_maxwell", "file.py:ClassName")),
    ({"kind": "valve_lag", "tau_s": 0.1}, ("effects[0].tau_s", "unknown parameter of valve_lag",
                                           "allowed: tau_valve_s")),
    ({"kind": "missing_file.py:Foo"}, ("missing_file.py", "not found")),
])
def test_bad_effect_one_line_error(spec, words):
    import taichi_skin
    from taichi_skin.scene_schema import SceneError
    from taichi_skin.simulate import Simulation
    scene = taichi_skin.load_scene(YOUNG, SHORT)
    with pytest.raises(SceneError) as exc:
        Simulation(scene, [{"effects": [spec]}], quiet=True)
    msg = str(exc.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg


def test_bad_effect_cli_one_line(tmp_path, capsys):
    from taichi_skin.cli import main
    path = _scene_file(tmp_path, '[[effects]]\nkind = "second_maxwel"\nE2_MPa = 1e-3')
    rc = main(["run", str(path), "--quiet", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and "unknown effect 'second_maxwel'" in err, err


def test_builtin_params_nested_and_documented():
    """Every built-in parameter: off inside [lower, upper] or at the edge the effect vanishes,
    typical inside the bounds and != off; a docstring that names the off value."""
    from taichi_skin.effects import effect_class, registry
    effect_class("second_maxwell")
    assert set(KINDS) <= set(registry)
    for kind in KINDS:
        cls = effect_class(kind)
        assert cls.hook in ("stress", "load", "material", "measurement")
        assert "Off" in (cls.__doc__ or "") or "off" in (cls.__doc__ or "")
        for k, p in cls.params.items():
            assert p.lower < p.upper and p.lower <= p.typical <= p.upper, (kind, k)
            assert math.isfinite(p.off)
        amp = [k for k, p in cls.params.items() if p.typical != p.off]
        assert amp, kind


def test_valve_lag_filter_exact_and_smooth_in_tau():
    """The lag filter against its closed form for a linear flux ramp, a dwell and a cut
    (docs/physics.md 2 with dQ/dt = (Q_set - Q) / tau), and its slope in ln tau against the
    analytic one: a release between grid nodes made that slope jitter (stalled refits)."""
    import math
    from types import SimpleNamespace
    from taichi_skin.effects.builtin import ValveLag
    R, D = 2.0, 1.0
    sched = SimpleNamespace(ramp_s=R, dwell_s=D, total_s=6.0, ramp_shape="linear")

    def lagged(tau, t):
        e = ValveLag.__new__(ValveLag)
        e.v = {"tau_valve_s": [tau]}
        return math.sqrt(float(e.load_fraction(t, np.zeros(1), sched)[0]))

    def exact(tau, t):
        q_ramp = 1.0 - tau / R * (1.0 - math.exp(-R / tau))
        q_rel = 1.0 - (1.0 - q_ramp) * math.exp(-D / tau)
        return q_rel * math.exp(-(t - R - D) / tau)

    t = R + D + 0.01                          # the first sample after the cut
    for tau in (0.002, 0.00862, 0.0097, 0.03, 0.3):
        assert lagged(tau, t) == pytest.approx(exact(tau, t), rel=1e-4, abs=1e-12), tau
        h = 1e-3
        fd = (lagged(tau * math.exp(h), t) - lagged(tau, t)) / h
        an = (exact(tau * math.exp(h), t) - exact(tau, t)) / h
        assert fd == pytest.approx(an, rel=1e-2, abs=1e-9), (tau, fd, an)


DEPTH_VISCOSITY = '''\
"""The hypodermis' viscosity grows with depth: a per-cell material effect."""
from taichi_skin.effects import Effect, Param


class DeepViscosity(Effect):
    """eta_d (and with it tau_d, tau_v) of every hypodermis cell times 1 + k s, s = 0 at the
    DE-HY interface to 1 at the bottom cell (its centre depth, ctx.cell_depth_m); the other
    layers unchanged. Off: k = 0."""
    name = "deep_viscosity"
    hook = "material"
    axisymmetric = True
    params = {"k": Param("-", 0.0, 1e-3, 100.0, 1.0, log=False)}

    def material(self, m):
        ctx = self.ctx
        hy = ctx.cell_layer == ctx.layer_names.index("HY")
        d = ctx.cell_depth_m[hy]
        s = (d - d.min()) / (d.max() - d.min())
        factor = 1.0 + self.v["k"][:, None] * s[None, :]
        m.tau_d[:, hy] *= factor
        m.tau_v[:, hy] *= factor
'''


def test_a_user_effect_with_a_depth_dependent_viscosity(tmp_path):
    """A user file varies the hypodermis' viscosity with depth through the per-cell material
    arrays (no package edit): off it is the base model; at k = 4 (5x at the bottom)
    the dwell creep lies between the base one and that of a hypodermis 5x as viscous
    throughout, and the deep cells' tau_d reach 5x while the DE's stay."""
    import taichi_skin
    from taichi_skin.simulate import Simulation
    (tmp_path / "depth.py").write_text(DEPTH_VISCOSITY, encoding="utf-8")
    path = _scene_file(tmp_path, '[[effects]]\nkind = "depth.py:DeepViscosity"\nk = 0.0')
    short = {"lattice.preset": "axi_tiny"}
    scene = taichi_skin.load_scene(path, short)
    eta = scene.layers[-1].eta_d_MPa_s
    on = [{"effects": [{"kind": "depth.py:DeepViscosity", "k": 4.0}]}]
    sim = Simulation(scene, [{}] + on, quiet=True)
    hy = sim.ctx.cell_layer == 3
    ratio = sim.tau_d[1] / sim.tau_d[0]
    assert ratio[hy].max() == pytest.approx(5.0) and ratio[hy].min() == pytest.approx(1.0)
    assert np.all(ratio[~hy] == 1.0)
    off, depth = sim.run()
    base = Simulation(taichi_skin.load_scene(YOUNG, {**SHORT, **short}), [{}], quiet=True).run()[0]
    # the off member of the ensemble: the base model to the solver's tolerance
    assert np.max(np.abs(off.deflection_m - base.deflection_m)) < 1e-7 * base.deflection_m.max()
    uniform = Simulation(taichi_skin.load_scene(YOUNG, {**SHORT, **short,
                                                        "layers.HY.eta_d_MPa_s": 5 * eta}),
                         [{}], quiet=True).run()[0]

    # a more viscous hypodermis has relaxed less by the end of the ramp (tau_d ~ 0.3 s
    # against a 2 s ramp) and creeps more in the dwell: the depth profile lies between
    ramp = [float(r.deflection_at(RAMP)[0]) for r in (base, depth, uniform)]
    creep = [float(r.deflection_at(RELEASE)[0]) - w for r, w in zip((base, depth, uniform), ramp)]
    assert ramp[0] > ramp[1] > ramp[2], ramp
    assert 0 < creep[0] < creep[1] < creep[2], creep
    assert ramp[0] - ramp[1] > 0.05 * (ramp[0] - ramp[2])     # the deep cells' share is seen


UNDECLARED_MAXWELL = '''
from taichi_skin.effects.builtin import SecondMaxwell


class Undeclared(SecondMaxwell):
    """second_maxwell without its share of the tangent: the preconditioner does not see it."""
    name = "undeclared_maxwell"

    def tangent_moduli(self, dt):
        return None
'''


def test_a_declared_tangent_share_reaches_the_preconditioner(tmp_path):
    """A stiff second branch (E2 = 0.02 MPa, ten times the hypodermis' E_inf): with its
    declared tangent share (second_maxwell's G2 g(dt/tau2)) the preconditioner sees it and the
    dynamic relaxation needs fewer iterations than with the same effect undeclared (368
    against 896 DR iterations on this protocol); the answer is the same to the solver's
    tolerance."""
    import taichi_skin
    from taichi_skin.simulate import Simulation
    (tmp_path / "undeclared.py").write_text(UNDECLARED_MAXWELL, encoding="utf-8")
    scene = taichi_skin.load_scene(_scene_file(tmp_path, ""))
    runs = [Simulation(scene, [{"effects": [{"kind": kind, "E2_MPa": 0.02, "tau2_s": 10.0}]}],
                       quiet=True).run()[0]
            for kind in ("second_maxwell", "undeclared.py:Undeclared")]
    assert [r.status for r in runs] == ["ok", "ok"]
    declared, undeclared = runs
    assert np.sum(declared.iterations) < 0.7 * np.sum(undeclared.iterations)
    scale = declared.deflection_m.max()
    assert np.max(np.abs(declared.deflection_m - undeclared.deflection_m)) < 1e-7 * scale

"""The axisymmetric ring lattice (`rev.geometry = "axisymmetric"`, docs/verification.md (f)).

- patch test: the homogeneous axisymmetric deformations u_r = (l - 1) r, u_z = (m - 1) z on a
  randomly distorted ring lattice give the closed-form Hencky stress in every cell (a large
  uniform radial stretch among them) and no force on the interior nodes; a rigid translation
  along z gives no stress;
- exact Zener relaxation of the ring cells under a held homogeneous stretch;
- the ring element's tangent against finite differences of its forces;
- the jet load per radian against its closed-form resultant; a follower load at rest is the
  dead load;
- the homogeneous slab against the closed form (small strain), converging under refinement;
- the quarter against the ring lattice on one scene (large strain);
- every built-in effect at its off values is the base model, in one ensemble; effects that
  break the symmetry are refused with one line;
- the records: the r-z mesh and the revolved mesh in XDMF, the pictures.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_skin import zener
from taichi_skin.lattice import RingLattice

from conftest import hencky_cauchy

ROOT = Path(__file__).resolve().parents[1]
YOUNG = ROOT / "scenes" / "young_in_vivo.toml"
sys.path.insert(0, str(ROOT / "studies"))

B, NU = 2, 0.45
E_INF, E1, TAU = np.array([2.0e3, 3.8e4]), np.array([2.9e3, 1.2e4]), np.array([0.15, 0.4])


def moduli(E, nu=NU):
    return E / (2.0 * (1.0 + nu)), E / (3.0 * (1.0 - 2.0 * nu))


def distorted_ring(nr=4, nz=3, radius=1e-3, height=1e-3, amplitude=0.2, seed=3):
    """nr x nz ring cells, two layers (the top cell row is layer 0), interior nodes moved at
    random by up to `amplitude` of a cell (boundary nodes only along their boundary)."""
    r, z = np.linspace(0.0, radius, nr + 1), np.linspace(0.0, height, nz + 1)
    layers = np.array([1] * (nz - 1) + [0], dtype=np.int64)
    regular = RingLattice(r, z, layers, ["A", "B"])
    P = regular.points.copy()
    d = np.random.default_rng(seed).uniform(-1.0, 1.0, P.shape) * amplitude * radius / nr
    d[:, 1] = 0.0
    on_r = np.isclose(P[:, 0], 0.0, atol=1e-15) | np.isclose(P[:, 0], radius, rtol=0, atol=1e-15)
    on_z = np.isclose(P[:, 2], 0.0, atol=1e-15) | np.isclose(P[:, 2], height, rtol=0, atol=1e-15)
    d[on_r, 0] = 0.0
    d[on_z, 2] = 0.0
    return RingLattice(r, z, layers, ["A", "B"], points_override=P + d)


@pytest.fixture(scope="module")
def ring():
    return distorted_ring()


@pytest.fixture(scope="module")
def ring_kernels(taichi_runtime, ring):
    from taichi_skin.solver.kernels import build_kernels
    return build_kernels(ring, B, 2, "cpu", "f64", small_strain=False)


def set_params(k, G, K, a_d=1.0, b_d=0.0, a_v=1.0, b_v=0.0):
    for name, v in (("G_inf", G), ("K_inf", K), ("a_d", a_d), ("b_d", b_d), ("a_v", a_v),
                    ("b_v", b_v)):
        k.set_layer_params(name, np.broadcast_to(np.asarray(v, float), (B, 2)).copy())




def stretch(lattice, lam_r, lam_z):
    """u = ((l_r - 1) r, 0, (l_z - 1) z): F = diag(l_r, l_r, l_z) in (r, theta, z)."""
    X = lattice.points
    u = np.zeros_like(X)
    u[:, 0] = (lam_r - 1.0) * X[:, 0]
    u[:, 2] = (lam_z - 1.0) * X[:, 2]
    return u


def interior(lattice):
    P = lattice.points
    r, z = lattice.r_m, lattice.z_m
    inside = lambda v, a: (v > a[0] + 1e-12) & (v < a[-1] - 1e-12)
    return inside(P[:, 0], r) & inside(P[:, 2], z)


def evaluate(k, u):
    k.u.from_numpy(np.ascontiguousarray(u, dtype=np.float64))
    k.cauchy()
    sig = k.sig.to_numpy()
    k.internal_force()
    return sig, k.f.to_numpy()


@pytest.mark.parametrize("lam_r,lam_z", [(1.6, 0.7), (0.8, 1.3)])
def test_patch_test_homogeneous_stretch(ring_kernels, ring, lam_r, lam_z):
    """A large uniform radial stretch (and a compression): closed-form Cauchy stress in every
    cell (sigma_rr = sigma_tt, the hoop stretch u_r / r included), no interior force."""
    k = ring_kernels
    k.reset_state()
    G, K, bd, bv = 900.0, 8700.0, 640.0, 5100.0
    set_params(k, G, K, b_d=bd, b_v=bv)
    u = stretch(ring, lam_r, lam_z)
    sig, f = evaluate(k, np.stack([u, u]))
    ref = hencky_cauchy(np.diag([lam_r, lam_r, lam_z]), G + 0.5 * bd, K + bv)
    ref6 = np.array([ref[0, 0], ref[1, 1], ref[2, 2], 0.0, 0.0, 0.0])
    scale = np.abs(ref6).max()
    assert np.abs(sig - ref6).max() <= 1e-10 * scale
    inner = interior(ring)
    assert inner.sum() == (len(ring.r_m) - 2) * (len(ring.z_m) - 2)
    assert np.abs(f[:, inner]).max() <= 1e-10 * np.abs(f).max()
    assert np.abs(f[..., 1]).max() == 0.0                       # no force on u_theta


def test_rigid_translation_gives_no_stress(ring_kernels, ring):
    k = ring_kernels
    k.reset_state()
    set_params(k, 900.0, 8700.0, b_d=640.0, b_v=5100.0)
    u = np.zeros((B, ring.n_nodes, 3))
    u[:, :, 2] = [[0.37e-3], [-2.1e-3]]
    sig, f = evaluate(k, u)
    G = 900.0                                 # round-off of the gradient sums only
    assert np.abs(sig).max() < 1e-10 * G
    assert np.abs(f).max() < 1e-10 * G * 1e-3 ** 2


def test_held_stretch_relaxes_as_the_exact_zener(ring_kernels, ring):
    """A confined compression u_z = eps z applied at once (dt = 0: exact jump) and held over
    steps of varied sizes: sigma of every ring cell follows the closed-form Zener relaxation
    (zener.uniaxial_strain_step_stress) to 1e-10; two layers with their own parameters."""
    k = ring_kernels
    k.reset_state()
    eps = -1e-2
    h, J = np.log1p(eps), 1.0 + eps
    G, K = moduli(E_INF)
    G1, K1 = moduli(E1)
    u = np.stack([stretch(ring, 1.0, 1.0 + eps)] * B)
    t = 0.0
    for dt in np.concatenate([[0.0], np.geomspace(0.01, 0.3, 12)]):
        x = dt / TAU
        a = np.exp(-x)
        g = np.where(x > 0, -np.expm1(-x) / np.where(x > 0, x, 1.0), 1.0)
        set_params(k, G, K, a, 2.0 * G1 * g, a, K1 * g)
        t += dt
        sig, _ = evaluate(k, u)
        k.commit()
        for lay in range(2):
            ref = np.array(zener.uniaxial_strain_step_stress(
                t, h, G[lay], K[lay], G1[lay], K1[lay], TAU[lay], TAU[lay])) / J
            got = sig[:, ring.cell_layer_id == lay, :3]
            assert np.abs(got - ref).max() <= 1e-10 * np.abs(ref).max()
    assert ref[2] > 0.0 or ref[2] < 0.0


def test_tangent_matches_force_differences(taichi_runtime, ring, ring_kernels):
    """The assembled small-strain tangent of the ring element (the preconditioner's) is the
    derivative of its internal forces at rest: K du = (f(du) - f(-du)) / 2 to 1e-6 (central:
    the quadratic term cancels; du ~ 1e-8 m, strains ~ 1e-4)."""
    from taichi_skin.solver import stiffness
    k = ring_kernels
    k.reset_state()
    G, Kb = 900.0, 8700.0
    set_params(k, G, Kb)
    lay = ring.cell_layer_id
    Km, _ = stiffness.assemble(ring, np.full(ring.n_cells, G), np.full(ring.n_cells, Kb))
    du = np.random.default_rng(5).standard_normal((ring.n_nodes, 3)) * 1e-8
    du[ring.fixed_mask()] = 0.0
    _, f = evaluate(k, np.stack([du, -du]))
    lin = (Km @ du.ravel()).reshape(-1, 3)
    free = ~ring.fixed_mask()
    fd = 0.5 * (f[0] - f[1])
    assert np.abs((fd - lin)[free]).max() <= 1e-6 * np.abs(lin[free]).max()
    assert lay.size == ring.n_cells


def test_ring_load_resultant_and_follower_at_rest():
    """Per radian the dead Gaussian load integrates to a^2/2 (1 - exp(-R^2/a^2)); the
    follower load on the undeformed surface is the same vector."""
    from taichi_skin import jet
    r = np.concatenate([[0.0], np.geomspace(5e-5, 15e-3, 40)])
    lat = RingLattice(r, np.linspace(0, 1e-3, 3), np.zeros(2, np.int64), ["A"])
    a = 1e-3
    f = jet.nodal_load(lat, a)
    exact = 0.5 * a * a * (1.0 - math.exp(-(15e-3 / a) ** 2))
    assert abs(-f[:, 2].sum() / exact - 1.0) < 1e-6
    assert np.abs(f[:, 0]).max() == 0.0
    ff = jet.follower_load(lat, np.zeros((lat.n_nodes, 3)), a)
    assert np.abs(ff - f).max() <= 1e-14 * np.abs(f).max()


# ------------------------------------------------------------------------------ scenes

def test_geometry_key_and_presets():
    import taichi_skin
    from taichi_skin.scene_schema import SceneError
    s = taichi_skin.load_scene(YOUNG, {"lattice.preset": "axi_tiny"})
    assert s.geometry == "axisymmetric"
    assert taichi_skin.load_scene(YOUNG, {"lattice.preset": "tiny"}).geometry == "quarter"
    assert taichi_skin.load_scene(YOUNG).lattice.preset == "axi_converged"   # base.toml
    with pytest.raises(SceneError, match=r"rev.geometry: unknown value 'cylinder'; allowed: "
                                         r"quarter, axisymmetric"):
        taichi_skin.load_scene(YOUNG, {"rev.geometry": "cylinder"})
    with pytest.raises(SceneError, match=r"lattice.preset: 'standard' is a quarter lattice but "
                                         r"rev.geometry is 'axisymmetric'; allowed: for "
                                         r"axisymmetric: axi_tiny, axi_coarse"):
        taichi_skin.load_scene(YOUNG, {"rev.geometry": "axisymmetric",
                                       "lattice.preset": "standard"})
    with pytest.raises(SceneError, match=r"lattice.preset: 'axi_converged' is an axisymmetric "
                                         r"lattice but rev.geometry is 'quarter'"):
        taichi_skin.load_scene(YOUNG, {"rev.geometry": "quarter"})
    # a written scene loads back equal, and a preset override switches the geometry
    from taichi_skin.scene_overrides import apply_overrides
    assert apply_overrides(s, {"lattice.preset": "coarse"}).geometry == "quarter"
    assert apply_overrides(s, {"schedule.dwell_s": 2.0}).geometry == "axisymmetric"


def test_symmetry_breaking_effects_refused(tmp_path):
    """Unequal pre-tension, or a user effect that does not declare itself axisymmetric: one
    line naming the effect and the way out, before any solve."""
    import taichi_skin
    from taichi_skin.scene_schema import SceneError
    from taichi_skin.simulate import Simulation
    s = taichi_skin.load_scene(YOUNG, {"lattice.preset": "axi_tiny", "effects": [
        {"kind": "pretension", "sigma_x_kPa": 5.0, "sigma_y_kPa": 1.0}]})
    with pytest.raises(SceneError, match=r"effects: pretension sigma_x_kPa \[5.0\] != "
                                         r"sigma_y_kPa \[1.0\] is not axisymmetric; allowed: "
                                         r"axisymmetric effects, or rev.geometry = \"quarter\""):
        Simulation(s, quiet=True)
    (tmp_path / "mine.py").write_text(
        "from taichi_skin.effects import Effect, Param\n"
        "class Lag(Effect):\n"
        "    name = 'lag'\n    hook = 'load'\n"
        "    params = {'k': Param('-', 0.0, 0.0, 1.0, 0.1, log=False)}\n")
    scene_file = tmp_path / "s.toml"
    scene_file.write_text(f'extends = "{YOUNG.as_posix()}"\n[lattice]\npreset = "axi_tiny"\n'
                          '[[effects]]\nkind = "mine.py:Lag"\nk = 0.1\n')
    with pytest.raises(SceneError, match="lag does not declare itself axisymmetric"):
        Simulation(taichi_skin.load_scene(scene_file), quiet=True)


# ------------------------------------------------------------------------------ closed forms

def test_slab_closed_form_converges(taichi_runtime):
    """Homogeneous slab (small strain) under the Gaussian load in a 45 mm cylinder: levels 2
    and 3 of the verification family (nested, refined by 2), error against
    analytic.layer_deflection falling, below 0.25 % at level 3 (docs/verification.md (f):
    0.43 %, 0.17 %, then 0.05 % and 0.012 % at levels 4 and 5)."""
    import verification as V
    err = []
    for level in (2, 3):
        sc = V.scene({**V.slab_overrides(level, 45.0), "rev.geometry": "axisymmetric"})
        res, _ = V.run_sim(V.simulation(sc))
        err.append(float(res[0].deflection_m[-1]) / float(V.slab_analytic(0.0)) - 1.0)
    assert abs(err[1]) < abs(err[0]) and abs(err[1]) < 2.5e-3, err


def test_quarter_and_ring_agree(taichi_runtime):
    """Same scene, same r-z resolution near the axis (the coarse preset's x nodes and z
    nodes), large strain, relaxed young moduli at 7277 Pa: the cylinder of radius 15 mm
    against the 15 mm quarter box, centre deflection within 0.5 % (measured +0.28 %: the
    ring's finer cells off the x axis outweigh the box's extra corners; docs/verification.md
    (f) separates the two parts)."""
    import verification as V
    mem = V.subject_moduli("young", relaxed=True)
    spec = V.family(1)
    out = {}
    for geo in ("quarter", "axisymmetric"):
        _, vals, _ = V.ours_static({**spec, "rev.geometry": geo}, {"young": mem}, nsteps=3)
        out[geo] = vals["young"]["deflection_m"]
    rel = out["axisymmetric"] / out["quarter"] - 1.0
    assert abs(rel) < 5e-3, out


# ------------------------------------------------------------------------------ effects

def test_every_effect_off_is_the_base_in_one_ensemble(taichi_runtime):
    """Base, then every built-in effect at its off values (pre-tension with sigma_x =
    sigma_y), one ensemble on axi_tiny: equal deflection histories to 1e-9 of the peak. DR
    tolerance 1e-8: the f64 round-off of the residual on this lattice (0.5 mm ring cells
    over the 5 um stratum corneum cells) sits near 1.5e-9 of the load."""
    import taichi_skin
    from taichi_skin.effects import effect_class
    from taichi_skin.simulate import Simulation
    kinds = ("second_maxwell", "strain_stiffening", "pretension", "volumetric_creep",
             "standoff_jet", "valve_lag", "incomplete_recovery", "sensor_drift")
    short = {"lattice.preset": "axi_tiny", "schedule.ramp_s": 1.0, "schedule.dwell_s": 0.5,
             "schedule.return_s": 1.0, "schedule.adaptive": False, "schedule.dt_ramp_s": 0.25,
             "schedule.dt_dwell_s": 0.25, "schedule.dt_return_s": 0.5,
             "solver.tolerance": 1e-8, "solver.residual_floor_N": 1e-13}
    scene = taichi_skin.load_scene(YOUNG, short)
    members = [{}] + [{"effects": [{"kind": k, **{n: p.off for n, p in
                                                    effect_class(k).params.items()}}]}
                      for k in kinds]
    res = Simulation(scene, members, quiet=True).run()
    assert all(r.status == "ok" for r in res)
    d0 = res[0].deflection_m
    for kind, r in zip(kinds, res[1:]):
        assert np.abs(r.deflection_m - d0).max() <= 1e-9 * d0.max(), kind


# ------------------------------------------------------------------------------ records

def test_run_writes_ring_and_revolved_fields(tmp_path):
    """`taichi-skin run --lattice axi_tiny`: the CSV and summary as on the quarter, the r-z
    quads and the revolved hexahedra in XDMF (meshio reads both back), the pictures."""
    import meshio
    from taichi_skin.cli import main
    out = tmp_path / "run"
    rc = main(["run", str(YOUNG), "--lattice", "axi_tiny", "--set", "schedule.return_s=2.0",
               "--out", str(out), "--quiet"])
    assert rc == 0
    import json
    summ = json.loads((out / "summary.json").read_text())
    assert summ["status"] == "ok" and "axisymmetric" in summ["lattice"]
    for name, cell, ncomp in (("fields.xdmf", "quad", 3), ("fields_3d.xdmf", "hexahedron", 3)):
        with meshio.xdmf.TimeSeriesReader(out / name) as reader:
            points, cells = reader.read_points_cells()
            assert cells[0].type == cell
            t, pd, cd = reader.read_data(0)
            assert pd["displacement_m"].shape == (len(points), ncomp)
    pngs = {p.name for p in out.glob("*.png")}
    assert {"deflection.png", "uz_top_end_of_dwell.png", "uz_section_end_of_dwell.png"} <= pngs


def test_direct_preconditioner_is_the_exact_inverse(taichi_runtime):
    from taichi_skin.lattice import build_lattice
    from taichi_skin.solver import precondition, stiffness
    import taichi_skin
    lat = build_lattice(taichi_skin.load_scene(YOUNG, {"lattice.preset": "axi_tiny"}))
    lay = lat.cell_layer_id
    K, _ = stiffness.assemble(lat, np.where(lay == 0, 4e6, 1e3), np.where(lay == 0, 3e7, 1e4))
    A = stiffness.apply_dirichlet(K, lat.fixed_mask())
    M = precondition.build("auto", A, lat, lat.fixed_mask())
    assert M.name == "direct"
    x = np.random.default_rng(2).standard_normal((lat.n_dofs, 2))
    assert np.abs(M.apply(A @ x) - x).max() <= 1e-8 * np.abs(x).max()


def test_ring_hencky_matches_eigh(taichi_runtime):
    """The ring element's block Hencky routine against numpy's eigh, on block-form Green
    strains with distinct, nearly equal (1e-9 apart) and equal r-z eigenvalues, and a hoop
    strain equal to one of them: H and U^-1 to 1e-12."""
    from taichi_skin.solver.kernels import hencky_strain
    rng = np.random.default_rng(7)
    E = []
    for gap in (0.3, 1e-3, 1e-9, 0.0):
        for _ in range(6):
            a, t = rng.uniform(-0.3, 0.6, 2)
            th = rng.uniform(0, np.pi)
            R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
            B2 = R @ np.diag([a, a + gap]) @ R.T
            M = np.zeros((3, 3))
            M[np.ix_([0, 2], [0, 2])] = B2
            M[1, 1] = t if gap else a
            E.append(M)
    E = np.array(E)
    H, Ui = hencky_strain(E, ring=True)
    for e, h, ui in zip(E, H, Ui):
        w, V = np.linalg.eigh(np.eye(3) + 2 * e)
        assert np.abs(h - V @ np.diag(0.5 * np.log(w)) @ V.T).max() < 1e-12
        assert np.abs(ui - V @ np.diag(w ** -0.5) @ V.T).max() < 1e-12


def test_diagnosis_leaves_out_symmetry_breaking_candidates():
    """On the ring lattice the pre-tension candidate (its sigma_x, sigma_y columns apart
    break the symmetry) is left out with a line that says how to test it; the others stay."""
    import taichi_skin
    from taichi_skin import diagnose as dg
    scene = taichi_skin.load_scene(YOUNG, {"lattice.preset": "axi_tiny"})
    cands = dg.build_candidates(["pretension", "second_maxwell"])
    keep, out = dg.candidates_for_geometry(cands, scene)
    assert [c.kind for c in keep] == ["second_maxwell"]
    assert len(out) == 1 and out[0].kind == "pretension"
    assert "left out on the axisymmetric lattice" in out[0].message
    assert "--lattice standard" in out[0].message
    quarter = taichi_skin.load_scene(YOUNG, {"lattice.preset": "tiny"})
    assert len(dg.candidates_for_geometry(cands, quarter)[0]) == 2


def test_layered_closed_form_with_the_stratum_corneum(taichi_runtime):
    """Small strain, young relaxed (SC 14 MPa over VE, DE, HY), 7277 Pa, a 45 mm cylinder with
    axi_converged's cells near the axis: against the laterally infinite four-layer closed form
    (analytic.central_deflection, 1.2167 mm) within 0.2 % (measured +0.03 %; the 15 mm
    cylinder itself is -1.24 % stiffer; the standard quarter was -1.6 % off)."""
    import verification as V
    P0 = 7277.0
    an = V.analytic.central_deflection(P0, V.A_MM * 1e-3, V.analytic.skin_layers(
        [V.YOUNG["E"][n] for n in V.LAYERS]))
    sc = V.scene({"lattice.preset": "custom", "rev.geometry": "axisymmetric", "lattice.nx": 80,
                  "lattice.dx0_mm": 0.06, "lattice.cells_z": dict(SC=2, VE=4, DE=16, HY=32),
                  "lattice.hy_growth": 1.4 ** 0.25, "rev.size_mm": [45.0, 45.0],
                  **V.static_schedule(1), "solver.kinematics": "small",
                  "jet.peak_pressure_Pa": P0, "solver.tolerance": 1e-8,
                  "solver.residual_floor_N": 1e-14, **V.subject_moduli("young", relaxed=True)})
    res, _ = V.run_sim(V.simulation(sc))
    assert abs(res[0].deflection_m[-1] / an - 1.0) < 2e-3


def test_multigrid_on_the_ring_lattice_agrees_with_direct(taichi_runtime):
    """The V-cycle (z-line smoothing, r semi-coarsening on node shape (nr+1, 1, nz+1)) and the
    exact banded inverse give the same protocol on axi_coarse to the DR tolerance."""
    import taichi_skin
    from taichi_skin.simulate import Simulation
    short = {"lattice.preset": "axi_coarse", "schedule.ramp_s": 1.0, "schedule.dwell_s": 0.5,
             "schedule.return_s": 1.0, "schedule.adaptive": False, "schedule.dt_ramp_s": 0.25,
             "schedule.dt_dwell_s": 0.25, "schedule.dt_return_s": 0.5, "solver.tolerance": 1e-8}
    d = {}
    for pc in ("direct", "multigrid"):
        sc = taichi_skin.load_scene(YOUNG, {**short, "solver.preconditioner": pc})
        sim = Simulation(sc, quiet=True)
        d[pc] = sim.run()[0].deflection_m
        levels = sim.info["preconditioner_builds"][0]["levels"]
        assert ("Cholesky" in levels) == (pc == "direct"), levels
    assert np.abs(d["direct"] - d["multigrid"]).max() <= 1e-6 * d["direct"].max()


@pytest.mark.parametrize("preset", ["axi_tiny", "axi_coarse", "axi_converged", "axi_fine"])
def test_ring_preset_lattice(preset):
    """The ring presets: nodes exactly at the seven probe depths on the axis, layer-conforming
    z, radius 15 mm graded from dx0 at the axis, the boundary conditions (bottom fixed, u_r = 0
    on the axis and the rim, u_theta = 0)."""
    import taichi_skin
    from taichi_skin.lattice import build_lattice
    from taichi_skin.lattice_presets import LATTICE_PRESETS
    scene = taichi_skin.load_scene(YOUNG, {"lattice.preset": preset})
    lat = build_lattice(scene)
    spec = LATTICE_PRESETS[preset]
    assert lat.geometry == "axisymmetric" and lat.shape[0] == spec["nx"]
    assert lat.shape[2] == sum(spec["cells_z"].values())
    assert lat.r_m[-1] == pytest.approx(15e-3, rel=1e-12)
    assert lat.r_m[1] == pytest.approx(min(spec["dx0_mm"], 15.0 / spec["nx"]) * 1e-3, rel=1e-9)
    H, pts, pn = lat.height_m, lat.points, lat.probe_nodes
    assert np.all(pts[pn, 0] == 0.0)
    assert np.abs((H - pts[pn, 2]) - np.array(scene.probes.depth_mm) * 1e-3).max() <= 1e-12
    bounds = np.cumsum([0.0] + [l.thickness_mm for l in scene.layers]) * 1e-3
    assert all(np.abs((H - lat.z_m) - d).min() <= 1e-12 for d in bounds)
    R, Z = pts[:, 0], pts[:, 2]
    expected = np.zeros((lat.n_nodes, 3), dtype=bool)
    expected[Z == 0.0, :] = True
    expected[(R == 0.0) | (R == lat.r_m[-1]), 0] = True
    expected[:, 1] = True
    assert np.array_equal(lat.fixed_mask(), expected)

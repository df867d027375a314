"""Lattice, load and solver of the quarter REV (docs/physics.md sections 2, 3 and 6).

- every lattice preset: probe nodes, boundary masks, geometric grading;
- the Gaussian jet's nodal load against its exact resultant;
- the dynamic relaxation against a direct sparse solve (small strain), for each preconditioner;
- the x <-> y symmetry of the solution on the square quarter;
- an ensemble against the same members run one by one, and the preconditioners against each
  other over a short schedule.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse.linalg as spla

import taichi_skin
from taichi_skin import jet
from taichi_skin.lattice import build_lattice
from taichi_skin.lattice_presets import LATTICE_PRESETS
from taichi_skin.scene_overrides import apply_overrides
from taichi_skin.simulate import Simulation
from taichi_skin.solver import stiffness

from conftest import SHORT_SCHEDULE, YOUNG

pytestmark = pytest.mark.usefixtures("taichi_runtime")

PROBE_DEPTH_MM = [0.0, 0.005, 0.01, 0.11, 0.61, 1.11, 6.11]     # docs/physics.md 3, young layers
DT = 0.1                                                        # the step of the static solves


def rel(a, b):
    """max |a - b| / max |b|."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.abs(a - b).max() / np.abs(b).max())


# ------------------------------------------------------------------------------ lattices

@pytest.mark.parametrize("preset", [p for p in LATTICE_PRESETS if not p.startswith("axi_")])
def test_preset_lattice(preset):
    """Nodes exactly at the seven probe depths, layer-conforming z, the boundary conditions
    of docs/physics.md 3, geometric grading in x and y from dx0 at the jet axis."""
    scene = taichi_skin.load_scene(YOUNG, {"lattice.preset": preset})
    lat = build_lattice(scene)
    spec = LATTICE_PRESETS[preset]
    nx, ny, nz = lat.shape
    assert nx == ny == spec["nx"]
    assert nz == sum(spec["cells_z"].values())
    # probes: seven nodes on the axis, exactly at the depths (1e-12 m)
    H = lat.height_m
    assert H == pytest.approx(11.11e-3, rel=1e-12)
    assert np.allclose(scene.probes.depth_mm, PROBE_DEPTH_MM, rtol=0, atol=1e-12)
    pts = lat.points
    pn = lat.probe_nodes
    assert len(pn) == 7 and len(set(pn.tolist())) == 7
    assert np.all(pts[pn, 0] == 0.0) and np.all(pts[pn, 1] == 0.0)
    assert np.abs((H - pts[pn, 2]) - np.array(PROBE_DEPTH_MM) * 1e-3).max() <= 1e-12
    assert lat.top_node == pn[0]
    # layer-conforming: every interface is a node plane, each cell row in its layer
    depth_nodes = H - lat.z_m
    bounds = np.cumsum([0.0] + [l.thickness_mm for l in scene.layers]) * 1e-3
    for d in bounds:
        assert np.abs(depth_nodes - d).min() <= 1e-12
    mid_row = 0.5 * (depth_nodes[1:] + depth_nodes[:-1])
    expected_layer = np.searchsorted(bounds, mid_row) - 1
    assert np.array_equal(lat.cell_layer, expected_layer)
    for li, l in enumerate(scene.layers):
        assert (lat.cell_layer == li).sum() == spec["cells_z"][l.name]
    # the hypodermis: geometric from the DE-HY interface down to mid-HY, then uniform
    n_hy = spec["cells_z"]["HY"]
    assert np.all(lat.cell_layer[:n_hy] == 3)            # HY: the bottom cell rows
    hy = np.diff(depth_nodes[: n_hy + 1][::-1])          # cell sizes from DE-HY downwards
    half = n_hy // 2
    upper, lower = hy[:half], hy[half:]
    assert np.allclose(upper[1:] / upper[:-1], spec["hy_growth"], rtol=1e-9)
    assert np.allclose(lower, lower[0], rtol=1e-9)
    # boundary conditions, from the coordinates
    X, Y, Z = pts.T
    Lx, Ly = lat.x_m[-1], lat.y_m[-1]
    assert Lx == pytest.approx(15e-3, rel=1e-12) and Ly == pytest.approx(15e-3, rel=1e-12)
    expected = np.zeros((lat.n_nodes, 3), dtype=bool)
    expected[Z == 0.0, :] = True                  # bottom fixed
    expected[X == 0.0, 0] = True                  # symmetry plane x = 0: u_x = 0
    expected[Y == 0.0, 1] = True                  # symmetry plane y = 0: u_y = 0
    expected[X == Lx, 0:2] = True                 # outer faces: zero horizontal displacement
    expected[Y == Ly, 0:2] = True
    mask = lat.fixed_mask()
    assert mask.shape == (lat.n_nodes, 3)
    assert np.array_equal(mask, expected)
    assert not mask[lat.top_node, 2]              # the jet axis moves vertically
    # geometric grading in x and y: increasing cells, one constant ratio, first cell dx0
    for c in (lat.x_m, lat.y_m):
        assert c[0] == 0.0
        h = np.diff(c)
        q = h[1:] / h[:-1]
        assert np.all(h > 0) and q.min() > 1.0
        assert np.ptp(q) <= 1e-9 * q.mean()
        assert h[0] == pytest.approx(spec["dx0_mm"] * 1e-3, rel=1e-6)


@pytest.mark.parametrize("preset", ["tiny", "coarse"])
def test_pressure_resultant(preset):
    """The consistent nodal load of exp(-(r/a)^2) sums to its exact integral over the quarter,
    acts downwards on the top nodes only."""
    scene = taichi_skin.load_scene(YOUNG, {"lattice.preset": preset})
    lat = build_lattice(scene)
    a = scene.jet.a_m
    assert a == pytest.approx(1e-3)
    f = jet.nodal_load(lat, a)
    exact = jet.quarter_resultant(a, lat.x_m[-1], lat.y_m[-1])
    assert -f[:, 2].sum() == pytest.approx(exact, rel=1e-3)
    assert exact == pytest.approx(np.pi * a * a / 4.0, rel=1e-6)   # the quarter holds it all
    assert np.all(f[:, :2] == 0.0) and np.all(f[:, 2] <= 0.0)
    top = np.zeros(lat.n_nodes, dtype=bool)
    top[lat.top_faces.ravel()] = True
    assert np.all(f[~top] == 0.0)


# ------------------------------------------------------------------------------ static solves

# Small-strain scenes of the dynamic-relaxation tests. Diagonal (Jacobi) masses do not converge
# on the skin lattice (docs/physics.md 6: kappa(M^-1 K) ~ 1e8 on the tiny lattice, from the 5 um
# stratum-corneum cells), so the diagonal preconditioner is checked on the same tiny lattice
# shape with thick (0.5 mm) top layers, one modulus and nu = 0.3: about 400 iterations a step.
MILD = {"layers.SC.thickness_mm": 0.5, "layers.VE.thickness_mm": 0.5, "material.nu": 0.3,
        **{f"layers.{n}.E_inf_MPa": 0.005 for n in ("SC", "VE", "DE", "HY")}}
STATIC_CASES = {
    "multigrid": ({}, "multigrid"),
    "line": ({}, "line"),
    "diagonal_mild": (MILD, "diagonal"),
    "multigrid_mild": (MILD, "multigrid"),
}


@pytest.fixture(scope="module")
def small_sims():
    """Small-strain Simulations on the tiny lattice, built on first use."""
    cache = {}

    def get(case):
        if case not in cache:
            over, pc = STATIC_CASES[case]
            scene = taichi_skin.load_scene(YOUNG, {
                "lattice.preset": "tiny", "solver.kinematics": "small",
                "solver.preconditioner": pc, "solver.tolerance": 1e-9,
                "solver.max_iterations": 20000, **SHORT_SCHEDULE, **over})
            cache[case] = Simulation(scene, quiet=True)
        return cache[case]
    return get


def effective_moduli(scene, dt):
    """Per-layer G_inf + G1 g(dt/tau_d), K_inf + K1 g(dt/tau_v), g(x) = (1 - e^-x) / x:
    the tangent of one step of the exponential integrator (docs/physics.md 5)."""
    g = lambda tau: 1.0 if np.isinf(tau) else -np.expm1(-dt / tau) / (dt / tau)
    G = np.array([l.G_inf_Pa + l.G1_Pa * g(l.tau_d_s) for l in scene.layers])
    K = np.array([l.K_inf_Pa + l.K1_Pa * g(l.tau_v_s) for l in scene.layers])
    return G, K


@pytest.fixture(scope="module")
def static_solutions(small_sims):
    """(DR solution, direct solution, DR stats) of the full peak load in one step of DT from
    rest, per case."""
    cache = {}

    def get(case):
        if case not in cache:
            sim = small_sims(case)
            lat = sim.lattice
            sim.k.reset_state()
            sim.set_step(DT)
            sim.dr.tol = 1e-9
            fext = sim.p_peak[:, None, None] * sim.g
            u, st = sim.dr.solve(np.zeros_like(fext), fext)
            G, K = effective_moduli(sim.base, DT)
            Gp, Kp = stiffness.effective_moduli(sim.G_inf, sim.K_inf, sim.G1, sim.K1,
                                                sim.tau_d, sim.tau_v, DT)
            lay = lat.cell_layer_id                                # Gp, Kp: per cell
            assert np.allclose(Gp[0], G[lay], rtol=1e-12) and np.allclose(Kp[0], K[lay], rtol=1e-12)
            A, _ = stiffness.assemble(lat, G[lay], K[lay])
            A = stiffness.apply_dirichlet(A, lat.fixed_mask())
            rhs = (fext[0] * sim.free).ravel()
            ref = spla.spsolve(A.tocsc(), rhs)
            ref += spla.spsolve(A.tocsc(), rhs - A @ ref)          # one refinement step
            cache[case] = (u[0], ref.reshape(-1, 3), st, sim)
        return cache[case]
    return get


@pytest.mark.parametrize("case", ["multigrid", "line", "diagonal_mild"])
def test_dynamic_relaxation_matches_direct_solve(static_solutions, case):
    """Small strain, one step of 0.1 s under the peak load from rest: the preconditioned DR
    (tolerance 1e-9) reaches the direct solution of the assembled step tangent: top deflection
    to 1e-6, displacement norm to 1e-5."""
    u, ref, st, sim = static_solutions(case)
    assert st.converged.all(), st.messages
    assert st.residual[0] <= 1e-9
    top = sim.lattice.top_node
    assert ref[top, 2] < 0                               # pushed into the skin
    assert abs(u[top, 2] / ref[top, 2] - 1.0) <= 1e-6
    assert np.linalg.norm(u - ref) <= 1e-5 * np.linalg.norm(ref)
    assert np.all(u[~sim.free] == 0.0)                  # the boundary conditions hold exactly


def swap_error(lattice, u):
    """max over nodes of |u_x(x, y) - u_y(y, x)|, |u_y(x, y) - u_x(y, x)|, |u_z(x, y) -
    u_z(y, x)| relative to max |u| (x <-> y mirror of the square quarter)."""
    nx1, ny1, nz1 = lattice.node_shape
    assert nx1 == ny1 and np.array_equal(lattice.x_m, lattice.y_m)
    U = u.reshape(nx1, ny1, nz1, 3)
    S = U.transpose(1, 0, 2, 3)
    err = max(np.abs(U[..., 0] - S[..., 1]).max(), np.abs(U[..., 1] - S[..., 0]).max(),
              np.abs(U[..., 2] - S[..., 2]).max())
    return err / np.abs(U).max()


@pytest.mark.parametrize("case", ["multigrid", "line"])
def test_small_strain_solution_is_swap_symmetric(static_solutions, case):
    """Axisymmetric load on the square quarter: u_x(x, y) = u_y(y, x) to 1e-8 relative, for
    the DR solution and the direct one."""
    u, ref, st, sim = static_solutions(case)
    assert swap_error(sim.lattice, ref) <= 1e-8
    assert swap_error(sim.lattice, u) <= 1e-8


# ------------------------------------------------------------------------------ ensembles

MEMBERS = [{}, {"material.eta_d_MPa_s": 1e-3}, {"layers.HY.E_inf_MPa": 0.003}]
# tight solver settings so that the comparisons measure the implementation, not the tolerance:
# the ensemble shares one preconditioner (built on member 0's tangent) where a single run
# builds its own, so members agree only to the solver tolerance (7e-10 at tolerance 1e-6).
# The floor (free return, f_ext = 0) is about the tolerance times the peak load's norm (3e-3 N).
# The release step's first attempt does not reach it (the run then walks the release in four
# parts): a budget of 400 iterations keeps that attempt short; no step needs more than 130.
TIGHT = {"solver.tolerance": 1e-8, "solver.residual_floor_N": 3e-11,
         "solver.max_iterations": 400}
DEFAULT_SOLVER = {"solver.tolerance": 1e-6, "solver.residual_floor_N": 1e-9,
                  "solver.max_iterations": 3000}


@pytest.fixture(scope="module")
def young_short(young_tiny):
    return apply_overrides(young_tiny, {**SHORT_SCHEDULE, **TIGHT})


@pytest.fixture(scope="module")
def ensemble_runs(young_short):
    """The 3-member ensemble and the three members run one by one (large strain, fixed steps:
    8 steps over ramp 1 s, dwell 0.5 s, return 1 s), and the single-run Simulations."""
    ens = Simulation(young_short, MEMBERS, quiet=True).run()
    sims = [Simulation(apply_overrides(young_short, m), quiet=True) for m in MEMBERS]
    singles = [s.run()[0] for s in sims]
    return ens, singles, sims


def test_ensemble_equals_single_runs(ensemble_runs):
    """Each ensemble member equals its own single run on the same time grid: probe u_z and
    deflection to 1e-10 relative, probe sigma_zz to 1e-8 (a stress of the 5 um stratum-corneum
    cells, differentiated from displacements converged to 1e-8)."""
    ens, singles, _ = ensemble_runs
    assert len(ens) == len(MEMBERS)
    for e, s in zip(ens, singles):
        assert e.status == "ok" and s.status == "ok", (e.status, s.status)
        assert np.array_equal(e.time_s, s.time_s)
        assert len(e.time_s) == 10   # t = 0, 4 ramp, 2 dwell, a short release step, 2 return
        assert e.phase == s.phase
        assert rel(e.deflection_m, s.deflection_m) <= 1e-10
        assert rel(e.probe_uz_m, s.probe_uz_m) <= 1e-10
        assert rel(e.probe_szz_Pa, s.probe_szz_Pa) <= 1e-8
        assert np.array_equal(e.pressure_Pa, s.pressure_Pa)
    # member 2 is a different problem (member 1 should be too: see the xfail test below)
    d = [e.deflection_m for e in ens]
    assert rel(d[2], d[0]) > 1e-2
    assert d[2].max() < d[0].max()                        # a stiffer hypodermis


def test_anchored_ensemble_agrees_to_the_tolerance_in_fewer_iterations(young_tiny):
    """anchor=True (a fit's Jacobian, a diagnosis's fingerprints): member 0 relaxes first and
    the others start from its solution shifted by their own predictor. The same equilibria are
    sought, so every member agrees with its joint run to the tolerance's level (1e-6; 1e-9
    seen here, 3e-7 of the peak on the coarse lattice's Jacobian), while a member that
    differs a little from member 0 (ln p + 1e-3, a fit's finite difference) needs at least
    30 % fewer iterations (36 % seen), and members that differ a lot (MEMBERS[1], [2]) still
    converge. The finite-difference column within 1e-3 of the joint one (3e-6 seen)."""
    sc = apply_overrides(young_tiny, {**SHORT_SCHEDULE, **DEFAULT_SOLVER})
    near = {"layers.HY.E_inf_MPa": young_tiny.layer("HY").E_inf_MPa * math.exp(1e-3)}
    members = [*MEMBERS, near]
    joint = Simulation(sc, members, quiet=True).run()
    anch = Simulation(sc, members, quiet=True, anchor=True).run()
    for a, j in zip(anch, joint):
        assert a.status == "ok" and j.status == "ok", (a.status, j.status)
        assert np.array_equal(a.time_s, j.time_s)
        assert rel(a.deflection_m, j.deflection_m) <= 1e-6
    it_j = joint[3].info["total_dr_iterations"]
    it_a = anch[3].info["total_dr_iterations"]
    assert it_a <= 0.7 * it_j, (it_a, it_j)
    assert anch[0].info["total_dr_iterations"] == joint[0].info["total_dr_iterations"]
    col_j = joint[3].deflection_m - joint[0].deflection_m
    col_a = anch[3].deflection_m - anch[0].deflection_m
    assert np.abs(col_a - col_j).max() <= 1e-3 * np.abs(col_j).max()


def test_material_override_of_an_ensemble_member_takes_effect(young_short):
    """{"material.eta_d_MPa_s": 1e-3} as an ensemble member sets eta_d in every layer, as the
    same override does in load_scene."""
    direct = taichi_skin.load_scene(YOUNG, {"lattice.preset": "tiny",
                                            "material.eta_d_MPa_s": 1e-3})
    assert [l.eta_d_MPa_s for l in direct.layers] == [1e-3] * 4
    member = apply_overrides(young_short, MEMBERS[1])
    assert [l.eta_d_MPa_s for l in member.layers] == [1e-3] * 4


@pytest.mark.parametrize("override, key", [
    ({"layers.HY.thickness_mm": 8.0}, "thickness_mm|probes"),   # the probes move with it
    ({"schedule.dwell_s": 2.0}, "'schedule'")])
def test_ensemble_member_that_needs_another_lattice_or_time_grid_is_refused(young_short,
                                                                           override, key):
    """One lattice and one time grid serve all members: a member with another layer
    thickness or schedule would silently run the base's, so it is refused, naming the key."""
    with pytest.raises(ValueError, match=key):
        Simulation(young_short, [{}, override], quiet=True)


def test_large_strain_solution_is_swap_symmetric(ensemble_runs, young_short):
    """Large strain, a quarter of the peak load in one step from rest: u_x(x, y) = u_y(y, x)
    to 1e-8 relative."""
    sim = ensemble_runs[2][0]
    sim.k.reset_state()
    sim.set_step(0.25)
    fext = 0.25 * sim.p_peak[:, None, None] * sim.g
    u, st = sim.dr.solve(np.zeros_like(fext), fext)
    assert st.converged.all(), st.messages
    assert -u[0, sim.lattice.top_node, 2] > 1e-4           # a large deflection (> 0.1 mm)
    assert swap_error(sim.lattice, u[0]) <= 1e-8


def test_preconditioners_agree_on_deflection_history(ensemble_runs, young_short, small_sims):
    """The same schedule solved with another preconditioner: top deflection histories agree to
    1e-6 relative. Multigrid (tolerance 1e-8) against line (the default 1e-6) on the young scene
    (large strain); multigrid against diagonal on the mild small-strain scene (diagonal masses
    do not converge on the skin), both at tolerance 1e-9."""
    mg = ensemble_runs[1][0]
    line = Simulation(apply_overrides(young_short, {**DEFAULT_SOLVER,
                                                    "solver.preconditioner": "line"}),
                      quiet=True).run()[0]
    assert line.status == "ok"
    assert np.array_equal(line.time_s, mg.time_s)
    assert rel(line.deflection_m, mg.deflection_m) <= 1e-6
    runs = {case: small_sims(case).run()[0] for case in ("multigrid_mild", "diagonal_mild")}
    assert all(r.status == "ok" for r in runs.values())
    assert rel(runs["diagonal_mild"].deflection_m, runs["multigrid_mild"].deflection_m) <= 1e-6
    assert runs["multigrid_mild"].deflection_m.max() > 0


class _Field:
    def __init__(self, v):
        self.v = np.array(v)

    def from_numpy(self, a):
        self.v = np.array(a)

    def to_numpy(self):
        return self.v.copy()

    def fill(self, x):
        self.v[...] = x


class _SofteningSpring:
    """Stand-in for the kernels: f_int(u) = k(u) u, k = 10 at small amplitude softening to 1,
    the way a mode of the stretched stratum corneum past the stability limit behaves."""
    np_real = np.float64

    def __init__(self):
        self.active, self.bad_cell = _Field(np.ones(1, np.int32)), _Field(np.zeros(1, np.int32))
        self.u, self.f = _Field(np.zeros((1, 1, 3))), _Field(np.zeros((1, 1, 3)))

    def set_active(self, mask):
        self.active.from_numpy(np.asarray(mask, np.int32))

    def internal_force_nd(self, u, f):
        f[...] = (1.0 + 9.0 / (1.0 + (u / 0.05) ** 2)) * u

    def internal_force(self):
        self.internal_force_nd(self.u.v, self.f.v)


class _Identity:
    def apply(self, R):
        return R


@pytest.mark.parametrize("stall", [60, None])
def test_stalled_limit_cycle_restarts_with_larger_lmax(stall):
    """l_max underestimated 10x on a softening spring: the iteration settles into a period-2
    limit cycle that neither grows nor turns NaN. The stall test restarts it with a larger
    l_max and it converges; without the stall test it runs out of iterations. (The bounds
    refined from the iterates are off here: they would cure it first, next test.)"""
    from taichi_skin.solver.relax import DynamicRelaxation
    dr = DynamicRelaxation(_SofteningSpring(), np.ones((1, 3), bool), _Identity(),
                           ([0.9], [1.0]), tol=1e-8, floor=1e-14,
                           max_iterations=3000)
    dr.adaptive_bounds = False
    if stall is None:
        dr.stall = 10 ** 9
    u, st = dr.solve(np.zeros((1, 1, 3)), np.full((1, 1, 3), 1e-3))
    if stall is None:
        assert not st.converged[0] and "no convergence" in st.messages[0][1]
    else:
        assert st.converged[0] and st.restarts[0] >= 1
        f = np.zeros_like(u)
        dr.k.internal_force_nd(u, f)
        np.testing.assert_allclose(f[0, 0], 1e-3, rtol=1e-7)      # equilibrium reached


def _coarse_rest_tangent():
    """The coarse young lattice, its tangent at rest with the step's moduli, Dirichlet rows."""
    scene = taichi_skin.load_scene(YOUNG, {"lattice.preset": "coarse"})
    lat = build_lattice(scene)
    G, K = effective_moduli(scene, DT)
    fixed = lat.fixed_mask()
    A, _ = stiffness.assemble(lat, G[lat.cell_layer_id], K[lat.cell_layer_id])
    return lat, stiffness.apply_dirichlet(A, fixed), fixed


@pytest.mark.parametrize("sweeps", [1, 4])
def test_taichi_vcycle_equals_host_vcycle(taichi_runtime, sweeps):
    """The multigrid V-cycle as Taichi kernels (parallel over lines and members) is the host
    (scipy) cycle: same hierarchy, same colour order; only the coarsest solve differs
    (inverse against LU). Three members at once; M^-1 symmetric positive definite."""
    from taichi_skin.solver import precondition
    lat, A, fixed = _coarse_rest_tangent()
    xy = (lat.x_m, lat.y_m)
    dev = precondition.Multigrid(A, lat.node_shape, xy, fixed, sweeps=sweeps, backend="taichi")
    host = precondition.Multigrid(A, lat.node_shape, xy, fixed, sweeps=sweeps, backend="host")
    assert dev.device is not None and len(dev.levels) >= 3
    assert dev.describe().endswith("(Taichi)") and host.describe().endswith("(host)")
    rng = np.random.default_rng(3)
    R = rng.standard_normal((A.shape[0], 3)) * (~fixed.ravel())[:, None]
    Zd, Zh = dev.apply(R), host.apply(R)
    assert np.abs(Zd - Zh).max() <= 1e-8 * np.abs(Zh).max()
    sym = R[:, 0] @ Zd[:, 1], R[:, 1] @ Zd[:, 0]
    assert abs(sym[0] - sym[1]) <= 1e-9 * abs(sym[0])
    assert np.all(np.einsum("ij,ij->j", R, Zd) > 0)


@pytest.mark.parametrize("members", [1, 5])
def test_host_vcycle_in_member_chunks_equals_the_scipy_cycle(taichi_runtime, members):
    """The host V-cycle for several members as Taichi kernels on 4-member chunks (5 members:
    one chunk padded) is the scipy cycle to round-off (1e-8, as for the Taichi cycle against
    the host one), column by column, and each column is the cycle of that column alone."""
    from taichi_skin.solver import precondition
    lat, A, fixed = _coarse_rest_tangent()
    M = precondition.Multigrid(A, lat.node_shape, (lat.x_m, lat.y_m), fixed, sweeps=2,
                               backend="host")
    R = np.random.default_rng(5).standard_normal((A.shape[0], members)) * (~fixed.ravel())[:, None]
    M.chunk_min_members = 10 ** 9
    Zs = M.apply(R)
    one = np.column_stack([M.apply(R[:, [j]]) for j in range(members)])
    M.chunk_min_members = 1
    Zc = M.apply(R)
    assert rel(Zc, Zs) <= 1e-8 and rel(one, Zs) <= 1e-8      # round-off, amplified by the
                                                              # 7000:1 stiffness contrast
    assert rel(M.apply(R[:, ::-1]), Zc[:, ::-1]) <= 1e-13     # reused work arrays, no leaks
    assert np.all(np.einsum("ij,ij->j", R, Zc) > 0)


def test_multigrid_backend_choice_is_checked():
    with pytest.raises(taichi_skin.SceneError, match="solver.multigrid_backend.*allowed"):
        taichi_skin.load_scene(YOUNG, {"solver.multigrid_backend": "gpu"})


def test_device_relaxation_takes_the_host_loops_path(young_short):
    """solver.dr_backend = "device" (the iteration on Taichi arrays, residual norms read every
    check_every iterations): with check_every = 1 the same iterates as the host loop with the
    Taichi V-cycle for a 2-member ensemble, up to the order of the sums: the host loop's dot
    products are numpy's (BLAS, one thread during a run), the device loop's Taichi
    reductions, so a residual within round-off of the tolerance may take one iteration more
    in one loop (seen once in 197, deflections then 2e-12 apart; the two orders agreed here
    only with 2 BLAS threads): at most one such step per member, deflection to 1e-10; with
    check_every = 4 a member may run up to 3 iterations past convergence: equal to the solver
    tolerance (1e-7 relative) at no more than 4 extra iterations per step and member. (The
    spectral bounds refined from the iterates move at the checks only, so the k = 4 path is
    compared with them off in both loops, the k = 1 path with them on.)"""
    members = [MEMBERS[0], MEMBERS[2]]
    for k, tol, bounds in ((1, 1e-10, True), (4, 1e-7, False)):
        host = Simulation(apply_overrides(young_short, {"solver.dr_backend": "host",
                                                        "solver.multigrid_backend": "taichi",
                                                        "solver.adaptive_bounds": bounds}),
                          members, quiet=True)
        h = host.run()
        sim = Simulation(apply_overrides(young_short, {"solver.dr_backend": "device",
                                                       "solver.check_every": k,
                                                       "solver.adaptive_bounds": bounds}),
                         members, quiet=True)
        d = sim.run()
        assert type(sim.dr).__name__ == "DeviceRelaxation"
        for a, b in zip(h, d):
            assert a.status == "ok" and b.status == "ok", (a.status, b.status)
            assert np.array_equal(a.time_s, b.time_s)
            assert rel(b.deflection_m, a.deflection_m) <= tol, k
            extra = np.asarray(b.iterations) - np.asarray(a.iterations)
            # per step: at most k - 1 extra per attempt (the release is walked in 4 parts)
            assert np.abs(extra).sum() <= 1 if k == 1 else 0 <= extra.min() <= extra.max() <= 12


def test_device_loop_checks_every_iteration_on_the_cpu(young_short):
    """solver.check_every = 0 (the default) is auto: 1 on the CPU, where reading the members'
    norms costs far less than an iteration; an explicit value is kept; negative refused."""
    auto = Simulation(apply_overrides(young_short, {"solver.dr_backend": "device"}), quiet=True)
    auto.run()
    assert young_short.solver.check_every == 0 and auto.dr.check_every == 1
    four = Simulation(apply_overrides(young_short, {"solver.dr_backend": "device",
                                                    "solver.check_every": 4}), quiet=True)
    four.run()
    assert four.dr.check_every == 4
    with pytest.raises(taichi_skin.SceneError, match="solver.check_every.*auto"):
        taichi_skin.load_scene(YOUNG, {"solver.check_every": -1})


def test_dr_backend_choice_is_checked():
    with pytest.raises(taichi_skin.SceneError, match="solver.dr_backend.*allowed"):
        taichi_skin.load_scene(YOUNG, {"solver.dr_backend": "gpu"})


def test_rayleigh_bounds_cure_an_underestimated_lmax_without_restart():
    """The same spring, l_max underestimated 10x: the Rayleigh quotient of the iterates
    proves the stiffer tangent, l_max moves to it within the step and the member converges
    to the equilibrium with no restart, in fewer iterations than the stall-and-restart path."""
    from taichi_skin.solver.relax import DynamicRelaxation

    def run(adaptive):
        dr = DynamicRelaxation(_SofteningSpring(), np.ones((1, 3), bool), _Identity(),
                               ([0.9], [1.0]), tol=1e-8, floor=1e-14, max_iterations=3000)
        dr.adaptive_bounds = adaptive
        return dr, *dr.solve(np.zeros((1, 1, 3)), np.full((1, 1, 3), 1e-3))

    dr, u, st = run(True)
    assert st.converged[0] and st.restarts[0] == 0
    assert dr.hi[0] > 5.0                              # the true l_max is 10
    f = np.zeros_like(u)
    dr.k.internal_force_nd(u, f)
    np.testing.assert_allclose(f[0, 0], 1e-3, rtol=1e-7)
    _, _, st_off = run(False)
    assert st.iterations[0] < st_off.iterations[0]


def test_rayleigh_quotient_of_a_linear_system_lies_in_its_spectrum():
    """On a linear SPD system (K diagonal, eigenvalues 1..50, identity M) the quotient
    (dr . dz) / (-dr . v), dr = -K v, lies within [l_min, l_max] for any update v and
    equals the eigenvalue along an eigenvector; a non-positive part means no estimate."""
    from taichi_skin.solver.relax import DynamicRelaxation
    rng = np.random.default_rng(3)
    k = np.linspace(1.0, 50.0, 30)
    for _ in range(20):
        v = rng.standard_normal(30)
        dr = -k * v
        assert 1.0 <= DynamicRelaxation.rayleigh(float(dr @ dr), -float(dr @ v)) <= 50.0
    e = np.zeros(30)
    e[7] = 0.3
    dr = -k * e
    assert DynamicRelaxation.rayleigh(float(dr @ dr), -float(dr @ e)) == pytest.approx(k[7])
    assert DynamicRelaxation.rayleigh(-1.0, 1.0) == np.inf


def test_vanished_load_converges_relative_to_the_largest_load_so_far():
    """The free return: f_ext = 0, so a tolerance relative to the step's own load would ask
    for the absolute floor. With load_scale (the largest load so far) the step stops at
    tol x that scale: residual below it, and fewer iterations than down to the floor."""
    from taichi_skin.solver.relax import DynamicRelaxation

    def run(scale):
        dr = DynamicRelaxation(_SofteningSpring(), np.ones((1, 3), bool), _Identity(),
                               ([0.9], [10.0]), tol=1e-6, floor=1e-14, max_iterations=3000)
        dr.load_scale = scale
        u, st = dr.solve(np.full((1, 1, 3), 1e-3), np.zeros((1, 1, 3)))
        f = np.zeros_like(u)
        dr.k.internal_force_nd(u, f)
        return st, float(np.linalg.norm(f))

    st, r = run(np.array([1e-2]))
    assert st.converged[0] and 1e-14 < r <= 1e-6 * 1e-2
    st0, r0 = run(None)
    assert st0.converged[0] and r0 <= 1e-14 and st.iterations[0] < st0.iterations[0]


def test_auto_backends_follow_the_lattice_size(young_tiny, monkeypatch):
    """solver backends "auto" on the CPU: the numpy loop and the scipy V-cycle on small
    lattices, the device loop and the Taichi V-cycle above DEVICE_LOOP_DOFS (measured faster
    on the standard lattice, slower on the coarse one: docs/solver.md)."""
    sim = Simulation(young_tiny, quiet=True)
    assert sim.lattice.n_dofs <= Simulation.DEVICE_LOOP_DOFS
    assert (sim._dr_backend(), sim._mg_backend()) == ("host", "host")
    monkeypatch.setattr(Simulation, "DEVICE_LOOP_DOFS", sim.lattice.n_dofs - 1)
    assert (sim._dr_backend(), sim._mg_backend()) == ("device", "taichi")


def test_multigrid_sweeps_auto_rule():
    """solver.multigrid_sweeps = 0: 2 sweeps for one member above 40,000 dofs, else 4; an
    explicit count is kept; a negative one is refused naming the key."""
    from types import SimpleNamespace
    from taichi_skin.simulate import Simulation

    def sweeps(n, B, dofs):
        sim = SimpleNamespace(base=SimpleNamespace(solver=SimpleNamespace(multigrid_sweeps=n)),
                              B=B, lattice=SimpleNamespace(n_dofs=dofs),
                              FEW_SWEEPS_DOFS=Simulation.FEW_SWEEPS_DOFS)
        return Simulation._mg_sweeps(sim)
    assert sweeps(0, 1, 88_209) == 2
    assert sweeps(0, 8, 88_209) == 4
    assert sweeps(0, 1, 8_619) == 4
    assert sweeps(3, 1, 88_209) == 3
    with pytest.raises(taichi_skin.SceneError, match="solver.multigrid_sweeps"):
        taichi_skin.load_scene(YOUNG, {"solver.multigrid_sweeps": -1})


def test_taichi_element_tangents_equal_the_numpy_ones(taichi_runtime):
    """The assembled tangent's element matrices from the Taichi kernel (stiffness_kernels)
    are the numpy reference's to round-off: at rest, and deformed with an initial stress."""
    from taichi_skin.solver.stiffness_kernels import element_tangents
    scene = taichi_skin.load_scene(YOUNG, {"lattice.preset": "tiny"})
    lat = build_lattice(scene)
    G, detJ = stiffness.element_gradients(lat)
    C = G.shape[0]
    rng = np.random.default_rng(3)
    Gc, Kc = rng.uniform(1.0, 2.0, C), rng.uniform(5.0, 9.0, C)
    ue = np.ascontiguousarray((0.05 * lat.points.max() * rng.standard_normal(
        (lat.n_nodes, 3)))[lat.hexes])
    S = rng.standard_normal((C, 3, 3))
    S = S + S.transpose(0, 2, 1)
    for u, s in ((None, None), (ue, S)):
        ref = stiffness._element_tangents(G, detJ, Gc, Kc, u, s)
        out = np.zeros((C, 24, 24))
        dummy = np.zeros((1, 1, 3))
        element_tangents(np.ascontiguousarray(G), np.ascontiguousarray(detJ), Gc, Kc,
                         dummy if u is None else u, dummy if s is None else s,
                         u is not None, s is not None, out)
        assert np.abs(out - ref).max() <= 1e-12 * np.abs(ref).max()
        assert np.abs(out - out.transpose(0, 2, 1)).max() <= 1e-12 * np.abs(ref).max()


def test_blas_runs_on_one_thread_while_a_solve_runs(taichi_runtime):
    """The context Simulation.run holds: numpy's BLAS at one thread on the CPU (its spinning
    workers took the cores from the Taichi kernels, docs/solver.md), the threads given back
    after."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    from taichi_skin.solver.runtime import blas_one_thread
    blas = lambda: [p["num_threads"] for p in threadpoolctl.threadpool_info()   # noqa: E731
                    if p["user_api"] == "blas"]
    before = blas()
    with blas_one_thread():
        assert blas() and all(n == 1 for n in blas())
    assert blas() == before

"""The lattice kernels against closed forms (docs/physics.md sections 4-5).

- patch test: a homogeneous deformation of a randomly distorted lattice gives the closed-form
  Hencky-Zener Cauchy stress in every cell and no force on the interior nodes;
- objectivity: a rotation applied after the stretch rotates the stress, a rigid rotation of any
  size gives no stress;
- one-point Zener relaxation under a confined strain step (and a ramp then hold), exact for the
  exponential integrator;
- creep under a uniaxial stress step: second-order convergence in dt to the closed form;
- the closed-form spectral Hencky strain and inverse stretch against numpy's eigh.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from taichi_skin import zener
from taichi_skin.solver import stiffness

from conftest import CUBE_CELLS, CUBE_M, hencky_cauchy

B, L = 2, 2
NU = 0.45
# two layers (layer 0 is the top cell row) with their own Zener parameters
E_INF = np.array([2.0e3, 3.8e4])
E1 = np.array([2.9e3, 1.2e4])
TAU_D = np.array([0.15, 0.4])
# member 0: tau_v = tau_d; member 1: its own volumetric time (layer B: no volumetric relaxation)
TAU_V = np.array([TAU_D, [0.55, np.inf]])


def moduli(E, nu=NU):
    """(G, K) of Young's modulus E and Poisson's ratio nu."""
    E = np.asarray(E, dtype=float)
    return E / (2.0 * (1.0 + nu)), E / (3.0 * (1.0 - 2.0 * nu))


G_INF, K_INF = moduli(E_INF)
G1, K1 = moduli(E1)


def zener_coefficients(dt, G1, K1, tau_d, tau_v):
    """a = exp(-dt/tau), b_d = 2 G1 tau_d/dt (1 - a_d), b_v = K1 tau_v/dt (1 - a_v) with their
    limits dt -> 0 (a = 1, b = the Maxwell modulus: an exact jump) and tau = inf (a = 1, b = M1)."""
    def one(M1, tau):
        tau = np.asarray(tau, dtype=float)
        finite = np.isfinite(tau)
        x = np.where(finite, dt / np.where(finite, tau, 1.0), 0.0)
        g = np.where(x > 0, -np.expm1(-x) / np.where(x > 0, x, 1.0), 1.0)
        return np.exp(-x), M1 * g
    a_d, b_d = one(2.0 * np.asarray(G1), tau_d)
    a_v, b_v = one(np.asarray(K1), tau_v)
    return a_d, b_d, a_v, b_v


def set_params(k, **values):
    """Set the six per-layer parameter arrays of kernel object k, broadcast to (B, L)."""
    for name in ("G_inf", "K_inf", "a_d", "b_d", "a_v", "b_v"):
        k.set_layer_params(name, np.broadcast_to(np.asarray(values[name], float), (B, L)).copy())


def set_step(k, dt, tau_v=TAU_V):
    a_d, b_d, a_v, b_v = zener_coefficients(dt, G1[None], K1[None], TAU_D[None], tau_v)
    set_params(k, G_inf=G_INF[None], K_inf=K_INF[None], a_d=a_d, b_d=b_d, a_v=a_v, b_v=b_v)


def voigt(S):
    """xx, yy, zz, yz, xz, xy of a 3x3 tensor (the order of the kernels' sig)."""
    return np.array([S[0, 0], S[1, 1], S[2, 2], S[1, 2], S[0, 2], S[0, 1]])




def rotation(axis, angle):
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    W = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * W + (1.0 - np.cos(angle)) * W @ W


def homogeneous(X, F):
    """u = (F - I) X for every node."""
    return X @ (np.asarray(F) - np.eye(3)).T


def interior_nodes(n=CUBE_CELLS):
    I, J, K = np.meshgrid(*(np.arange(n + 1),) * 3, indexing="ij")
    inside = lambda A: (A > 0) & (A < n)
    return (inside(I) & inside(J) & inside(K)).ravel()


def evaluate(k, u):
    """Cauchy stress (B, n_cells, 6) and internal forces (B, n_nodes, 3) at u (B, n_nodes, 3)."""
    k.u.from_numpy(np.ascontiguousarray(u, dtype=np.float64))
    k.cauchy()
    sig = k.sig.to_numpy()
    k.internal_force()
    return sig, k.f.to_numpy()


# ------------------------------------------------------------------------------ patch test

F_GENERAL = np.array([[1.21, 0.17, -0.08], [-0.11, 0.93, 0.26], [0.05, -0.19, 1.12]])
F_ISOCHORIC = np.diag([1.6, 0.8, 1.0 / 1.28]) @ rotation([0, 1, 1], 0.3).T @ \
    np.array([[1.0, 0.4, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ rotation([0, 1, 1], 0.3)


def test_patch_test_large_strain(cube_kernels, cube_lattice):
    """u = (F - I) X on the distorted lattice: every cell has the closed-form stress (elastic
    branch plus the instantaneous Maxwell response b_d, b_v of a first step, zero history) and
    the interior nodes carry no force. One material in both layers, so no interface force."""
    k = cube_kernels
    k.reset_state()
    G, K = 900.0, 8700.0
    bd, bv = 640.0, 5100.0
    set_params(k, G_inf=G, K_inf=K, a_d=1.0, b_d=bd, a_v=1.0, b_v=bv)
    X = cube_lattice.points
    Fs = [F_GENERAL, F_ISOCHORIC]
    assert all(np.linalg.det(F) > 0 for F in Fs)
    sig, f = evaluate(k, np.stack([homogeneous(X, F) for F in Fs]))
    inner = interior_nodes()
    assert inner.sum() == (CUBE_CELLS - 1) ** 3
    for b, F in enumerate(Fs):
        ref = voigt(hencky_cauchy(F, G + 0.5 * bd, K + bv))
        scale = np.abs(ref).max()
        assert np.abs(sig[b] - ref[None]).max() <= 1e-10 * scale
        assert np.abs(f[b][inner]).max() <= 1e-10 * np.abs(f[b]).max()
        assert np.abs(f[b].sum(axis=0)).max() <= 1e-10 * np.abs(f[b]).max()   # equilibrium


def test_patch_test_small_strain(cube_kernels_small, cube_lattice):
    """Small-strain kernels: sigma = 2G dev eps + K tr eps I exactly, interior forces vanish."""
    k = cube_kernels_small
    k.reset_state()
    G, K = 900.0, 8700.0
    set_params(k, G_inf=G, K_inf=K, a_d=1.0, b_d=0.0, a_v=1.0, b_v=0.0)
    X = cube_lattice.points
    D = np.array([[3.0, 1.0, -2.0], [0.5, -1.0, 4.0], [1.5, 2.0, 1.0]]) * 1e-4
    Fs = [np.eye(3) + D, np.eye(3) - D.T]
    sig, f = evaluate(k, np.stack([homogeneous(X, F) for F in Fs]))
    for b, F in enumerate(Fs):
        eps = 0.5 * (F + F.T) - np.eye(3)
        tr = np.trace(eps)
        ref = voigt(2.0 * G * (eps - tr / 3.0 * np.eye(3)) + K * tr * np.eye(3))
        assert np.abs(sig[b] - ref[None]).max() <= 1e-10 * np.abs(ref).max()
        assert np.abs(f[b][interior_nodes()]).max() <= 1e-10 * np.abs(f[b]).max()


# ------------------------------------------------------------------------------ objectivity

@pytest.mark.parametrize("R", [rotation([0, 0, 1], np.pi / 2), rotation([1, -2, 0.7], 2.2)],
                         ids=["90deg_about_z", "arbitrary_axis"])
def test_rotation_after_stretch_rotates_stress(cube_kernels, cube_lattice, R):
    """Member 1 = R F, member 0 = F: sigma_1 = R sigma_0 R^T in every cell, f_1 = R f_0 at
    every node (two layers with their own moduli, a Maxwell first-step response included)."""
    k = cube_kernels
    k.reset_state()
    set_step(k, 0.05, tau_v=TAU_V[[0, 0]])            # both members: the same material
    X = cube_lattice.points
    sig, f = evaluate(k, np.stack([homogeneous(X, F_GENERAL), homogeneous(X, R @ F_GENERAL)]))
    S = lambda s: np.array([[s[0], s[5], s[4]], [s[5], s[1], s[3]], [s[4], s[3], s[2]]])
    scale = np.abs(sig[0]).max()
    assert scale > 0
    for c in range(cube_lattice.n_cells):
        assert np.abs(sig[1, c] - voigt(R @ S(sig[0, c]) @ R.T)).max() <= 1e-10 * scale
    assert np.abs(f[1] - f[0] @ R.T).max() <= 1e-10 * np.abs(f[0]).max()
    # the stress itself is the closed form of each cell's layer
    lay = cube_lattice.cell_layer_id
    a_d, b_d, a_v, b_v = zener_coefficients(0.05, G1, K1, TAU_D, TAU_V[0])
    for l in range(L):
        ref = voigt(hencky_cauchy(F_GENERAL, G_INF[l] + 0.5 * b_d[l], K_INF[l] + b_v[l]))
        assert np.abs(sig[0][lay == l] - ref).max() <= 1e-10 * np.abs(ref).max()


def test_rigid_rotation_gives_no_stress(cube_kernels, cube_lattice):
    """A rigid rotation of 90 degrees (about z, and about an arbitrary axis by 150 degrees)
    gives |sigma| < 1e-10 G and no nodal force."""
    k = cube_kernels
    k.reset_state()
    set_step(k, 0.05)
    X = cube_lattice.points
    Rs = [rotation([0, 0, 1], np.pi / 2), rotation([0.3, -1.0, 2.0], 5 * np.pi / 6)]
    sig, f = evaluate(k, np.stack([homogeneous(X, R) for R in Rs]))
    G = G_INF.min()
    assert np.abs(sig).max() < 1e-10 * G
    assert np.abs(f).max() < 1e-10 * G * CUBE_M ** 2


# ------------------------------------------------------------------------------ relaxation

def confined_strain_history(k, lattice, eps0, dts, kinematics):
    """Drive the kernels through a confined strain u = eps0 z e_z applied in the first step
    and held; return the times and the cell stresses (n_steps, B, n_cells, 6).

    Each step n -> n+1 of size dt: set the exponential-integrator coefficients for dt and the
    displacement, read the stress of the step with cauchy() (the trial state at the step's
    displacement, which is what the step solves for and what the simulator records), then
    commit() the step."""
    k.reset_state()
    X = lattice.points
    u = np.zeros((B, lattice.n_nodes, 3))
    u[:, :, 2] = eps0 * X[:, 2]
    t, times, out = 0.0, [], []
    for dt in dts:
        t += dt
        set_step(k, dt)
        k.u.from_numpy(u)
        k.cauchy()
        out.append(k.sig.to_numpy())
        k.commit()
        times.append(t)
    return np.array(times), np.array(out)


def strain_step_stress(t, h, l, b):
    """(sigma_xx, sigma_yy, sigma_zz) of layer l, member b, under the step h H(t)."""
    return np.array(zener.uniaxial_strain_step_stress(
        t, h, G_INF[l], K_INF[l], G1[l], K1[l], TAU_D[l], TAU_V[b, l]))


def ramp_hold_stress(t, h, l, b, t_ramp):
    """Strain ramped linearly from 0 to h over [0, t_ramp], then held: by superposition the
    mean of the step response over the ramp, (1/t_ramp) int_0^t_ramp S(t - s) ds (t >= t_ramp),
    by 16-point Gauss-Legendre (exact to round-off here: S is a sum of exponentials and
    t_ramp <= tau / 3)."""
    x, w = np.polynomial.legendre.leggauss(16)
    s = 0.5 * t_ramp * (1.0 + x)
    return np.array([strain_step_stress(ti - s, h, l, b) @ w / 2.0 for ti in np.atleast_1d(t)]).T


@pytest.mark.parametrize("first", ["step", "ramp"])
@pytest.mark.parametrize("kinematics", ["large", "small"])
def test_confined_strain_relaxation_is_exact(cube_kernels, cube_kernels_small, cube_lattice,
                                             kinematics, first):
    """One-element (homogeneous) Zener relaxation: sigma_zz(t) = (K(t) + 4/3 G(t)) eps0 and
    sigma_xx = sigma_yy = (K(t) - 2/3 G(t)) eps0 (zener.uniaxial_strain_step_stress), to 1e-10.

    The exponential integrator takes the strain as linear in time within a step, so a strain
    applied in a first step of size dt is a ramp over [0, dt]:
    - "step": the first step has dt = 0 (a = 1, b = the Maxwell modulus: an exact jump), then
      the strain is held over steps of varied sizes: the closed form of the step, at every t;
    - "ramp": the first step has dt = 0.05 s: compared with the closed form of the ramp then
      hold (the step response averaged over the ramp), at every t >= dt.
    Hold steps of varied sizes: the integrator is exact for any step sequence. Two layers with
    their own parameters; member 0 has tau_v = tau_d, member 1 its own tau_v (and tau_v = inf,
    no volumetric relaxation, in layer B).
    Large kinematics: eps0 = 1e-2 with the exact Hencky reading h = ln(1 + eps0), sigma = T / J
    (F = diag(1, 1, 1 + eps0), R = I); small kinematics: eps0 = 1e-4, h = eps0 (linear, so the
    size only matters for round-off: the small-strain kernel forms grad u as F - I, which
    costs a relative 1e-16 / eps0: 1.5e-10 at eps0 = 1e-6)."""
    k = cube_kernels if kinematics == "large" else cube_kernels_small
    eps0 = 1e-2 if kinematics == "large" else 1e-4
    h, J = (np.log1p(eps0), 1.0 + eps0) if kinematics == "large" else (eps0, 1.0)
    t_first = 0.0 if first == "step" else 0.05
    dts = np.concatenate([[t_first], np.geomspace(0.01, 0.25, 20)])
    t, sig = confined_strain_history(k, cube_lattice, eps0, dts, kinematics)
    lay = cube_lattice.cell_layer_id
    for b in range(B):
        for l in range(L):
            ref = (strain_step_stress(t, h, l, b) if first == "step"
                   else ramp_hold_stress(t, h, l, b, t_first)) / J     # (3, n_steps)
            got = sig[:, b][:, lay == l]                                  # (n_steps, cells, 6)
            scale = np.abs(ref[2]).min()
            assert np.abs(got[..., :3] - ref.T[:, None, :]).max() <= 1e-10 * scale
            assert np.abs(got[..., 3:]).max() <= 1e-10 * scale
            # it did relax: the Maxwell part is a visible fraction of the first stress
            assert ref[2, -1] < 0.99 * ref[2, 0]


def test_committed_state_reproduces_the_recorded_stress(cube_kernels, cube_lattice):
    """The stress recorded for a step (cauchy() before commit) is the stress of the committed
    state: after commit(), a zero-length step (a = 1, b = 2 G1, K1) at the same displacement
    gives it back, so the history holds exactly what was recorded."""
    k = cube_kernels
    t, sig = confined_strain_history(k, cube_lattice, 1e-2, [0.0, 0.1], "large")
    G1_ = np.broadcast_to(np.asarray(G1, dtype=float), (B, len(G1)))
    K1_ = np.broadcast_to(np.asarray(K1, dtype=float), (B, len(K1)))
    k.set_layer_params("a_d", np.ones_like(G1_))
    k.set_layer_params("b_d", 2.0 * G1_)
    k.set_layer_params("a_v", np.ones_like(K1_))
    k.set_layer_params("b_v", K1_)
    k.cauchy()
    after = k.sig.to_numpy()
    assert np.abs(after - sig[-1]).max() <= 1e-10 * np.abs(sig[-1]).max()

# ------------------------------------------------------------------------------ creep

def top_traction_loads(lattice, s0):
    """Consistent nodal forces of the uniform traction s0 e_z on the flat top face: s0 int N_a dA
    over each (planar, distorted) quad, 2 x 2 Gauss points (exact for bilinear quads)."""
    X = lattice.points
    f = np.zeros((lattice.n_nodes, 3))
    x, w = np.polynomial.legendre.leggauss(2)
    for q in lattice.top_faces:
        P = X[q][:, :2]
        for xi, wi in zip(x, w):
            for eta, wj in zip(x, w):
                N = 0.25 * np.array([(1 - xi) * (1 - eta), (1 + xi) * (1 - eta),
                                     (1 + xi) * (1 + eta), (1 - xi) * (1 + eta)])
                dxi = 0.25 * np.array([-(1 - eta), 1 - eta, 1 + eta, -(1 + eta)])
                deta = 0.25 * np.array([-(1 - xi), -(1 + xi), 1 + xi, 1 - xi])
                f[q, 2] += s0 * N * np.linalg.det(np.array([dxi @ P, deta @ P])) * wi * wj
    return f


CREEP_TAU_V = np.array([[0.15, 0.15], [0.4, 0.4]])      # member 0: tau_v = tau_d; member 1 not


def creep_history(k, lattice, s0, dt, t_end):
    """Uniaxial stress step sigma_zz = s0 at t = 0 held to t_end on the small-strain kernels:
    bottom u_z = 0, symmetry planes x = 0 (u_x = 0) and y = 0 (u_y = 0), the outer faces free,
    the traction as nodal forces on the top. Each step is solved by Newton with the assembled
    tangent of the step (stiffness.assemble with the step's effective moduli, exact for the
    linear small-strain problem) until the residual is at round-off. The load is applied in a
    first step of dt = 0 (the exact instantaneous response), then steps of dt.
    Returns t, eps_zz(t), eps_xx(t) (B, n) from the top and outer-face displacements, and the
    largest spread of u_z / z over the top nodes (homogeneity)."""
    X = lattice.points
    side = X[:, 0].max()
    fixed = np.zeros((lattice.n_nodes, 3), dtype=bool)
    fixed[np.isclose(X[:, 0], 0.0, atol=1e-15), 0] = True
    fixed[np.isclose(X[:, 1], 0.0, atol=1e-15), 1] = True
    fixed[np.isclose(X[:, 2], 0.0, atol=1e-15), 2] = True
    free = ~fixed
    top = np.isclose(X[:, 2], side, rtol=1e-12)
    outer = np.isclose(X[:, 0], side, rtol=1e-12)
    fext = top_traction_loads(lattice, s0)
    assert fext[:, 2].sum() == pytest.approx(s0 * side ** 2, rel=1e-12)
    G = np.full((B, L), G_INF[0])
    K = np.full((B, L), K_INF[0])
    factors = {}

    def step_setup(dt):
        a_d, b_d, a_v, b_v = zener_coefficients(dt, G1[0], K1[0], np.full((B, L), TAU_D[0]),
                                                CREEP_TAU_V)
        set_params(k, G_inf=G, K_inf=K, a_d=a_d, b_d=b_d, a_v=a_v, b_v=b_v)
        if dt not in factors:
            lus = []
            for b in range(B):
                Ge = np.full(lattice.n_cells, G_INF[0] + 0.5 * b_d[b, 0])
                Ke = np.full(lattice.n_cells, K_INF[0] + b_v[b, 0])
                A, _ = stiffness.assemble(lattice, Ge, Ke)
                lus.append(spla.splu(stiffness.apply_dirichlet(A, fixed).tocsc()))
            factors[dt] = lus
        return factors[dt]

    k.reset_state()
    u = np.zeros((B, lattice.n_nodes, 3))
    n = int(round(t_end / dt))
    t, times, ezz, exx, spread = 0.0, [], [], [], 0.0
    for h in [0.0] + [dt] * n:
        t += h
        lus = step_setup(h)
        for _ in range(4):
            k.u.from_numpy(u)
            k.internal_force()
            r = (fext[None] - k.f.to_numpy()) * free
            if np.abs(r).max() <= 1e-12 * np.abs(fext).max():
                break
            for b in range(B):
                u[b] += lus[b].solve(r[b].ravel()).reshape(-1, 3)
        else:
            raise AssertionError(f"Newton did not converge at t = {t}")
        k.commit()
        e = u[:, top, 2] / X[top, 2]
        spread = max(spread, float(np.ptp(e, axis=1).max() / np.abs(e).max()))
        times.append(t)
        ezz.append(e.mean(axis=1))
        exx.append((u[:, outer, 0] / X[outer, 0]).mean(axis=1))
    return np.array(times), np.array(ezz).T, np.array(exx).T, spread


def test_uniaxial_creep_converges_at_second_order(cube_kernels_small, cube_lattice):
    """eps_zz(t) under a stress step against zener.uniaxial_stress_creep: the error (max over
    the steps, relative to max |eps_zz|) falls at second order in dt (the exponential
    integrator takes the strain as linear within a step, exact for linear histories, so its
    error is that of the piecewise-linear strain: O(dt^2)), fitted over 3 step sizes in
    1.7 .. 2.3, and is below 1e-6 at the finest step. Member 0 has tau_v = tau_d, member 1
    tau_v != tau_d (the bulk part creeps with its own retardation time)."""
    s0 = -120.0                                          # compressive, Pa
    t_end = 0.84                                         # about 2.3 shear retardation times
    dts = np.array([0.006, 0.003, 0.0015])
    errors = np.zeros((B, len(dts)))
    for i, dt in enumerate(dts):
        t, ezz, exx, spread = creep_history(cube_kernels_small, cube_lattice, s0, dt, t_end)
        assert spread < 1e-9                             # the distorted lattice stays homogeneous
        for b in range(B):
            ref_zz, ref_xx = zener.uniaxial_stress_creep(t, s0, G_INF[0], K_INF[0], G1[0],
                                                         K1[0], TAU_D[0], CREEP_TAU_V[b, 0])
            # t = 0: the exact instantaneous (glassy) response
            assert ezz[b, 0] == pytest.approx(ref_zz[0], rel=1e-10)
            errors[b, i] = np.abs(ezz[b] - ref_zz).max() / np.abs(ref_zz).max()
            assert np.abs(exx[b] - ref_xx).max() <= 10 * errors[b, i] * np.abs(ref_zz).max()
            assert abs(ezz[b, -1]) > 1.5 * abs(ezz[b, 0])       # it did creep
    for b in range(B):
        order = np.polyfit(np.log(dts), np.log(errors[b]), 1)[0]
        assert 1.7 <= order <= 2.3, (b, order, errors[b])
        assert errors[b, -1] < 1e-6, (b, errors[b])


def test_spectral_hencky_matches_eigh_at_coincident_eigenvalues(taichi_runtime):
    """H = 1/2 ln(I + 2E) and U^-1 of the kernels' closed-form routine against numpy's eigh of
    E, from 1e-12 to 1 strains, with distinct, double, triple, 1e-9-split and 1e-6-split
    eigenvalues in random orientations, the zero strain and a near-inverted one."""
    from taichi_skin.solver.kernels import hencky_strain
    rng = np.random.default_rng(1)
    cases = [np.zeros((3, 3)), np.diag([0.1, 0.1, 0.1]), np.diag([0.1, 0.2, 0.1]),
             np.diag([-0.4999, 0.3, 0.2])]
    for scale in (1e-12, 1e-8, 1e-5, 1e-3, 0.05, 0.3, 1.0):
        for gaps in ((1, 0.5, -0.4), (1, 1, -0.3), (1, 1 + 1e-9, 0.2), (1, 1, 1),
                     (0.3, 0.3 + 1e-6, 0.3 - 1e-6), (1, 1e-7, 0)):
            Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
            cases.append(Q @ np.diag(gaps) @ Q.T * scale)
        for _ in range(10):
            A = rng.standard_normal((3, 3)) * min(scale, 0.15)
            cases.append(0.5 * (A + A.T))
    E = np.array(cases)
    w, V = np.linalg.eigh(E)
    assert w.min() > -0.5
    H_ref = np.einsum("nij,nj,nkj->nik", V, 0.5 * np.log1p(2 * w), V)
    U_ref = np.einsum("nij,nj,nkj->nik", V, 1 / np.sqrt(1 + 2 * w), V)
    H, Uinv = hencky_strain(E)
    size = lambda M: np.maximum(np.abs(M).max(axis=(1, 2)), 1e-300)
    assert np.all(np.abs(H - H_ref).max(axis=(1, 2)) <= 1e-12 * size(H_ref) + 1e-300)
    assert np.all(np.abs(Uinv - U_ref).max(axis=(1, 2)) <= 1e-12 * size(U_ref))


def test_force_of_some_members_is_their_rows_of_the_full_force(taichi_runtime):
    """set_active: the force kernel computes the active members only (their rows equal the
    all-active force), and leaves the others' rows as they were."""
    from pathlib import Path

    import taichi_skin
    from taichi_skin.simulate import Simulation
    scene = taichi_skin.load_scene(Path(__file__).resolve().parents[1] / "scenes" /
                                   "young_in_vivo.toml", {"lattice.preset": "axi_tiny"})
    sim = Simulation(scene, [{}, {"layers.HY.E_inf_MPa": 0.004}, {}], quiet=True)
    x = sim.lattice.points                              # a smooth dent under the jet axis
    dent = -2e-5 * np.exp(-(x[:, 0] / 2e-3) ** 2) * x[:, 2] / x[:, 2].max()
    u = np.zeros((3, sim.lattice.n_nodes, 3))
    u[:, :, 2] = dent
    u = np.ascontiguousarray(u * sim.free)
    full = np.zeros_like(u)
    sim.k.set_active(np.ones(3, bool))
    sim.k.internal_force_nd(u, full)
    some = np.full_like(u, 7.0)
    sim.k.set_active(np.array([False, True, False]))
    sim.k.internal_force_nd(u, some)
    sim.k.set_active(np.ones(3, bool))
    np.testing.assert_array_equal(some[1], full[1])
    assert np.all(some[[0, 2]] == 7.0)
    assert np.max(np.abs(full[1] - full[0])) > 0      # the members differ

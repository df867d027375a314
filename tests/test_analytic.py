"""Analytic references: Zener closed forms and layered elastic deflections (docs/analytic.md).

Every check is against an independent value (a limit, a second method, a known identity),
except the two regression numbers of the paper's sets, which are marked as such.
"""
import numpy as np
import pytest

from taichi_skin import analytic as an
from taichi_skin import zener as zn

P0, A = 7277.0, 1e-3          # paper's peak pressure (Pa) and Gaussian width a (m)
E, NU = 2e3, 0.45             # hypodermis-like layer


def rel(x, y):
    return np.max(np.abs(np.asarray(x) - y) / np.max(np.abs(y)))


# ------------------------------------------------------------------ elastic: half-space

@pytest.mark.parametrize("r_over_a", [0.0, 0.3, 1.0, 2.5, 6.0])
def test_halfspace_closed_form_equals_boussinesq_integral(r_over_a):
    r = r_over_a * A
    w = an.halfspace_deflection(r, P0, A, E, NU)
    assert w == pytest.approx(an.boussinesq_deflection_numeric(r, P0, A, E, NU), rel=1e-6)


def test_halfspace_centre_and_hankel_form():
    w0 = np.sqrt(np.pi) * (1 - NU**2) * P0 * A / E
    assert an.halfspace_deflection(0.0, P0, A, E, NU) == pytest.approx(w0, rel=1e-14)
    r = np.linspace(0.0, 15e-3, 31)
    w_hankel = an.surface_deflection(r, P0, A, [(1.0, E, NU)], base="halfspace")
    assert rel(w_hankel, an.halfspace_deflection(r, P0, A, E, NU)) < 1e-10


def test_basis_is_the_navier_propagator():
    """B(kz) B(0)^-1 = expm(A kz), A the first-order Navier system for [kU, kW, T, S]."""
    from scipy.linalg import expm
    nu = 0.45
    mu, lam = E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))
    c = lam + 2 * mu
    A_ = np.array([[0, 1, 1 / mu, 0], [-lam / c, 0, 0, 1 / c],
                   [4 * mu * (lam + mu) / c, 0, 0, lam / c], [0, 0, -1, 0]])
    B0inv = np.linalg.inv(an._basis(0.0, mu, nu))
    for z in (0.1, 1.0, 5.0):
        P = expm(A_ * z)
        assert np.allclose(an._basis(z, mu, nu) @ B0inv, P, rtol=1e-12, atol=1e-12 * np.abs(P).max())
        Pt = an._basis(z, mu, nu, scaled=True) @ B0inv
        assert np.allclose(Pt, np.exp(-z) * P, rtol=1e-12, atol=1e-12 * np.exp(-z) * np.abs(P).max())


# ------------------------------------------------------------ elastic: bonded layer

def test_bonded_layer_factor_limits():
    for nu in (0.0, 0.3, 0.45, 0.49):
        assert an.bonded_layer_factor(40.0, nu) == pytest.approx(1.0, abs=1e-12)
        assert np.isfinite(an.bonded_layer_factor(1e4, nu))
        x = 1e-6
        thin = (1 - 2 * nu) * x / (2 * (1 - nu) ** 2)
        assert an.bonded_layer_factor(x, nu) == pytest.approx(thin, rel=1e-5)


def test_recursion_reproduces_closed_layer_factor():
    h = 10e-3
    x = np.geomspace(1e-4, 1e3, 200)
    F = an.surface_compliance(x / h, [(h, E, NU)])
    assert rel(F, 2 * (1 - NU**2) / E * an.bonded_layer_factor(x, NU)) < 1e-9


def test_thick_layer_tends_to_halfspace_like_a_over_h():
    hs = an.halfspace_deflection(0.0, P0, A, E, NU)
    deficit = [1 - an.layer_deflection(0.0, P0, A, h * A, E, NU) / hs for h in (100, 1000)]
    assert 0 < deficit[1] < 1e-3
    assert deficit[0] / deficit[1] == pytest.approx(10.0, rel=1e-3)     # O(a/h)
    assert an.central_deflection(P0, A, [(1000 * A, E, NU)]) == pytest.approx(
        an.layer_deflection(0.0, P0, A, 1000 * A, E, NU), rel=1e-8)


def test_thin_layer_is_confined_compression_with_second_order_error():
    r = np.array([0.0, 0.5, 1.0, 2.0]) * A
    err = []
    for h in (1e-3 * A, 1e-4 * A):
        w = an.surface_deflection(r, P0, A, [(h, E, NU)])
        err.append(rel(w, an.thin_layer_deflection(r, P0, A, h, E, NU)))
    assert err[0] < 1e-4
    assert err[0] / err[1] == pytest.approx(100.0, rel=0.01)          # O((h/a)^2)


# --------------------------------------------------------------- elastic: multilayer

def test_identical_layers_equal_one_layer():
    r = np.linspace(0.0, 10e-3, 11)
    for h in (0.3e-3, 11.11e-3):
        one = an.surface_deflection(r, P0, A, [(h, E, NU)])
        split = an.surface_deflection(r, P0, A, [(h / 4, E, NU)] * 4)
        assert rel(split, one) < 1e-8
        assert rel(one, an.layer_deflection(r, P0, A, h, E, NU)) < 1e-8


def test_skin_stack_is_stable_from_10um_to_10mm():
    """14 MPa over 2 kPa, 10 um over 10 mm: finite, positive, right limits, and splitting
    every layer into sublayers changes nothing."""
    layers = an.skin_layers(an.YOUNG_E_MPA)
    k = np.geomspace(1e-2, 1e7, 400)
    F = an.surface_compliance(k, layers)
    assert np.all(np.isfinite(F)) and np.all(F > 0)
    # short waves feel only the SC half-space, long waves the confined stack
    assert F[-1] == pytest.approx(2 * (1 - 0.45**2) / 14e6, rel=1e-6)
    confined = sum(h * (1 + nu) * (1 - 2 * nu) / (E_ * (1 - nu)) for h, E_, nu in layers)
    assert F[0] / k[0] == pytest.approx(confined, rel=1e-3)
    split = [(h / n, E_, nu) for (h, E_, nu), n in zip(layers, (2, 3, 4, 6)) for _ in range(n)]
    assert rel(an.surface_compliance(k, split), F) < 1e-8


def test_k_quadrature_is_converged():
    from scipy import integrate
    layers = an.skin_layers(an.ELDERLY_E_MPA)
    ref = integrate.quad(lambda k: an.gaussian_hankel(k, P0, A) * an.surface_compliance(k, layers)[0],
                         0.0, 14.0 / A, points=[1 / 11.11e-3, 1e3, 1e4], limit=500,
                         epsabs=0.0, epsrel=1e-12)[0]
    assert an.central_deflection(P0, A, layers) == pytest.approx(ref, rel=1e-9)


def test_paper_sets_small_strain_regression():
    """Regression values (this module, small strain, laterally infinite, rigid base). The
    large-strain felupe reference of docs/physics.md (1.046 / 1.477 mm) is of the same order."""
    young = an.central_deflection(P0, A, an.skin_layers(an.YOUNG_E_MPA))
    elderly = an.central_deflection(P0, A, an.skin_layers(an.ELDERLY_E_MPA))
    assert young == pytest.approx(1.21672e-3, rel=1e-5)
    assert elderly == pytest.approx(1.92474e-3, rel=1e-5)


# ---------------------------------------------------------------------- Zener: 1-D

E_INF, E1, TAU = 1.841e3, 2.9e3, 0.15      # young set, Pa and s


def test_creep_function_limits():
    E0 = E_INF + E1
    tau_ret = TAU * E0 / E_INF
    assert zn.creep_function(0.0, E_INF, E1, TAU) == pytest.approx(1 / E0, rel=1e-14)
    assert zn.creep_function(1e3 * tau_ret, E_INF, E1, TAU) == pytest.approx(1 / E_INF, rel=1e-14)
    J_ret = 1 / E_INF - (1 / E_INF - 1 / E0) / np.e
    assert zn.creep_function(tau_ret, E_INF, E1, TAU) == pytest.approx(J_ret, rel=1e-14)
    assert zn.creep_function(5.0, E_INF, 0.0, TAU) == pytest.approx(1 / E_INF)     # elastic
    assert zn.creep_function(5.0, E_INF, E1, np.inf) == pytest.approx(1 / E0)      # no flow


def test_creep_function_inverts_relaxation_modulus():
    """int_0^t E(t - s) dJ(s) = 1: the Laplace-domain creep function is the true inverse."""
    t = np.linspace(0.0, 3.0, 3001)
    J = zn.creep_function(t, E_INF, E1, TAU)
    back = zn.convolve_creep(t, J, lambda s: zn.relaxation_modulus(s, E_INF, E1, TAU))
    assert np.max(np.abs(back - 1.0)) < 1e-6


# ---------------------------------------------------------------------- Zener: 3-D

def moduli(E_inf, E1, nu):
    return (E_inf / (2 * (1 + nu)), E_inf / (3 * (1 - 2 * nu)),
            E1 / (2 * (1 + nu)), E1 / (3 * (1 - 2 * nu)))


def young_poisson(G, K):
    return 9 * K * G / (3 * K + G), (3 * K - 2 * G) / (2 * (3 * K + G))


@pytest.mark.parametrize("tau_v", [TAU, 4 * TAU, np.inf])
def test_uniaxial_creep_limits_are_elastic(tau_v):
    G_inf, K_inf, G1, K1 = moduli(E_INF, E1, 0.45)
    s0 = 100.0
    args = (G_inf, K_inf, G1, K1, TAU, tau_v)
    ezz, exx = zn.uniaxial_stress_creep(np.array([0.0, 1e5]), s0, *args)
    E0, nu0 = young_poisson(G_inf + G1, K_inf + K1)
    K_long = K_inf + (K1 if np.isinf(tau_v) else 0.0)
    E_long, nu_long = young_poisson(G_inf, K_long)
    assert ezz[0] == pytest.approx(s0 / E0, rel=1e-13)
    assert exx[0] == pytest.approx(-nu0 * s0 / E0, rel=1e-12)
    assert ezz[1] == pytest.approx(s0 / E_long, rel=1e-13)
    assert exx[1] == pytest.approx(-nu_long * s0 / E_long, rel=1e-12)
    sxx, syy, szz = zn.uniaxial_strain_step_stress(np.array([0.0, 1e5]), 0.01, *args)
    assert szz[0] == pytest.approx((K_inf + K1 + 4 / 3 * (G_inf + G1)) * 0.01, rel=1e-14)
    assert sxx[1] == pytest.approx((K_long - 2 / 3 * G_inf) * 0.01, rel=1e-14)
    assert np.array_equal(sxx, syy)


@pytest.mark.parametrize("tau_v", [4 * TAU, np.inf])
def test_uniaxial_creep_strains_give_back_the_stress(tau_v):
    """Feed the creep strains through the relaxation moduli: sigma_zz = s0, sigma_xx = 0."""
    G_inf, K_inf, G1, K1 = moduli(E_INF, E1, 0.45)
    args = (G_inf, K_inf, G1, K1, TAU, tau_v)
    t = np.linspace(0.0, 3.0, 3001)
    s0 = 100.0
    ezz, exx = zn.uniaxial_stress_creep(t, s0, *args)
    tr, dzz, dxx = ezz + 2 * exx, 2 / 3 * (ezz - exx), -1 / 3 * (ezz - exx)
    twoG = lambda s: 2 * zn.relaxation_moduli(s, *args)[0]
    K = lambda s: zn.relaxation_moduli(s, *args)[1]
    szz = zn.convolve_creep(t, dzz, twoG) + zn.convolve_creep(t, tr, K)
    sxx = zn.convolve_creep(t, dxx, twoG) + zn.convolve_creep(t, tr, K)
    assert np.max(np.abs(szz - s0)) < 1e-6 * s0
    assert np.max(np.abs(sxx)) < 1e-6 * s0


def test_correspondence_is_exact_for_proportional_moduli():
    """G1/G_inf = K1/K_inf = ratio, tau_v = tau_d: the 3-D creep is the elastic (long-term)
    response times the normalized creep function."""
    ratio = E1 / E_INF
    G_inf, K_inf, G1, K1 = moduli(E_INF, E1, 0.45)
    t = np.linspace(0.0, 3.0, 301)
    ezz, exx = zn.uniaxial_stress_creep(t, 100.0, G_inf, K_inf, G1, K1, TAU, TAU)
    u = zn.creep_response(t, np.ones_like(t), 100.0 / E_INF, ratio, TAU)
    assert rel(u, ezz) < 1e-13
    assert rel(exx, -0.45 * ezz) < 1e-13


# ------------------------------------------------------------------- convolution

def J_zener(t):
    return zn.creep_function(t, E_INF, E1, TAU)


def J_integral(v1, v2):
    """int_{v1}^{v2} J(v) dv for the Zener creep function."""
    E0 = E_INF + E1
    tr = TAU * E0 / E_INF
    c = 1 / E_INF - 1 / E0
    return (v2 - v1) / E_INF + c * tr * (np.exp(-v2 / tr) - np.exp(-v1 / tr))


def test_convolve_step_equals_creep_function():
    t1 = 0.5                                     # step at t1: repeated grid time
    t = np.concatenate((np.linspace(0, t1, 51), np.linspace(t1, 4.0, 351)))
    L = np.where(np.arange(t.size) >= 51, 1.0, 0.0)
    u = zn.convolve_creep(t, L, J_zener)
    after = np.arange(t.size) >= 51
    assert np.all(u[~after] == 0.0)
    assert rel(u[after], J_zener(t[after] - t1)) < 1e-6


def test_convolve_ramp_hold_release():
    T, t_rel, t_end = 9.1, 10.1, 24.1            # the in vivo protocol's times
    dt = 5e-3
    t_load = np.arange(0.0, t_rel + dt / 2, dt)
    t_back = np.arange(t_rel, t_end + dt / 2, dt)
    t = np.concatenate((t_load, t_back))
    L = np.concatenate((np.minimum(t_load / T, 1.0), np.zeros_like(t_back)))
    u = zn.convolve_creep(t, L, J_zener)
    up = (1 / T) * J_integral(t - np.minimum(t, T), t)       # ramp then hold
    exact = np.where(np.arange(t.size) >= t_load.size, up - J_zener(t - t_rel), up)
    assert rel(u, exact) < 1e-6
    # callable load gives the same on a grid without the jump
    u_fn = zn.convolve_creep(t_load, lambda s: np.minimum(s / T, 1.0), J_zener)
    assert rel(u_fn, up[: t_load.size]) < 1e-6


def test_convolve_is_second_order_on_a_quadratic_ramp():
    """L = (t/T)^2 (a linear flux ramp): error ratio 4 when the step is halved."""
    T = 1.0
    E0 = E_INF + E1
    tr = TAU * E0 / E_INF
    A_, B_ = 1 / E_INF, 1 / E_INF - 1 / E0                 # J = A_ - B_ exp(-v / tr)

    def exact(t):
        return 2 / T**2 * (A_ * t**2 / 2 - B_ * (tr * t - tr**2 * (1 - np.exp(-t / tr))))

    err = []
    for n in (51, 101, 201):
        t = np.linspace(0.0, T, n)
        err.append(rel(zn.convolve_creep(t, (t / T) ** 2, J_zener), exact(t)))
    assert err[-1] < 1e-5
    assert err[0] / err[1] == pytest.approx(4.0, rel=0.05)
    assert err[1] / err[2] == pytest.approx(4.0, rel=0.05)

"""Closed forms of the small-strain isotropic Zener solid (docs/physics.md section 5).

One elastic branch (G_inf, K_inf) in parallel with one Maxwell branch (G1, K1) whose deviatoric
and volumetric parts relax with their own times tau_d and tau_v (tau_v = inf: no volumetric
relaxation, the Maxwell bulk stiffness K1 stays; tau_v = tau_d: nu constant in time).

These are the exact single-point solutions the lattice's exponential integrator is tested
against, plus the one-dimensional creep function and the correspondence principle used to turn
an elastic layered solution into a creep history. Pure numpy, SI units, no state.

Symbols: G(t), K(t) relaxation moduli; J_G(t), J_K(t) creep compliances with
e_dev(t) = (1/2) int J_G(t - s) ds_dev(s) and tr eps(t) = int J_K(t - s) dp(s).
"""
from __future__ import annotations

import numpy as np


def step_factors(dt, tau):
    """The exponential integrator's factors of one step dt for relaxation times tau (any
    shape; inf = no relaxation): a = exp(-dt/tau), the decay of the overstress over the step,
    and g = (1 - a) / (dt/tau), the share of the step's strain increment the Maxwell branch
    carries at its end (1 for dt/tau -> 0) (docs/physics.md section 5).

    Parameters
    ----------
    dt : float
        Step size (s).
    tau : float or array_like
        Relaxation times (s), inf where there is no relaxation.

    Returns
    -------
    a : numpy.ndarray
        exp(-dt / tau), the shape of `tau`.
    g : numpy.ndarray
        (1 - a) / (dt / tau), the shape of `tau`.
    """
    tau = np.asarray(tau, dtype=float)
    x = np.where(np.isfinite(tau), dt / np.where(np.isfinite(tau), tau, 1.0), 0.0)
    return np.exp(-x), np.where(x > 1e-12, -np.expm1(-x) / np.maximum(x, 1e-300), 1.0)


def _decay(t, tau):
    """exp(-t / tau) for t >= 0, with tau = inf giving 1 and tau = 0 giving 0 (t > 0)."""
    t = np.asarray(t, dtype=float)
    if np.isinf(tau):
        return np.ones_like(t)
    if tau <= 0.0:
        return np.where(t > 0.0, 0.0, 1.0)
    return np.exp(-t / tau)


def retardation_time(M_inf, M1, tau):
    """Creep (retardation) time of a Zener modulus M(t) = M_inf + M1 exp(-t/tau):

    tau_ret = tau * M_0 / M_inf, with M_0 = M_inf + M1 (instantaneous modulus).

    Parameters
    ----------
    M_inf : float
        Long-term modulus (Pa).
    M1 : float
        Maxwell-branch modulus (Pa).
    tau : float
        Relaxation time (s).

    Returns
    -------
    float
        tau_ret (s).
    """
    return tau * (M_inf + M1) / M_inf


def relaxation_modulus(t, M_inf, M1, tau):
    """One Zener relaxation modulus M(t) = M_inf + M1 exp(-t / tau), t >= 0.

    Parameters
    ----------
    t : float or array_like
        Times (s), >= 0.
    M_inf : float
        Long-term modulus (Pa).
    M1 : float
        Maxwell-branch modulus (Pa).
    tau : float
        Relaxation time (s); inf: no relaxation, 0: relaxed at once.

    Returns
    -------
    numpy.ndarray
        M(t) (Pa), the shape of `t`.
    """
    return M_inf + M1 * _decay(t, tau)


def creep_compliance(t, M_inf, M1, tau):
    """Creep compliance of M(t) = M_inf + M1 exp(-t/tau), the inverse in the Stieltjes sense
    (int_0^t M(t - s) dJ(s) = 1):

    J(t) = 1/M_inf - (1/M_inf - 1/M_0) exp(-t / tau_ret),  M_0 = M_inf + M1,
    tau_ret = tau M_0 / M_inf.

    Laplace: s M(s) = (M_0 s + M_inf/tau) / (s + 1/tau) and J(s) = 1 / (s^2 M(s)).
    tau = inf (no relaxation): J = 1/M_0 for all t.

    Parameters
    ----------
    t : float or array_like
        Times (s), >= 0.
    M_inf : float
        Long-term modulus (Pa).
    M1 : float
        Maxwell-branch modulus (Pa).
    tau : float
        Relaxation time (s); inf: no relaxation.

    Returns
    -------
    numpy.ndarray
        J(t) (1/Pa), the shape of `t`.
    """
    M0 = M_inf + M1
    if np.isinf(tau):
        return np.full_like(np.asarray(t, dtype=float), 1.0 / M0)
    tau_ret = retardation_time(M_inf, M1, tau)
    return 1.0 / M_inf - (1.0 / M_inf - 1.0 / M0) * _decay(t, tau_ret)


def relaxation_moduli(t, G_inf, K_inf, G1, K1, tau_d, tau_v):
    """Shear and bulk relaxation moduli of the 3-D Zener solid:

    G(t) = G_inf + G1 exp(-t / tau_d),  K(t) = K_inf + K1 exp(-t / tau_v)

    (tau_v = inf: K(t) = K_inf + K1).

    Parameters
    ----------
    t : float or array_like
        Times (s), >= 0.
    G_inf, K_inf : float
        Shear and bulk moduli of the elastic branch (Pa).
    G1, K1 : float
        Shear and bulk moduli of the Maxwell branch (Pa).
    tau_d, tau_v : float
        Deviatoric and volumetric relaxation times (s); inf: no relaxation.

    Returns
    -------
    G, K : numpy.ndarray
        Shear and bulk relaxation moduli (Pa), shaped like `t`.
    """
    return relaxation_modulus(t, G_inf, G1, tau_d), relaxation_modulus(t, K_inf, K1, tau_v)


def uniaxial_strain_step_stress(t, eps0, G_inf, K_inf, G1, K1, tau_d, tau_v):
    """Stress history of one point under a confined strain step eps_zz = eps0 H(t),
    eps_xx = eps_yy = 0 (dev eps_zz = 2 eps0/3, dev eps_xx = -eps0/3, tr eps = eps0):

    sigma_zz = (K(t) + 4/3 G(t)) eps0,  sigma_xx = sigma_yy = (K(t) - 2/3 G(t)) eps0.

    Parameters
    ----------
    t : float or array_like
        Times (s), >= 0.
    eps0 : float
        Strain step (dimensionless).
    G_inf, K_inf : float
        Shear and bulk moduli of the elastic branch (Pa).
    G1, K1 : float
        Shear and bulk moduli of the Maxwell branch (Pa).
    tau_d, tau_v : float
        Deviatoric and volumetric relaxation times (s); inf: no relaxation.

    Returns
    -------
    sigma_xx, sigma_yy, sigma_zz : numpy.ndarray
        Stresses (Pa), shaped like `t`.
    """
    G, K = relaxation_moduli(t, G_inf, K_inf, G1, K1, tau_d, tau_v)
    s_xx = (K - 2.0 / 3.0 * G) * eps0
    return s_xx, s_xx.copy(), (K + 4.0 / 3.0 * G) * eps0


def uniaxial_stress_creep(t, s0, G_inf, K_inf, G1, K1, tau_d, tau_v):
    """Strains of one point under a uniaxial stress step sigma_zz = s0 H(t), other stresses 0.

    The deviatoric stress (s_zz = 2 s0/3, s_xx = -s0/3) and the pressure p = s0/3 are constant
    after the step, so e_ij = s_ij J_G(t) / 2 and tr eps = p J_K(t):

    eps_zz = s0 (J_G(t)/3 + J_K(t)/9),  eps_xx = eps_yy = s0 (-J_G(t)/6 + J_K(t)/9),

    with J_G, J_K the Zener creep compliances of G(t) and K(t) (see creep_compliance).
    Elastic check: J_G = 1/G, J_K = 1/K gives eps_zz = s0/E, eps_xx = -nu s0/E.

    Parameters
    ----------
    t : float or array_like
        Times (s), >= 0.
    s0 : float
        Stress step (Pa).
    G_inf, K_inf : float
        Shear and bulk moduli of the elastic branch (Pa).
    G1, K1 : float
        Shear and bulk moduli of the Maxwell branch (Pa).
    tau_d, tau_v : float
        Deviatoric and volumetric relaxation times (s); inf: no relaxation.

    Returns
    -------
    eps_zz, eps_xx : numpy.ndarray
        Axial and lateral strains (dimensionless), shaped like `t`.
    """
    J_G = creep_compliance(t, G_inf, G1, tau_d)
    J_K = creep_compliance(t, K_inf, K1, tau_v)
    return s0 * (J_G / 3.0 + J_K / 9.0), s0 * (-J_G / 6.0 + J_K / 9.0)


def creep_function(t, E_inf, E1, tau):
    """Creep function of a 1-D Zener bar (spring E_inf parallel to spring E1 + dashpot eta,
    tau = eta / E1): strain per unit stress step,

    J(t) = 1/E_inf - (1/E_inf - 1/E_0) exp(-t / tau_ret),  E_0 = E_inf + E1,
    tau_ret = tau E_0 / E_inf.   J(0) = 1/E_0, J(inf) = 1/E_inf.

    Parameters
    ----------
    t : float or array_like
        Times (s), >= 0.
    E_inf : float
        Long-term Young's modulus (Pa).
    E1 : float
        Modulus of the Maxwell spring (Pa).
    tau : float
        Relaxation time eta / E1 (s).

    Returns
    -------
    numpy.ndarray
        J(t) (1/Pa), the shape of `t`.
    """
    return creep_compliance(t, E_inf, E1, tau)


def normalized_creep_compliance(t, ratio, tau):
    """Creep function of a Zener solid scaled by its long-term modulus, ratio = E1 / E_inf:

    phi(t) = E_inf J(t) = 1 - ratio / (1 + ratio) exp(-t / (tau (1 + ratio))).
    phi(0) = 1 / (1 + ratio), phi(inf) = 1.

    Parameters
    ----------
    t : float or array_like
        Times (s), >= 0.
    ratio : float
        E1 / E_inf (dimensionless).
    tau : float
        Relaxation time (s).

    Returns
    -------
    numpy.ndarray
        phi(t) (dimensionless), the shape of `t`.
    """
    return creep_compliance(t, 1.0, ratio, tau)


def convolve_creep(t, load, J):
    """Hereditary (Stieltjes) integral u(t_n) = int_{0-}^{t_n} J(t_n - s) dL(s) on a grid.

    Midpoint Stieltjes sum, second-order accurate for smooth loads and exact at jumps:
    u_n = J(t_n - t_0) L_0 + sum_{k<n} J(t_n - (t_k + t_{k+1})/2) (L_{k+1} - L_k).
    Cost O(n^2) evaluations of J: about a second for 10^4 points.

    Parameters
    ----------
    t : array_like
        1-D non-decreasing times (s); a repeated time t_k = t_{k+1} carries a jump of the load
        (an instantaneous application or release).
    load : array_like or callable
        The values L(t_k), or a callable L(t). The load is 0 before t_0, so L(t_0) != 0 is a
        jump at t_0.
    J : callable
        Creep function J(t) of an array of time lags (s).

    Returns
    -------
    numpy.ndarray
        u(t_n), the shape of `t` (unit of J times unit of L).
    """
    t = np.asarray(t, dtype=float)
    L = np.asarray(load(t) if callable(load) else load, dtype=float)
    if t.shape != L.shape or t.ndim != 1:
        raise ValueError("t and load must be 1-D arrays of the same length")
    if np.any(np.diff(t) < 0.0):
        raise ValueError("t must be non-decreasing")
    s = np.concatenate(([t[0]], 0.5 * (t[1:] + t[:-1])))   # where each load increment acts
    dL = np.concatenate(([L[0]], np.diff(L)))
    u = np.empty_like(t)
    for n in range(t.size):
        u[n] = np.dot(J(t[n] - s[: n + 1]), dL[: n + 1])
    return u


def creep_response(t, load, elastic_response, ratio, tau):
    """Creep history of a linear structure by the correspondence principle:

    u(t) = u_el * int_{0-}^{t} phi(t - s) dL(s),  phi = normalized_creep_compliance(ratio, tau),

    with u_el the elastic response to the unit load L = 1 computed with the LONG-TERM moduli
    (E_inf of each layer) and L(t) the dimensionless load history (e.g. p0(t) / p0_max).

    Exact only when the relaxation functions of all the material are one shape times a
    constant: E_i(t) = E_inf_i phi_E(t) in every layer i, i.e. the same ratio E1_i / E_inf_i
    and the same tau in every layer, and nu constant in time (tau_v = tau_d and the Maxwell
    branch with the elastic branch's nu, so K1/K_inf = G1/G_inf = ratio); plus small strain,
    a dead load of fixed spatial shape and fixed supports. The paper's reading (per-layer E_i,
    one E1 for all layers) has ratio varying by layer: there it is an approximation only.

    Parameters
    ----------
    t : array_like
        1-D non-decreasing times (s), as in convolve_creep.
    load : array_like or callable
        The dimensionless load history L(t) (e.g. p0(t) / p0_max).
    elastic_response : float or numpy.ndarray
        u_el, the elastic response to L = 1 with the long-term moduli (m, or any quantity
        linear in the load).
    ratio : float
        E1 / E_inf, one for all the material.
    tau : float
        Relaxation time (s).

    Returns
    -------
    numpy.ndarray
        u(t), the shape of `t` times the shape of `elastic_response`.
    """
    return elastic_response * convolve_creep(
        t, load, lambda s: normalized_creep_compliance(s, ratio, tau))

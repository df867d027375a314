"""Small-strain elastic surface deflection under the air-jet's Gaussian pressure.

Load: p(r) = p0 exp(-(r/a)^2) on the top surface (docs/physics.md section 2), acting into the
material. Deflection w(r) > 0 into the material. Three references, all laterally infinite:

(a) an elastic half-space (Boussinesq),
(b) one elastic layer of thickness h bonded to a rigid base (Burmister-type, closed kernel),
(c) N bonded layers on a rigid base (or on a half-space), by a propagator recursion of the
    2x2 surface compliance in the Hankel domain, with exponentially scaled propagators.

Hankel-domain form used throughout (z = depth, k = radial wavenumber):
    u_z(r, z) = int_0^inf W(k, z) J0(k r) k dk,   u_r = int U J1(k r) k dk,
    sigma_zz  = int S J0(k r) k dk,              sigma_rz = int T J1(k r) k dk,
    p(r) = int P(k) J0(k r) k dk,  P(k) = int_0^inf p(r) J0(k r) r dr = p0 a^2/2 exp(-k^2 a^2/4).
The surface compliance F(k) = k W(k, 0) / P(k) (1/Pa) then gives
    w(r) = int_0^inf P(k) F(k) J0(k r) dk,     half-space: F = 2 (1 - nu^2) / E.
Derivation and sources: docs/analytic.md.
"""
from __future__ import annotations

import numpy as np
from scipy import integrate, special

# ----------------------------------------------------------------------------- load

def gaussian_pressure(r, p0, a):
    """p(r) = p0 exp(-(r/a)^2).

    Parameters
    ----------
    r : float or array_like
        Radius (m).
    p0 : float
        Peak pressure (Pa).
    a : float
        Gaussian radius of the load (m).

    Returns
    -------
    numpy.ndarray
        p(r) (Pa), the shape of `r`.
    """
    return p0 * np.exp(-(np.asarray(r, dtype=float) / a) ** 2)


def gaussian_hankel(k, p0, a):
    """Order-0 Hankel transform of the Gaussian load: P(k) = p0 a^2 / 2 exp(-k^2 a^2 / 4).

    Parameters
    ----------
    k : float or array_like
        Radial wavenumber (1/m).
    p0 : float
        Peak pressure (Pa).
    a : float
        Gaussian radius of the load (m).

    Returns
    -------
    numpy.ndarray
        P(k) (Pa m^2), the shape of `k`.
    """
    return 0.5 * p0 * a**2 * np.exp(-0.25 * (np.asarray(k, dtype=float) * a) ** 2)


# ----------------------------------------------------------------------- (a) half-space

def halfspace_deflection(r, p0, a, E, nu):
    """Half-space surface deflection under the Gaussian load (closed form):

    w(r) = 2 (1 - nu^2)/E int_0^inf P(k) J0(k r) dk
         = sqrt(pi) (1 - nu^2) p0 a / E * exp(-x) I0(x),   x = r^2 / (2 a^2),
    using int_0^inf exp(-k^2 a^2/4) J0(k r) dk = sqrt(pi)/a exp(-x) I0(x).
    Centre: w0 = sqrt(pi) (1 - nu^2) p0 a / E.

    Parameters
    ----------
    r : float or array_like
        Radius (m).
    p0 : float
        Peak pressure (Pa).
    a : float
        Gaussian radius of the load (m).
    E : float
        Young's modulus (Pa).
    nu : float
        Poisson's ratio.

    Returns
    -------
    numpy.ndarray
        w(r) (m, > 0 into the material), the shape of `r`.
    """
    x = 0.5 * (np.asarray(r, dtype=float) / a) ** 2
    return np.sqrt(np.pi) * (1.0 - nu**2) * p0 * a / E * special.i0e(x)


def boussinesq_deflection_numeric(r, p0, a, E, nu):
    """Half-space deflection by direct integration of the Boussinesq point-load kernel
    w = (1 - nu^2) / (pi E rho) over the pressure (a check of halfspace_deflection):

    w(r) = (1 - nu^2)/(pi E) int_0^inf p(s) s [4 K(m) / (r + s)] ds,  m = 4 r s / (r + s)^2,
    the bracket being int_0^{2 pi} dtheta / |x - y| (K: complete elliptic integral, parameter m;
    log-singular at s = r, integrated by adaptive quadrature on each side). Scalar r.

    Parameters
    ----------
    r : float
        Radius (m), a scalar.
    p0 : float
        Peak pressure (Pa).
    a : float
        Gaussian radius of the load (m).
    E : float
        Young's modulus (Pa).
    nu : float
        Poisson's ratio.

    Returns
    -------
    float
        w(r) (m, > 0 into the material).
    """
    r = float(r)

    def f(s):
        one_minus_m = ((r - s) / (r + s)) ** 2            # 1 - m, exact near s = r
        return gaussian_pressure(s, p0, a) * s * 4.0 * special.ellipkm1(one_minus_m) / (r + s)

    kw = dict(epsabs=0.0, epsrel=1e-12, limit=400)
    s_max = r + 12.0 * a
    if r == 0.0:
        total = integrate.quad(f, 0.0, s_max, **kw)[0]
    else:
        total = integrate.quad(f, 0.0, r, **kw)[0] + integrate.quad(f, r, s_max, **kw)[0]
    return (1.0 - nu**2) / (np.pi * E) * total


# ------------------------------------------------------------------- (b) bonded layer

def bonded_layer_factor(x, nu):
    """Burmister factor C(x), x = k h, of a layer bonded to a rigid base (surface compliance
    F = 2 (1 - nu^2)/E * C(k h)), with kappa = 3 - 4 nu:

    C(x) = (2 kappa sinh 2x - 4x) / (2 kappa cosh 2x + 1 + kappa^2 + 4 x^2),

    evaluated in the scaled form (numerator and denominator times exp(-2x)), free of overflow. C -> 1 (x -> inf),
    C ~ (1 - 2 nu) x / (2 (1 - nu)^2) (x -> 0: confined compression of the layer).

    Parameters
    ----------
    x : float or array_like
        k h (dimensionless): wavenumber times layer thickness.
    nu : float
        Poisson's ratio of the layer.

    Returns
    -------
    numpy.ndarray
        C(x) (dimensionless), the shape of `x`.
    """
    x = np.asarray(x, dtype=float)
    kap = 3.0 - 4.0 * nu
    e2, e4 = np.exp(-2.0 * x), np.exp(-4.0 * x)
    num = -kap * np.expm1(-4.0 * x) - 4.0 * x * e2
    den = kap * (1.0 + e4) + (1.0 + kap**2 + 4.0 * x**2) * e2
    return num / den


def thin_layer_deflection(r, p0, a, h, E, nu):
    """Thin-layer limit h << a of the bonded layer: confined (oedometric) compression,

    w(r) = p(r) h / M,   M = E (1 - nu) / ((1 + nu)(1 - 2 nu)).

    Parameters
    ----------
    r : float or array_like
        Radius (m).
    p0 : float
        Peak pressure (Pa).
    a : float
        Gaussian radius of the load (m).
    h : float
        Layer thickness (m).
    E : float
        Young's modulus (Pa).
    nu : float
        Poisson's ratio (< 0.5).

    Returns
    -------
    numpy.ndarray
        w(r) (m), the shape of `r`.
    """
    M = E * (1.0 - nu) / ((1.0 + nu) * (1.0 - 2.0 * nu))
    return gaussian_pressure(r, p0, a) * h / M


# ------------------------------------------------------------------ (c) multilayer

def _basis(zeta, mu, nu, scaled=False):
    """Fundamental matrix of one homogeneous layer: state y = [kU, kW, T, S] (rows) of the
    four exact solutions (columns) exp(-zeta), zeta exp(-zeta), exp(zeta), zeta exp(zeta),
    zeta = k z (z = depth below the layer top), from the Navier equations in the Hankel domain:

    decaying (a, b):  kU = (a + b z)e^-z,  kW = (a + (kappa + z) b)e^-z,
                      T = -2 mu (a + (1 - 2nu + z) b)e^-z,  S = -2 mu (a + (2(1-nu) + z) b)e^-z;
    growing (c, d):   the mirror image z -> -z, W -> -W, T -> -T.

    scaled=True multiplies all columns by exp(-zeta): decaying ones then carry exp(-2 zeta),
    growing ones 1; with zeta = k h this is exp(-k h) times the propagator, bounded for any kh.
    Shape (..., 4, 4) for an array zeta.
    """
    z = np.asarray(zeta, dtype=float)[..., None]
    kap = 3.0 - 4.0 * nu
    ed, eg = (np.exp(-2.0 * z), np.ones_like(z)) if scaled else (np.exp(-z), np.exp(z))
    one = np.ones_like(z)
    rows = [
        [one, z, one, z],
        [one, kap + z, -one, kap - z],
        [-2 * mu * one, -2 * mu * (1 - 2 * nu + z), 2 * mu * one, 2 * mu * (z - (1 - 2 * nu))],
        [-2 * mu * one, -2 * mu * (2 * (1 - nu) + z), -2 * mu * one, 2 * mu * (2 * (1 - nu) - z)],
    ]
    scale = [ed, ed, eg, eg]
    return np.stack([np.concatenate([row[j] * scale[j] for j in range(4)], axis=-1)
                     for row in rows], axis=-2)


def _halfspace_compliance(mu, nu):
    """2x2 compliance [kU, kW] = C [T, S] at the top of a half-space (decaying columns only):
    C = D_u D_s^-1, independent of k in these variables; -C[1, 1] = 2 (1 - nu^2) / E."""
    Y = _basis(0.0, mu, nu)[:, :2]
    return Y[:2] @ np.linalg.inv(Y[2:])


def _layer_up(Cb, kh, mu, nu):
    """Surface compliance at the top of a layer from the one Cb at its bottom.

    y_bottom = Pt y_top with Pt = exp(-kh) B(kh) B(0)^-1 (scaled propagator; the scalar factor
    cancels). Writing y = [u; s] with u = Cb s at the bottom:
    C_top = (Pt_uu - Cb Pt_su)^-1 (Cb Pt_ss - Pt_us).
    """
    Pt = _basis(kh, mu, nu, scaled=True) @ np.linalg.inv(_basis(0.0, mu, nu))
    lhs = Pt[..., :2, :2] - Cb @ Pt[..., 2:, :2]
    rhs = Cb @ Pt[..., 2:, 2:] - Pt[..., :2, 2:]
    return np.linalg.solve(lhs, rhs)


def _check_layers(layers):
    out = []
    for h, E, nu in layers:
        if not (h > 0 and E > 0 and 0 <= nu < 0.5):
            raise ValueError(f"bad layer (thickness_m, E_Pa, nu) = {(h, E, nu)}")
        out.append((float(h), float(E), float(nu)))
    if not out:
        raise ValueError("at least one layer is needed")
    return out


def surface_compliance(k, layers, base="rigid"):
    """Surface compliance F(k) = k W(k, 0) / P(k) (1/Pa) of bonded layers, top to bottom.

    Recursion from the base up: C = 0 at a rigid base, C = C_halfspace for a half-space, then
    _layer_up through each layer; at the top T = 0, S = -P gives F = -C[1, 1].
    One layer on a rigid base: F = 2 (1 - nu^2)/E * bonded_layer_factor(k h, nu).
    No exponential overflows for any k h; round-off grows like 1e-16 (kh)^2 for kh >> 1 and
    1e-16 / kh for kh << 1 (relative error < 1e-9 for 1e-6 < kh < 1e3, checked by splitting
    layers in tests/test_analytic.py).

    Parameters
    ----------
    k : float or array_like
        Radial wavenumbers (1/m).
    layers : list of (float, float, float)
        (thickness_m, E_Pa, nu) per layer, top to bottom.
    base : {"rigid", "halfspace"}
        "rigid": bonded to a fixed base; "halfspace": the last layer continues to infinite
        depth (its thickness is ignored).

    Returns
    -------
    numpy.ndarray
        F(k) (1/Pa), at least 1-D, the shape of `k`.
    """
    layers = _check_layers(layers)
    k = np.atleast_1d(np.asarray(k, dtype=float))
    if base == "rigid":
        C = np.zeros(k.shape + (2, 2))
    elif base == "halfspace":
        h, E, nu = layers[-1]
        C = np.broadcast_to(_halfspace_compliance(E / (2 * (1 + nu)), nu), k.shape + (2, 2))
        layers = layers[:-1]
    else:
        raise ValueError(f"base must be 'rigid' or 'halfspace', not {base!r}")
    for h, E, nu in reversed(layers):
        C = _layer_up(C, k * h, E / (2 * (1 + nu)), nu)
    return -C[..., 1, 1]


def _k_nodes(a, r_max, n_gauss=20):
    """Gauss-Legendre nodes/weights in x = k a on [0, 14] (exp(-x^2/4) < 1e-21 beyond):
    geometric panels on [1e-5, 1] for the base/thick-layer scale, linear panels above, narrow
    enough for the J0(x r/a) oscillation at r_max."""
    width = min(0.25, 1.0 / max(r_max / a, 1e-12))
    edges = np.concatenate(([0.0], np.geomspace(1e-5, 1.0, 41)[:-1],
                            np.linspace(1.0, 14.0, int(np.ceil(13.0 / width)) + 1)))
    g, wg = np.polynomial.legendre.leggauss(n_gauss)
    lo, hi = edges[:-1, None], edges[1:, None]
    x = (0.5 * (hi - lo) * g + 0.5 * (hi + lo)).ravel()
    w = (0.5 * (hi - lo) * wg).ravel()
    return x, w


def surface_deflection(r, p0, a, layers, base="rigid"):
    """Small-strain surface deflection w(r) (m, > 0 into the material) of bonded layers
    (laterally infinite) under p = p0 exp(-(r/a)^2):

    w(r) = int_0^inf P(k) F(k) J0(k r) dk,  P(k) = p0 a^2/2 exp(-k^2 a^2/4),
    F from surface_compliance(k, layers, base); composite Gauss-Legendre in k a.

    Parameters
    ----------
    r : float or array_like
        Radius (m).
    p0 : float
        Peak pressure (Pa).
    a : float
        Gaussian radius of the load (m).
    layers : list of (float, float, float)
        (thickness_m, E_Pa, nu) per layer, top to bottom.
    base : {"rigid", "halfspace"}
        "rigid": bonded to a fixed base; "halfspace": the last layer continues to infinite
        depth (its thickness is ignored).

    Returns
    -------
    float or numpy.ndarray
        w(r) (m): a float for scalar `r`, else the shape of `r`.
    """
    r_arr = np.atleast_1d(np.asarray(r, dtype=float))
    x, wx = _k_nodes(a, float(np.max(np.abs(r_arr))))
    k = x / a
    integrand = gaussian_hankel(k, p0, a) * surface_compliance(k, layers, base) * wx / a
    w = special.j0(np.outer(r_arr, k)) @ integrand
    return w.reshape(np.shape(r)) if np.ndim(r) else float(w[0])


def central_deflection(p0, a, layers, base="rigid"):
    """w(0) = int_0^inf P(k) F(k) dk: the deflection under the jet axis (m).

    Parameters
    ----------
    p0 : float
        Peak pressure (Pa).
    a : float
        Gaussian radius of the load (m).
    layers : list of (float, float, float)
        (thickness_m, E_Pa, nu) per layer, top to bottom.
    base : {"rigid", "halfspace"}
        "rigid": bonded to a fixed base; "halfspace": the last layer continues to infinite
        depth (its thickness is ignored).

    Returns
    -------
    float
        w(0) (m).
    """
    return surface_deflection(0.0, p0, a, layers, base)


def layer_deflection(r, p0, a, h, E, nu):
    """One layer of thickness h bonded to a rigid base, with the closed Burmister factor:

    w(r) = 2 (1 - nu^2)/E int_0^inf P(k) C(k h) J0(k r) dk  (C: bonded_layer_factor).

    Parameters
    ----------
    r : float or array_like
        Radius (m).
    p0 : float
        Peak pressure (Pa).
    a : float
        Gaussian radius of the load (m).
    h : float
        Layer thickness (m).
    E : float
        Young's modulus (Pa).
    nu : float
        Poisson's ratio.

    Returns
    -------
    float or numpy.ndarray
        w(r) (m): a float for scalar `r`, else the shape of `r`.
    """
    r_arr = np.atleast_1d(np.asarray(r, dtype=float))
    x, wx = _k_nodes(a, float(np.max(np.abs(r_arr))))
    k = x / a
    F = 2.0 * (1.0 - nu**2) / E * bonded_layer_factor(k * h, nu)
    w = special.j0(np.outer(r_arr, k)) @ (gaussian_hankel(k, p0, a) * F * wx / a)
    return w.reshape(np.shape(r)) if np.ndim(r) else float(w[0])


# ------------------------------------------------------------------- the paper's sets

def skin_layers(E_MPa, thickness_mm=(0.01, 0.1, 1.0, 10.0), nu=0.45):
    """[(thickness_m, E_Pa, nu)] for the SC, VE, DE, HY stack.

    Parameters
    ----------
    E_MPa : sequence of float
        Four Young's moduli (MPa), SC first.
    thickness_mm : sequence of float
        Four layer thicknesses (mm), SC first.
    nu : float
        Poisson's ratio of every layer.

    Returns
    -------
    list of (float, float, float)
        (thickness_m, E_Pa, nu) per layer, top first (the `layers` of surface_deflection).
    """
    return [(h * 1e-3, E * 1e6, nu) for h, E in zip(thickness_mm, E_MPa)]


YOUNG_E_MPA = (14.0, 0.06, 0.038, 0.002)     # set 5, docs/physics.md section 5
ELDERLY_E_MPA = (5.0, 0.03, 0.014, 0.002)    # set 111

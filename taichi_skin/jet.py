"""The air-jet load (docs/physics.md section 2): its schedule in time and its nodal forces in space.

Time: the mass-flow controller sets the flux Q(t); the stagnation pressure is
p0 = 0.5 rho_N (Q / A)^2, so a ramp linear in flux is quadratic in pressure. Ramp, dwell, then
the valve cuts the flux at once (free return).
Space: p(r) = p0 exp(-(r / a)^2) acting on the top surface, by default vertical on the reference
surface (dead load).
"""
from __future__ import annotations

import numpy as np

PHASES = ("ramp", "dwell", "return")


def flux_fraction(t, schedule) -> np.ndarray:
    """Q(t) / Q_set over the protocol (0 after the release).

    Parameters
    ----------
    t : float or array_like
        Times (s), 0 at the ramp start.
    schedule : Schedule
        The protocol: ramp_s, dwell_s (s), ramp_shape ("linear_flux", "linear_pressure" or
        "table") and ramp_table ((t_s, fraction) pairs).

    Returns
    -------
    numpy.ndarray
        Q / Q_set per time, in [0, 1].
    """
    t = np.asarray(t, dtype=float)
    s = schedule
    ramp = np.clip(t / s.ramp_s, 0.0, 1.0)
    if s.ramp_shape == "table":
        tt, ff = np.array(s.ramp_table, dtype=float).T
        ramp = np.interp(t, tt, ff)
    elif s.ramp_shape == "linear_pressure":
        ramp = np.sqrt(ramp)
    release = s.ramp_s + s.dwell_s
    return np.where(t <= release + 1e-12, ramp, 0.0)


def pressure_fraction(t, schedule) -> np.ndarray:
    """p0(t) / p0_peak = (Q / Q_set)^2 (stagnation pressure of the jet, docs/physics.md 2).

    Parameters
    ----------
    t : float or array_like
        Times (s), 0 at the ramp start.
    schedule : Schedule
        The protocol (see flux_fraction).

    Returns
    -------
    numpy.ndarray
        p0 / p0_peak per time, in [0, 1].
    """
    return flux_fraction(t, schedule) ** 2


def phase_at(t, schedule) -> str:
    """Phase of the step ending at t.

    Parameters
    ----------
    t : float
        End time of the step (s).
    schedule : Schedule
        The protocol (ramp_s, dwell_s in s).

    Returns
    -------
    str
        "ramp", "dwell" or "return".
    """
    if t <= schedule.ramp_s + 1e-12:
        return "ramp"
    if t <= schedule.ramp_s + schedule.dwell_s + 1e-12:
        return "dwell"
    return "return"


def gaussian_profile(r, a):
    """The jet's pressure profile exp(-(r / a)^2), per unit peak pressure.

    Parameters
    ----------
    r : float or array_like
        Radius from the jet axis (m).
    a : float
        Gaussian radius of the jet (m).

    Returns
    -------
    float or numpy.ndarray
        p(r) / p0, the shape of `r`.
    """
    return np.exp(-(r / a) ** 2)


def quarter_resultant(a, Lx, Ly) -> float:
    """Exact integral of exp(-(r/a)^2) over the quarter [0, Lx] x [0, Ly] (per unit p0).

    Parameters
    ----------
    a : float
        Gaussian radius of the jet (m).
    Lx, Ly : float
        Extent of the quarter domain in x and y (m).

    Returns
    -------
    float
        The integral (m^2); times p0 (Pa) it is the resultant force (N) on the quarter.
    """
    from math import erf, pi, sqrt
    return (0.5 * sqrt(pi) * a) ** 2 * erf(Lx / a) * erf(Ly / a)


def nodal_load(lattice, a_m: float, order: int = 6) -> np.ndarray:
    """Consistent nodal forces (n_nodes, 3) of the unit-peak Gaussian pressure on the top
    reference surface, pointing down (-z): f_n = -e_z int p N_n dA (Gauss order^2 per face;
    on the ring lattice dA = r dr per radian, order points per edge).

    Parameters
    ----------
    lattice : Lattice
        The mesh (box or axisymmetric ring lattice), coordinates in m.
    a_m : float
        Gaussian radius of the jet (m).
    order : int
        Gauss points per direction.

    Returns
    -------
    numpy.ndarray
        (n_nodes, 3) forces (N per Pa of peak pressure; per radian on the ring lattice).
    """
    if lattice.geometry == "axisymmetric":
        return _ring_load(lattice, np.zeros((lattice.n_nodes, 3)), a_m, order, follower=False)
    pts, wts = np.polynomial.legendre.leggauss(order)
    x, y = lattice.x_m, lattice.y_m
    nx, ny, nz = lattice.shape
    f = np.zeros((lattice.n_nodes, 3))
    faces = lattice.top_faces.reshape(nx, ny, 4)
    for gi, (xi, wi) in enumerate(zip(pts, wts)):
        for gj, (eta, wj) in enumerate(zip(pts, wts)):
            # bilinear quad on the rectilinear cell [x_i, x_i+1] x [y_j, y_j+1]
            hx, hy = np.diff(x)[:, None], np.diff(y)[None, :]
            X = x[:-1, None] + 0.5 * (1 + xi) * hx
            Y = y[:-1][None, :] + 0.5 * (1 + eta) * hy
            p = gaussian_profile(np.hypot(X, Y), a_m) * wi * wj * 0.25 * hx * hy
            N = [0.25 * (1 - xi) * (1 - eta), 0.25 * (1 + xi) * (1 - eta),
                 0.25 * (1 + xi) * (1 + eta), 0.25 * (1 - xi) * (1 + eta)]
            for c in range(4):
                np.add.at(f[:, 2], faces[:, :, c].ravel(), -(N[c] * p).ravel())
    return f


def time_grid(schedule, dt_scale: float = 1.0) -> np.ndarray:
    """Fixed-step times over ramp, dwell and return (docs/physics.md section 1; paper's steps).

    The return may grow geometrically (schedule.return_growth) from its first step.

    Parameters
    ----------
    schedule : Schedule
        The protocol: phase durations and steps (s), return_growth, dt_return_first_s,
        dt_max_s.
    dt_scale : float
        Factor on every step size (refinement studies).

    Returns
    -------
    numpy.ndarray
        Increasing times (s) from 0 to schedule.total_s.
    """
    s = schedule
    out = [0.0]

    def add(t0, t1, dt):
        n = max(1, int(np.ceil((t1 - t0) / dt - 1e-9)))
        out.extend(np.linspace(t0, t1, n + 1)[1:])

    add(0.0, s.ramp_s, s.dt_ramp_s * dt_scale)
    if s.dwell_s > 0:
        add(s.ramp_s, s.ramp_s + s.dwell_s, s.dt_dwell_s * dt_scale)
    t0, t_end = s.ramp_s + s.dwell_s, s.total_s
    if s.return_s > 0 and s.return_growth <= 1.0 and s.dt_return_s > s.dt_dwell_s:
        # the release is a jump: a short first step resolves the instantaneous recovery
        # (and keeps the relaxation robust); the paper's grid resumes after it
        t_short = t0 + min(s.dt_dwell_s, 0.1 * s.dt_return_s) * dt_scale
        out.append(t_short)
        t0 = t_short
    if s.return_s > 0:
        if s.return_growth > 1.0:
            dt = (s.dt_return_first_s or 10 * s.dt_dwell_s) * dt_scale
            t = t0
            while t < t_end - 1e-9:
                t = min(t + dt, t_end)
                out.append(t)
                dt = min(dt * s.return_growth, s.dt_max_s)
        else:
            add(t0, t_end, s.dt_return_s * dt_scale)
    return np.array(out)


def follower_load(lattice, u, a_m: float, order: int = 6) -> np.ndarray:
    """Nodal forces (n_nodes, 3) of the unit-peak Gaussian pressure acting normal to the
    DEFORMED top surface, the jet fixed in space (p evaluated at the current radius):
    f_n = -int p(r(x)) N_n n da, with n da = dx/dxi x dx/deta dxi deta (docs/physics.md 2).

    Parameters
    ----------
    lattice : Lattice
        The mesh (box or axisymmetric ring lattice), coordinates in m.
    u : numpy.ndarray
        (n_nodes, 3) current displacement (m).
    a_m : float
        Gaussian radius of the jet (m).
    order : int
        Gauss points per direction.

    Returns
    -------
    numpy.ndarray
        (n_nodes, 3) forces (N per Pa of peak pressure; per radian on the ring lattice).
    """
    if lattice.geometry == "axisymmetric":
        return _ring_load(lattice, u, a_m, order, follower=True)
    pts, wts = np.polynomial.legendre.leggauss(order)
    faces = lattice.top_faces                              # (n_faces, 4), counter-clockwise
    x = lattice.points[faces] + u[faces]                   # current corners (n_faces, 4, 3)
    f = np.zeros((lattice.n_nodes, 3))
    s = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float)
    for xi, wi in zip(pts, wts):
        for eta, wj in zip(pts, wts):
            N = 0.25 * (1 + s[:, 0] * xi) * (1 + s[:, 1] * eta)
            dN_dxi = 0.25 * s[:, 0] * (1 + s[:, 1] * eta)
            dN_deta = 0.25 * s[:, 1] * (1 + s[:, 0] * xi)
            X = np.einsum("a,fai->fi", N, x)
            nda = np.cross(np.einsum("a,fai->fi", dN_dxi, x), np.einsum("a,fai->fi", dN_deta, x))
            p = gaussian_profile(np.hypot(X[:, 0], X[:, 1]), a_m) * wi * wj
            contrib = -(p[:, None] * nda)[:, None, :] * N[None, :, None]    # (faces, 4, 3)
            np.add.at(f, faces.ravel(), contrib.reshape(-1, 3))
    return f


def _ring_load(lattice, u, a_m: float, order: int, follower: bool) -> np.ndarray:
    """The same pressure on the ring lattice's top edges, per radian: f_n = -int p(r) N_n
    n r ds with n ds = (-dz, dr) along the edge (the deformed one for a follower), the
    current radius r; dead load: n = e_z on the reference edge."""
    pts, wts = np.polynomial.legendre.leggauss(order)
    edges = lattice.top_edges                              # (n_edges, 2), axis outwards
    x = lattice.points[edges][:, :, [0, 2]]                # (n_edges, 2, 2) corners (r, z)
    if follower:
        x = x + np.asarray(u)[edges][:, :, [0, 2]]
    f = np.zeros((lattice.n_nodes, 3))
    half = 0.5 * (x[:, 1] - x[:, 0])                       # d(r, z)/dxi
    normal = np.stack([-half[:, 1], half[:, 0]], axis=1) if follower else \
        np.stack([np.zeros(len(half)), half[:, 0]], axis=1)
    for xi, wi in zip(pts, wts):
        N = np.array([0.5 * (1 - xi), 0.5 * (1 + xi)])
        r = N[0] * x[:, 0, 0] + N[1] * x[:, 1, 0]
        p = gaussian_profile(np.abs(r), a_m) * np.abs(r) * wi
        for c in range(2):
            np.add.at(f[:, 0], edges[:, c], -N[c] * p * normal[:, 0])
            np.add.at(f[:, 2], edges[:, c], -N[c] * p * normal[:, 1])
    return f


def load_function(fext, g, lattice, scenes, effects):
    """f_ext(u) when the load depends on the deformation (a follower pressure, or a load
    effect that makes it depend on the deflection), else None (a dead load).

    Parameters
    ----------
    fext : ndarray (B, n_nodes, 3)
        The members' load of this step on the undeformed surface (N).
    g : ndarray (B, n_nodes, 3)
        The dead pattern of each member's jet (nodal_load): f_ext = amplitude * g.
    lattice : Lattice or RingLattice
        The lattice.
    scenes : list of Scene
        The members' scenes (jet.follower, jet.a_m).
    effects : list
        The run's effects; those with hook "load" may give a load_factor of the deflection.

    Returns
    -------
    callable or None
        u (B, n_nodes, 3) -> f_ext (B, n_nodes, 3), or None for a dead load.
    """
    B = len(scenes)
    fx = [e for e in effects if e.hook == "load" and e.load_factor(np.zeros(B)) is not None]
    follower = [s.jet.follower for s in scenes]
    if not fx and not any(follower):
        return None
    top = lattice.top_node
    # the amplitude of each member's load: f_ext = amp * g for the dead pattern g
    gn = np.einsum("bni,bni->b", g, g)
    amp = np.einsum("bni,bni->b", fext, g) / np.maximum(gn, 1e-300)

    def fn(u):
        w = -u[:, top, 2]
        factor = np.ones(B)
        for e in fx:
            factor = factor * e.load_factor(w)
        out = fext * factor[:, None, None]
        for b in np.flatnonzero(follower):
            out[b] = amp[b] * factor[b] * follower_load(lattice, u[b], scenes[b].jet.a_m)
        return out
    return fn

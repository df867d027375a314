"""The built-in effects (docs/physics.md section 8). Each is nested: at its off value the base Zener
model is recovered exactly."""


import math

import numpy as np

from .base import Effect, Param, register, taichi as _ti


@register
class SecondMaxwell(Effect):
    """A second, slower Maxwell branch (generalised Maxwell / Prony series) in every layer.

    Skin relaxes over several time scales (e.g. Pailler-Mattei et al. 2008; Flynn et al. 2011):
    one Maxwell branch (E1, tau_d) captures the fast one, a second branch E2 with its own
    relaxation time tau2 (deviatoric, same exponential integrator as docs/physics.md 5) the slow one:
    Q2(n+1) = a2 Q2(n) + b2 (dev H(n+1) - dev H(n)), a2 = exp(-dt/tau2),
    b2 = 2 G2 tau2/dt (1 - a2), G2 = E2 / (2 (1 + nu)). Off: E2 = 0."""
    name = "second_maxwell"
    hook = "stress"
    axisymmetric = True
    params = {"E2_MPa": Param("MPa", 0.0, 1e-6, 1.0, 1e-3),
              "tau2_s": Param("s", 100.0, 0.05, 1e5, 100.0)}

    def is_off(self, b):
        return self.v["E2_MPa"][b] == 0.0

    def term(self):
        ti = _ti()
        ctx = self.ctx
        B, C, L = ctx.n_members, ctx.n_cells, len(ctx.layer_names)
        nu = np.array([[l.nu for l in s.layers] for s in ctx.scenes])
        self.G2 = self.v["E2_MPa"][:, None] * 1e6 / (2 * (1 + nu))
        real = ctx.real

        @ti.data_oriented
        class Term:
            def __init__(self):
                self.Q = ti.Matrix.field(3, 3, real, (B, C, 8))
                self.Hn = ti.Matrix.field(3, 3, real, (B, C, 8))
                self.a = ti.field(real, (B, L))
                self.b = ti.field(real, (B, L))

            @ti.func
            def stress(self, b, e, g, lay, H, devH, lnJ, mode):
                Q = self.a[b, lay] * self.Q[b, e, g] + self.b[b, lay] * (devH - self.Hn[b, e, g])
                if mode == 1:                 # commit (mode: see kernels.element)
                    self.Q[b, e, g] = Q
                    self.Hn[b, e, g] = devH
                return Q

        self._term = Term()
        return self._term

    def set_step(self, dt):
        tau = self.v["tau2_s"][:, None]
        a = np.exp(-dt / tau) * np.ones_like(self.G2)
        b = 2 * self.G2 * tau / dt * (1 - np.exp(-dt / tau))
        self._term.a.from_numpy(a)
        self._term.b.from_numpy(b)

    def reset(self):
        self._term.Q.fill(0)
        self._term.Hn.fill(0)

    def tangent_moduli(self, dt):
        """G2 g(dt/tau2), g(x) = (1 - e^-x)/x, per cell: the branch's step modulus b2/2."""
        tau = self.v["tau2_s"][:, None]
        G2_cell = self.G2[:, self.ctx.cell_layer]                     # (B, C)
        x = dt / tau
        return G2_cell * (-np.expm1(-x) / x), np.zeros_like(G2_cell)


@register
class StrainStiffening(Effect):
    """Strain stiffening of the collagen network: exponential (Fung-type) deviatoric energy
    W = G/beta (exp(beta |dev H|^2) - 1) per layer, so the elastic branch's stress becomes
    2 G exp(beta |dev H|^2) dev H (Fung 1993; the exponential skin laws of Tong & Fung 1976).
    The extra stress 2 G (exp(beta |dev H|^2) - 1) dev H vanishes at beta = 0 (off)."""
    name = "strain_stiffening"
    hook = "stress"
    axisymmetric = True
    params = {"beta": Param("-", 0.0, 1e-3, 200.0, 10.0)}

    def term(self):
        ti = _ti()
        ctx = self.ctx
        B, C = ctx.n_members, ctx.n_cells
        real = ctx.real
        G = ctx.material.G_inf.copy()             # (B, C): the elastic branch's G per cell
        beta = self.v["beta"]

        @ti.data_oriented
        class Term:
            def __init__(self):
                self.G = ti.field(real, (B, C))
                self.beta = ti.field(real, B)
                self.G.from_numpy(G)
                self.beta.from_numpy(beta)

            @ti.func
            def stress(self, b, e, g, lay, H, devH, lnJ, mode):
                x = self.beta[b] * devH.norm_sqr()
                return 2.0 * self.G[b, e] * (ti.exp(x) - 1.0) * devH

        return Term()


@register
class Pretension(Effect):
    """In vivo in-plane pre-tension of the skin layers (Langer lines: anisotropic): a constant
    rotated-Kirchhoff stress diag(sigma_x, sigma_y, 0) in the SC, VE and DE (not the HY),
    carried by the lateral supports, in equilibrium in the reference state (Flynn et al. 2011
    use such a prestress on the forearm). Off: sigma_x = sigma_y = 0. A compression is admitted
    down to -2 kPa only: the SC-VE-DE plate on the soft HY wrinkles at about
    3 D k^2 / h, k = (E_HY' / 4 D)^(1/3) (a plate on an elastic half-space; D its bending
    stiffness, E' = E / (1 - nu^2), h its thickness): 3.7 kPa for the elderly preset, 5.2 kPa
    for the young one (on the tiny lattice, a 6 s protocol: runs at -3 kPa, diverges at -5)."""
    name = "pretension"
    hook = "stress"
    axisymmetric = True
    # lower -2 kPa: about half the compression that wrinkles (buckles) the skin (docstring)
    params = {"sigma_x_kPa": Param("kPa", 0.0, -2.0, 200.0, 5.0, log=False),
              "sigma_y_kPa": Param("kPa", 0.0, -2.0, 200.0, 5.0, log=False)}
    layers = ("SC", "VE", "DE")

    def axisymmetric_problem(self):
        """Unequal sigma_x, sigma_y (Langer lines) break the symmetry about the jet axis."""
        sx, sy = self.v["sigma_x_kPa"], self.v["sigma_y_kPa"]
        if np.any(sx != sy):
            return (f"sigma_x_kPa {sx.tolist()} != sigma_y_kPa {sy.tolist()} is not "
                    "axisymmetric")
        return None

    def term(self):
        ti = _ti()
        ctx = self.ctx
        B, L = ctx.n_members, len(ctx.layer_names)
        real = ctx.real
        mask = np.array([[1.0 if n in self.layers else 0.0 for n in ctx.layer_names]] * B)
        sx = self.v["sigma_x_kPa"][:, None] * 1e3 * mask
        sy = self.v["sigma_y_kPa"][:, None] * 1e3 * mask

        @ti.data_oriented
        class Term:
            def __init__(self):
                self.sx = ti.field(real, (B, L))
                self.sy = ti.field(real, (B, L))
                self.sx.from_numpy(sx)
                self.sy.from_numpy(sy)

            @ti.func
            def stress(self, b, e, g, lay, H, devH, lnJ, mode):
                T = ti.Matrix.zero(real, 3, 3)
                T[0, 0] = self.sx[b, lay]
                T[1, 1] = self.sy[b, lay]
                return T

        return Term()


@register
class VolumetricCreep(Effect):
    """Volumetric creep / fluid drainage: the volumetric Maxwell part relaxes with its own
    time tau_v = ratio * tau_d (finite eta_v, paper Eq. 8; a poroelastic-like drainage when
    tau_v >> tau_d). The base model has tau_v = tau_d (ratio 1, off)."""
    name = "volumetric_creep"
    hook = "material"
    axisymmetric = True
    params = {"tau_v_ratio": Param("-", 1.0, 0.01, 1e3, 10.0)}

    def material(self, m):
        m.tau_v = m.tau_d * self.v["tau_v_ratio"][:, None]


@register
class StandoffJet(Effect):
    """Standoff-dependent jet: as the skin sinks by w, the nozzle-skin gap grows from h0 to
    h0 + w and the stagnation pressure of the impinging jet falls. Beyond the potential core
    (about 5 nozzle diameters; here h0 = 10 mm = 5 d) the centreline velocity decays as 1/x,
    so p0 ~ x^-2 (Beltaos & Rajaratnam 1974): p = p0 (h0 / (h0 + w))^n. Off: n = 0."""
    name = "standoff_jet"
    hook = "load"
    axisymmetric = True
    params = {"n": Param("-", 0.0, 1e-3, 20.0, 2.0)}

    def load_factor(self, deflection_m):
        h0 = np.array([s.jet.standoff_mm * 1e-3 for s in self.ctx.scenes])
        return (h0 / (h0 + np.maximum(deflection_m, -0.9 * h0))) ** self.v["n"]


@register
class ValveLag(Effect):
    """Flow-controller / valve lag: the delivered flux follows the set point through a
    first-order lag, dQ/dt = (Q_set - Q) / tau, on the ramp and on the release (the valve does
    not cut the jet at once). p0 ~ Q^2 as in docs/physics.md 2. Off: tau = 0."""
    name = "valve_lag"
    hook = "load"
    axisymmetric = True
    params = {"tau_valve_s": Param("s", 0.0, 1e-3, 10.0, 0.3)}

    def load_fraction(self, t, frac, sched):
        out = np.array(frac, dtype=float)
        for b, tau in enumerate(self.v["tau_valve_s"]):
            if tau > 0:
                ts, q = self._lagged(b, tau, sched)
                t_rel = ts[-1]
                tt = np.asarray(t, float)
                out[b] = np.where(tt <= t_rel, np.interp(tt, ts, q),
                                  q[-1] * np.exp(-np.maximum(tt - t_rel, 0.0) / tau)) ** 2
        return out

    def _lagged(self, b, tau, sched):
        """First-order filter of the set point up to the release, exact for a set point
        linear between grid nodes (cached per member). The grid ends exactly at the
        release; after it the lagged flux decays as exp(-(t - t_rel) / tau) in closed form
        (load_fraction): a release that fell between grid nodes would move with tau's grid,
        a jitter that finite differences in tau read as a huge slope (a stalled refit, an
        absurdly small standard error)."""
        from scipy.signal import lfilter
        from ..jet import flux_fraction
        cache = self.__dict__.setdefault("_cache", {})
        if b not in cache:
            t_rel = sched.ramp_s + sched.dwell_s
            n = max(int(math.ceil(t_rel / min(tau / 20, 1e-3))), 1)
            h = t_rel / n
            ts = np.linspace(0.0, t_rel, n + 1)
            x = flux_fraction(ts, sched)
            a = math.exp(-h / tau)
            g = tau / h * (1.0 - a)          # q1 = a q0 + (1 - g) x1 + (g - a) x0
            cache[b] = (ts, lfilter([1.0 - g, g - a], [1.0, -a], x))
        return cache[b]


@register
class IncompleteRecovery(Effect):
    """Incomplete recovery: a non-recovering viscous flow in series with the skin (the series
    dashpot of a Burgers model), linear in the load: the laser sees
    u_obs(t) = u(t) + c * int_0^t p(s)/p_peak ds, which grows under the jet and stays after
    the release. Off: c = 0."""
    name = "incomplete_recovery"
    hook = "measurement"
    axisymmetric = True
    params = {"flow_um_per_s": Param("um/s", 0.0, 1e-4, 100.0, 1.0)}

    def observe(self, t, u, sched, b):
        from ..jet import pressure_fraction
        c = self.v["flow_um_per_s"][b] * 1e-6
        if c == 0.0:
            return u
        tf = np.linspace(0, t[-1], max(2000, 4 * len(t)))
        imp = np.concatenate([[0], np.cumsum(0.5 * np.diff(tf) * (pressure_fraction(tf[1:], sched)
                                                                  + pressure_fraction(tf[:-1], sched)))])
        return u + c * np.interp(t, tf, imp)


@register
class SensorDrift(Effect):
    """Sensor drift: a slow linear drift of the laser displacement sensor's zero (thermal
    drift of the head and the mount, a few tenths of a um per second over a test), not a
    property of the skin: the laser sees u_obs(t) = u(t) + d * t, t from the start of the
    record. Unlike incomplete recovery it keeps growing through the free return. Either sign;
    linear in d, so its linearised estimate is exact. Off: d = 0."""
    name = "sensor_drift"
    hook = "measurement"
    axisymmetric = True
    artefact = True              # of the measurement, not of the skin (diagnosis wording)
    params = {"drift_um_per_s": Param("um/s", 0.0, -50.0, 50.0, 0.5, log=False)}

    def observe(self, t, u, sched, b):
        d = self.v["drift_um_per_s"][b] * 1e-6
        if d == 0.0:
            return u
        return u + d * (np.asarray(t, float) - float(t[0]))

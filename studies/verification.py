"""Verification study of taichi_skin: closed forms, correspondence principle, an independent
code (felupe), the large-deflection effect of the stratum corneum and lattice convergence.

    python studies/verification.py --quick            # coarse lattices only (minutes)
    python studies/verification.py                    # full study (standard and fine lattices)
    python studies/verification.py --parts a,b        # only some parts; merged into results.json
    python studies/verification.py --doc-only         # rewrite docs/verification.md from results.json
    python studies/verification.py --only f           # only part f; rewrites section (f) only

Parts (docs/verification.md explains every formula):
  a  small-strain homogeneous slab against the bonded-layer closed form (taichi_skin.analytic):
     three or four lattices refined by 2 in every direction, observed order, box-size effect
  b  correspondence principle: separable Zener (one E1/E_inf ratio and one tau in every
     layer, tau_v = tau_d), small strain, ramp + dwell + return, against the elastic solution
     times the creep function convolved with the load history (taichi_skin.zener)
  c  felupe (the optional extra `.[peer]`) on the same lattice, boundary conditions and dead
     nodal load, large strain, relaxed young and elderly sets at 7277 Pa: felupe with the same
     Hencky law (user material) and with felupe's stock neo-Hookean; plus our runs against the
     felupe axisymmetric reference curves of shared/reference/
  d  the stratum corneum in large deflection: with / without SC, small / large strain (2x2)
  e  lattice convergence coarse -> standard -> fine, Richardson extrapolation
  f  the axisymmetric ring lattice (rev.geometry = "axisymmetric"): (a)'s slab closed form on
     it (levels 1-5, cylinders of 15 and 45 mm), the quarter against the ring on the same r-z
     nodes (15 and 45 mm: the discretisation and the box-against-cylinder shares), felupe's
     FieldAxisymmetric on the same ring lattice (our Hencky law and mean dilatation, dead
     load, relaxed sets), and (c)'s reference curves on the axi_coarse / axi_converged presets

Writes outputs/verification/ (results.json, one CSV and one Markdown table per part, PNG
plots) and regenerates docs/verification.md. Functions are importable (tests/test_verification.py
uses the small ones).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import taichi_skin  # noqa: E402
from taichi_skin import analytic, jet, zener  # noqa: E402
from taichi_skin.records import hysteresis_area  # noqa: E402

SCENE = ROOT / "scenes" / "young_in_vivo.toml"
OUT = Path(os.environ.get("TAICHI_SKIN_VERIFICATION_OUT", ROOT / "outputs" / "verification"))
DOC = Path(os.environ.get("TAICHI_SKIN_VERIFICATION_DOC", ROOT / "docs" / "verification.md"))
LAYERS = ("SC", "VE", "DE", "HY")
THICK_MM = (0.01, 0.1, 1.0, 10.0)
NU = 0.45
P0 = 7277.0                                    # Pa, the paper's peak pressure
A_MM = 1.0
YOUNG = dict(E=dict(SC=14.0, VE=0.06, DE=0.038, HY=0.002), E1=2.9e-3, eta_d=3e-4)
ELDERLY = dict(E=dict(SC=5.0, VE=0.03, DE=0.014, HY=0.002), E1=1.74e-3, eta_d=0.02)
SUBJECTS = dict(young=YOUNG, elderly=ELDERLY)
ETA_V_ISOCHORIC = 1e-12    # MPa s: tau_v ~ 1e-11 s << dt, the volumetric Maxwell stress is ~0

# ------------------------------------------------------------------------------ scenes


def scene(overrides: dict):
    """The young in vivo scene with `overrides` (dotted keys, see taichi_skin.scene)."""
    return taichi_skin.load_scene(str(SCENE), overrides)


def moduli(E: dict, E1=0.0, eta_d=None, eta_v=None, nu=NU) -> dict:
    """Per-layer overrides: long-term moduli E (MPa, dict by layer), one E1 (MPa) or a dict,
    eta_d (MPa s; number or dict), eta_v (None = tau_v = tau_d, or a number)."""
    out = {}
    for n in LAYERS:                       # per layer: [material] keys are ignored by members
        out[f"layers.{n}.nu"] = nu
        out[f"layers.{n}.E_inf_MPa"] = float(E[n])
        out[f"layers.{n}.E1_MPa"] = float(E1[n] if isinstance(E1, dict) else E1)
        if eta_d is not None:
            out[f"layers.{n}.eta_d_MPa_s"] = float(eta_d[n] if isinstance(eta_d, dict) else eta_d)
        out[f"layers.{n}.eta_v_MPa_s"] = "tau_d" if eta_v is None else eta_v
    return out


def subject_moduli(name, relaxed=False, eta_v=None) -> dict:
    s = SUBJECTS[name]
    return moduli(s["E"], 0.0 if relaxed else s["E1"], s["eta_d"], eta_v)


def static_schedule(nsteps=1) -> dict:
    """A load ramp linear in pressure, n equal steps, no dwell, no return (elastic runs)."""
    return {"schedule.ramp_s": 1.0, "schedule.dt_ramp_s": 1.0 / nsteps, "schedule.dwell_s": 0.0,
            "schedule.return_s": 0.0, "schedule.adaptive": False,
            "schedule.ramp_shape": "linear_pressure"}


def family(level: int, width_mm: float = 15.0) -> dict:
    """Lattice family of part (a): level 1 is the `coarse` preset; each level halves every
    cell in x, y and in every layer but the 10 um top one (2 cells at every level), and
    takes the square root of the grading ratios, so the levels are nested refinements.
    A box wider than 15 mm (at least width_mm, adjusted so that it ends on a node of the
    same geometric progression) has exactly the nodes of the 15 mm box inside 15 mm."""
    f = 2.0 ** (level - 1)
    nx, dx0 = int(round(12 * f)), 0.35 / f
    cz = dict(SC=2, VE=max(1, int(round(2 * f))), DE=int(round(4 * f)), HY=int(round(8 * f)))
    spec = {"lattice.preset": "custom", "lattice.nx": nx, "lattice.dx0_mm": dx0,
            "lattice.cells_z": cz, "lattice.hy_growth": 1.35 ** (1.0 / f)}
    if width_mm != 15.0:
        from taichi_skin.lattice import geometric_spacing
        x = geometric_spacing(15e-3, nx, dx0 * 1e-3)
        q = (x[2] - x[1]) / (x[1] - x[0])
        n = int(math.ceil(math.log(1.0 + width_mm * (q - 1.0) / dx0) / math.log(q) - 1e-9))
        w = dx0 * (q ** n - 1.0) / (q - 1.0)     # lands on a node: the 15 mm nodes are kept
        spec.update({"lattice.nx": n, "rev.size_mm": [w, w]})
    return spec


def simulation(sc, members=None):
    from taichi_skin.simulate import Simulation
    return Simulation(sc, members=members, quiet=True)


def run_sim(sim):
    t0 = time.time()
    res = sim.run()
    wall = time.time() - t0
    for r in res:
        if r.status != "ok":
            raise RuntimeError(f"run failed: {r.status}")
    return res, wall


def top_profile(sim, b=0):
    """(x_m, deflection_m) of the top surface along the symmetry line y = 0, last state."""
    lat = sim.lattice
    u = sim.k.u.to_numpy()[b]
    nz = lat.shape[2]
    if lat.geometry == "axisymmetric":                 # the ring lattice: the r-z section
        ids = lat.node_id(np.arange(len(lat.x_m)), nz)
    else:
        ids = lat.node_id(np.arange(len(lat.x_m)), 0, nz)
    return np.asarray(lat.x_m), -u[ids, 2]


# ------------------------------------------------------------------ (a) closed form

SLAB_E_MPA = 0.01
SLAB_P0 = 1000.0       # Pa: small strain is linear; large enough that round-off is far below tol


def slab_overrides(level, width_mm=15.0):
    ov = {**family(level, width_mm), **moduli({n: SLAB_E_MPA for n in LAYERS}),
          **static_schedule(1), "solver.kinematics": "small", "jet.peak_pressure_Pa": SLAB_P0,
          "solver.tolerance": 1e-9, "solver.residual_floor_N": 1e-14}
    return ov


def slab_analytic(r_m, depth_m=sum(THICK_MM) * 1e-3):
    return analytic.layer_deflection(r_m, SLAB_P0, A_MM * 1e-3, depth_m, SLAB_E_MPA * 1e6, NU)


def run_slab(level, width_mm=15.0, extra=None):
    """One homogeneous-slab solve: centre deflection, profile and the analytic values
    (extra: more overrides, e.g. AXI for the ring lattice)."""
    sc = scene({**slab_overrides(level, width_mm), **(extra or {})})
    t0 = time.time()
    sim = simulation(sc)
    res, wall = run_sim(sim)
    x, w = top_profile(sim)
    w0 = float(res[0].deflection_m[-1])
    wa = slab_analytic(x)
    lat = sim.lattice
    return dict(level=level, width_mm=width_mm, lattice=lat.describe(), cells=lat.n_cells,
                dofs=lat.n_dofs, w0_m=w0, w0_analytic_m=float(slab_analytic(0.0)),
                rel_error=w0 / float(slab_analytic(0.0)) - 1.0, dr_iterations=int(res[0].iterations[-1]),
                x_m=x.tolist(), w_m=w.tolist(), w_analytic_m=np.atleast_1d(wa).tolist(),
                wall_s=wall, total_s=time.time() - t0)


def observed_order(values, ratio=2.0):
    """Observed order from three successive values of a sequence refined by `ratio`."""
    f1, f2, f3 = values
    d1, d2 = f1 - f2, f2 - f3
    if d1 == 0 or d2 == 0 or d1 / d2 <= 0:
        return float("nan")
    return math.log(d1 / d2) / math.log(ratio)


def richardson(f_coarse, f_fine, p, ratio=2.0):
    return f_fine + (f_fine - f_coarse) / (ratio ** p - 1.0)


def part_a(levels, widths=(15.0, 45.0), extra=None, tag="(a)"):
    rows = []
    for w in widths:
        for lev in levels:
            r = run_slab(lev, w, extra)
            rows.append(r)
            log(f"  {tag} level {lev} width {w:g} mm: {r['lattice']} w0 = {r['w0_m'] * 1e3:.6f} mm, "
                f"analytic {r['w0_analytic_m'] * 1e3:.6f} mm, error {100 * r['rel_error']:+.3f} % "
                f"({r['wall_s']:.1f} s run, {r['total_s']:.1f} s with set-up)")
    out = dict(rows=rows, levels=list(levels), widths=list(widths), E_MPa=SLAB_E_MPA, nu=NU,
               p0_Pa=SLAB_P0, a_mm=A_MM, depth_mm=sum(THICK_MM))
    for w in widths:
        ws = [r["w0_m"] for r in rows if r["width_mm"] == w]
        out[f"order_{w:g}"] = [observed_order(ws[i:i + 3]) for i in range(len(ws) - 2)]
        if len(ws) >= 3:
            p = out[f"order_{w:g}"][-1]
            out[f"extrapolated_{w:g}_m"] = richardson(ws[-2], ws[-1], p if np.isfinite(p) else 2.0)
        out[f"order_vs_analytic_{w:g}"] = [
            math.log(abs(ws[i] / float(slab_analytic(0.0)) - 1) / abs(ws[i + 1] / float(slab_analytic(0.0)) - 1)) / math.log(2)
            for i in range(len(ws) - 1)]
    # box effect: same level, 15 mm against the wide box
    out["box_effect"] = []
    for lev in levels:
        a15 = next(r for r in rows if r["level"] == lev and r["width_mm"] == widths[0])
        aw = next(r for r in rows if r["level"] == lev and r["width_mm"] == widths[-1])
        out["box_effect"].append(dict(level=lev, rel=a15["w0_m"] / aw["w0_m"] - 1.0))
    # profile error of the finest lattice, both boxes, r <= 10 mm
    for w in widths:
        fin = [r for r in rows if r["width_mm"] == w][-1]
        x, ww, wa = map(np.asarray, (fin["x_m"], fin["w_m"], fin["w_analytic_m"]))
        k = x <= 10e-3 + 1e-12
        out[f"profile_{w:g}"] = dict(level=fin["level"],
                                     max_abs_rel=float(np.max(np.abs(ww[k] - wa[k])) / wa[0]),
                                     rms_rel=float(np.sqrt(np.mean((ww[k] - wa[k]) ** 2)) / wa[0]))
    return out


# ---------------------------------------------------------- (b) correspondence principle

CP_CASES = (dict(name="r1.5_tau0.15", ratio=1.5, tau=0.15), dict(name="r0.5_tau0.5", ratio=0.5, tau=0.5))


def correspondence_overrides(preset, dt=0.01, ramp=1.0, dwell=1.0, ret=2.0, p0=P0):
    """Small strain, the young E_i, fixed steps dt; the valve release resolved by steps
    growing from 1e-4 s (so that the load jump is a jump, not a ramp over one step)."""
    return {"lattice.preset": preset, "solver.kinematics": "small", "jet.peak_pressure_Pa": p0,
            "schedule.ramp_s": ramp, "schedule.dwell_s": dwell, "schedule.return_s": ret,
            "schedule.ramp_shape": "linear_flux", "schedule.adaptive": False,
            "schedule.dt_ramp_s": dt, "schedule.dt_dwell_s": dt, "schedule.dt_return_s": dt,
            "schedule.return_growth": 1.5, "schedule.dt_return_first_s": 1e-4,
            "schedule.dt_max_s": dt, **moduli(YOUNG["E"])}


def separable(ratio, tau, E=YOUNG["E"]):
    """E1_i = ratio E_i and eta_d_i = tau 2 G1_i in every layer, tau_v = tau_d."""
    E1 = {n: ratio * E[n] for n in LAYERS}
    eta = {n: tau * E1[n] / (1 + NU) for n in LAYERS}
    return moduli(E, E1, eta, None)


def exact_load(t, sched, n=4000):
    """Fine grid of the continuous load history with the release as a repeated time."""
    rel = sched.ramp_s + sched.dwell_s
    t1 = np.linspace(0.0, rel, n + 1)
    t2 = np.linspace(rel, sched.total_s, n + 1)
    tt = np.concatenate([t1, t2])
    L = np.concatenate([jet.pressure_fraction(t1, sched), np.zeros(n + 1)])
    return tt, L


def interp_history(t_out, tt, uu, rel):
    """Sample a history with a jump at `rel` (repeated time) at times t_out."""
    i = np.searchsorted(tt, rel, side="right") - 1      # the repeated time, post-jump copy
    out = np.interp(t_out, tt[i:], uu[i:])
    before = t_out <= rel + 1e-12
    out[before] = np.interp(t_out[before], tt[:i], uu[:i])
    return out


def part_b(preset="coarse", dt=0.01):
    sc = scene(correspondence_overrides(preset, dt))
    members = [separable(c["ratio"], c["tau"]) for c in CP_CASES]
    members.append(moduli(YOUNG["E"]))                                  # elastic, long term
    r0 = CP_CASES[0]["ratio"]
    members.append(moduli({n: (1 + r0) * YOUNG["E"][n] for n in LAYERS}))   # instantaneous
    t0 = time.time()
    sim = simulation(sc, members)
    res, wall = run_sim(sim)
    sched = sc.schedule
    t = res[0].time_s
    L = jet.pressure_fraction(t, sched)
    k1 = int(np.argmax(L))
    u_el = float(res[2].deflection_m[k1] / L[k1])                 # elastic, long-term, unit load
    u_el0 = float(res[3].deflection_m[k1] / L[k1])
    el_lin = float(np.max(np.abs(res[2].deflection_m - u_el * L)) / u_el)
    tt, LL = exact_load(t, sched)
    rel = sched.ramp_s + sched.dwell_s
    phase = np.array(res[0].phase)
    cases = []
    for c, r in zip(CP_CASES, res):
        phi = lambda s, c=c: zener.normalized_creep_compliance(s, c["ratio"], c["tau"])  # noqa: E731
        uu = u_el * zener.convolve_creep(tt, LL, phi)
        pred = interp_history(t, tt, uu, rel)
        u = r.deflection_m
        scale = float(np.max(pred))
        err = {ph: float(np.max(np.abs(u[phase == ph] - pred[phase == ph])) / scale)
               for ph in ("ramp", "dwell", "return")}
        cases.append(dict(name=c["name"], ratio=c["ratio"], tau_s=c["tau"],
                          tau_ret_s=c["tau"] * (1 + c["ratio"]), max_rel_error=err,
                          max_m=float(np.max(u)), max_pred_m=scale,
                          t=t.tolist(), u_m=u.tolist(), pred_m=pred.tolist()))
    out = dict(preset=preset, lattice=sim.lattice.describe(), dt_s=dt, steps=len(t) - 1,
               wall_s=wall, total_s=time.time() - t0, u_el_m=u_el, u_el0_m=u_el0,
               inst_over_long=u_el0 / u_el, inst_expected=1 / (1 + r0),
               elastic_linearity=el_lin, cases=cases, schedule=dict(
                   ramp_s=sched.ramp_s, dwell_s=sched.dwell_s, return_s=sched.return_s,
                   ramp_shape=sched.ramp_shape))
    for c in cases:
        log(f"  (b) {c['name']}: max error ramp {100 * c['max_rel_error']['ramp']:.3f} %, dwell "
            f"{100 * c['max_rel_error']['dwell']:.3f} %, return {100 * c['max_rel_error']['return']:.3f} %")
    return out


# --------------------------------------------------------------- (c) felupe peer

class HenckyIsochoric:
    """felupe user material: the isochoric part of our elastic branch,
    psi(F) = G |dev ln U|^2, so that with the volumetric item below the strain energy is
    G |dev H|^2 + K/2 (ln J_bar)^2 and the rotated Kirchhoff stress T = 2 G dev H + K ln J_bar I,
    the elastic branch of taichi_skin (docs/physics.md section 5).

    Spectral form (C = F^T F = sum c_a N_a N_a, h_a = ln(c_a)/2, t_a = 2 G (h_a - mean h)):
    S = sum t_a / c_a N_a N_a, P = F S; material tangent (Holzapfel 2000, eq. 6.196 in c_a):
    CC = sum_ab 2 dS_a/dc_b N_aa N_bb + sum_(a != b) (S_a - S_b)/(c_a - c_b) (N_ab N_ab + N_ab N_ba),
    2 dS_a/dc_b = 2 G (delta_ab - 1/3)/(c_a c_b) - 2 t_a delta_ab / c_a^2, equal c: the limit
    (D_aa - D_ab)/2; A_iJkL = delta_ik S_JL + F_iI CC_IJKL F_kK. G: per cell (broadcast over
    the quadrature points); evaluated on all cells at once."""

    def __init__(self, G):
        self.G = np.asarray(G, dtype=float)
        self.x = [np.eye(3), np.zeros(0)]

    def _spectral(self, F):
        Fm = np.moveaxis(F, (0, 1), (-2, -1))
        C = np.einsum("...ki,...kj->...ij", Fm, Fm)
        c, N = np.linalg.eigh(C)
        G = np.broadcast_to(self.G, c.shape[:-1])[..., None]
        h = 0.5 * np.log(c)
        t = 2.0 * G * (h - h.mean(-1, keepdims=True))
        return Fm, c, N, G, t

    def gradient(self, x, **kwargs):
        F, statevars = x[0], x[-1]
        Fm, c, N, G, t = self._spectral(F)
        S = np.einsum("...ia,...a,...ja->...ij", N, t / c, N, optimize=True)
        P = Fm @ S
        return [np.moveaxis(P, (-2, -1), (0, 1)), statevars]

    def hessian(self, x, **kwargs):
        F = x[0]
        Fm, c, N, G, t = self._spectral(F)
        I3 = np.eye(3)
        Sa = t / c
        D = (2.0 * G[..., None] * (I3 - 1.0 / 3.0)) / (c[..., :, None] * c[..., None, :]) \
            - 2.0 * (t / c ** 2)[..., :, None] * I3
        dc = c[..., :, None] - c[..., None, :]
        close = np.abs(dc) <= 1e-9 * np.abs(c[..., :, None])
        lim = 0.5 * (np.diagonal(D, axis1=-2, axis2=-1)[..., :, None] - D)
        g = np.where(close, lim, (Sa[..., :, None] - Sa[..., None, :]) / np.where(close, 1.0, dc))
        shape = c.shape[:-1]
        M = np.einsum("...ia,...jb->...abij", N, N)            # M[a, b] = N_a (x) N_b
        CC = np.zeros(shape + (3, 3, 3, 3))
        for a in range(3):
            for b in range(3):
                Mab = M[..., a, b, :, :]
                if True:
                    CC += D[..., a, b, None, None, None, None] * (
                        M[..., a, a, :, :, None, None] * M[..., b, b, None, None, :, :])
                if a != b:
                    CC += g[..., a, b, None, None, None, None] * (
                        Mab[..., :, :, None, None] * Mab[..., None, None, :, :]
                        + Mab[..., :, :, None, None] * M[..., b, a, None, None, :, :])
        S = np.einsum("...ia,...a,...ja->...ij", N, Sa, N, optimize=True)
        A = np.einsum("...iI,...IJKL,...kK->...iJkL", Fm, CC, Fm, optimize=True)
        A += I3[:, None, :, None] * S[..., None, :, None, :]
        return [np.moveaxis(A, (-4, -3, -2, -1), (0, 1, 2, 3))]


class LogMeanDilatation:
    """felupe item: the mean-dilatation volumetric energy of taichi_skin,
    Pi_vol = sum_cells V U(v / V), U(J) = K/2 (ln J)^2, v = int J dV (exact in u, one J_bar
    per cell, like our kernel). Force: U'(J_bar) int cof F : grad dN dV; tangent:
    U''(J_bar)/V h (x) h + U'(J_bar) int grad dN : d2J/dFdF : grad dN dV, h = int cof F : grad N dV.
    (felupe's own SolidBodyNearlyIncompressible has U = K/2 (J_bar - 1)^2.)"""

    def __init__(self, field, bulk):
        import felupe as fem
        self.fem = fem
        self.field = field
        self.bulk = np.asarray(bulk, dtype=float)
        self.V = self._dV().sum(0)
        self.assemble = SimpleNamespace(vector=self._vector, matrix=self._matrix, multiplier=None)
        self.results = SimpleNamespace(update_statevars=lambda: None)

    def _dV(self):
        """The volume element of the field's integral forms: dV, or 2 pi R dA on an
        axisymmetric field (felupe's IntegralFormAxisymmetric and SolidBody weighting), so
        that V, v and the forms below are all per 2 pi."""
        dV = self.field.region.dV
        if isinstance(self.field[0], self.fem.FieldAxisymmetric):
            dV = 2.0 * np.pi * self.field[0].radius * dV
        return dV

    def _kinematics(self):
        m = self.fem.math
        F = self.field.extract()[0]
        J = m.det(F)
        iFT = m.transpose(m.inv(F))
        Jb = (J * self._dV()).sum(0) / self.V
        lnJ = np.log(Jb)
        dU = self.bulk * lnJ / Jb
        d2U = self.bulk * (1.0 - lnJ) / Jb ** 2
        return F, J, iFT, dU, d2U

    def _vector(self, field=None, parallel=False, **kwargs):
        if field is not None:
            self.field = field
        F, J, iFT, dU, d2U = self._kinematics()
        form = self.fem.IntegralForm(fun=[dU * J * iFT], v=self.field, dV=self.field.region.dV)
        return form.assemble()

    def _matrix(self, field=None, parallel=False, **kwargs):
        if field is not None:
            self.field = field
        m = self.fem.math
        F, J, iFT, dU, d2U = self._kinematics()
        d2J = J * (m.dya(iFT, iFT) - m.cdya_il(iFT, iFT))
        form = self.fem.IntegralForm(fun=[dU * d2J], v=self.field, u=self.field,
                                     dV=self.field.region.dV)
        h = self.fem.IntegralForm(fun=[J * iFT], v=self.field, dV=self.field.region.dV).integrate()[0]
        values = form.integrate()
        values[0] = values[0] + m.dya(h, h) * (d2U / self.V)
        return form.assemble(values=values)


def nested_dissection(node_shape):
    """Geometric nested-dissection order of the nodes of a structured grid (node id
    (i*ny1 + j)*nz1 + k): halves, then the separating plane, recursively. Used to order the
    sparse LU of the felupe peer (SuperLU's own orderings fill 2-4x more on this lattice).
    The ring lattice's node id i*(nz+1) + k is the case ny1 = 1."""
    nx1, ny1, nz1 = node_shape
    out = []

    def ids(lo, hi):
        I, J, K = np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi)], indexing="ij")
        return ((I * ny1 + J) * nz1 + K).ravel()

    def rec(lo, hi):
        sizes = [b - a for a, b in zip(lo, hi)]
        if int(np.prod(sizes)) <= 64 or max(sizes) < 3:
            out.append(ids(lo, hi))
            return
        d = int(np.argmax(sizes))
        mid = (lo[d] + hi[d]) // 2
        hi1, lo2, los, his = list(hi), list(lo), list(lo), list(hi)
        hi1[d], lo2[d], los[d], his[d] = mid, mid + 1, mid, mid + 1
        rec(lo, hi1)
        rec(lo2, hi)
        out.append(ids(los, his))

    rec([0, 0, 0], list(node_shape))
    return np.concatenate(out)


class OrderedLU:
    """solver(A, b) for felupe: SuperLU on the matrix permuted to nested-dissection order,
    without pivoting (symmetric positive definite tangent), counting its time."""

    def __init__(self, lattice, dof1, dim=3):
        nodes = nested_dissection(lattice.node_shape)
        dofs = (dim * nodes[:, None] + np.arange(dim)).ravel()
        pos = -np.ones(dim * lattice.n_nodes, dtype=np.int64)
        pos[np.asarray(dof1)] = np.arange(len(dof1))
        p = pos[dofs]
        self.perm = p[p >= 0]
        self.seconds = 0.0
        self.calls = 0

    def __call__(self, A, b):
        import scipy.sparse.linalg as sla
        t0 = time.time()
        P = self.perm
        Ap = A.tocsr()[P][:, P].tocsc()
        lu = sla.splu(Ap, permc_spec="NATURAL", diag_pivot_thresh=0.0,
                      options=dict(SymmetricMode=True))
        x = np.empty_like(b, dtype=float)
        x[P] = lu.solve(np.asarray(b, dtype=float)[P])
        self.seconds += time.time() - t0
        self.calls += 1
        return x


def _felupe_load_steps(fem, field, items, load, g_top, p0, nsteps, newton, top_node, comp):
    """felupe's Newton-Raphson in nsteps equal load increments of p0 g (the point load on the
    top nodes), converged on the residual of the free dofs relative to the load's norm:
    the steps (iterations, residuals, seconds, top deflection along component comp), the
    final field and the wall time."""
    fnorm = [1.0]

    def check(dx, x, f, xtol, ftol, dof1=None, dof0=None, items=None, **kw):
        r = float(np.linalg.norm(f[dof1]) / fnorm[0])
        return float(np.linalg.norm(dx)), r, r < ftol

    steps, x = [], field
    t_all = time.time()
    for s in range(1, nsteps + 1):
        lam = s / nsteps
        load.update(lam * p0 * g_top)
        fnorm[0] = lam * p0 * float(np.linalg.norm(g_top))
        t0 = time.time()
        res = fem.newtonraphson(x0=x, items=items, check=check, verbose=0, **newton)
        x = res.x
        steps.append(dict(load_fraction=lam, iterations=int(res.iterations),
                          residuals=[float(v) for v in res.fnorms], seconds=time.time() - t0,
                          deflection_m=float(-x[0].values[top_node, comp])))
    return steps, x, time.time() - t_all


def felupe_solve(lattice, E_layers_MPa, p0, law="hencky", nsteps=5, tol=1e-9, a_m=A_MM * 1e-3,
                 nu=NU, maxiter=30):
    """Static large-strain solve of our lattice in felupe: same nodes, hexahedra, boundary
    conditions (lattice.fixed_mask) and consistent dead nodal load (jet.nodal_load), the
    load in `nsteps` equal increments. law: "hencky" (our law, user material + our
    mean-dilatation volumetric item) or "neo-hooke" (felupe's NeoHooke with felupe's
    SolidBodyNearlyIncompressible, U = K/2 (J - 1)^2). Returns the top-centre deflection per
    increment, Newton iterations and timings."""
    if lattice.geometry == "axisymmetric":
        return felupe_solve_ring(lattice, E_layers_MPa, p0, law, nsteps, tol, a_m, nu, maxiter)
    import felupe as fem
    E = np.array([E_layers_MPa[n] for n in LAYERS]) * 1e6
    G, K = E / (2 * (1 + nu)), E / (3 * (1 - 2 * nu))
    lay = lattice.cell_layer_id
    t_setup = time.time()
    mesh = fem.Mesh(lattice.points, lattice.hexes, "hexahedron")
    region = fem.RegionHexahedron(mesh)
    field = fem.FieldContainer([fem.Field(region, dim=3)])
    if law == "hencky":
        items = [fem.SolidBody(HenckyIsochoric(G[lay]), field), LogMeanDilatation(field, K[lay])]
    elif law == "neo-hooke":
        nh = fem.NeoHooke(mu=G[lay])
        nh.chunksize = None                     # per-cell parameters: evaluate all cells at once
        items = [fem.SolidBodyNearlyIncompressible(nh, field, bulk=K[lay])]
    else:
        raise ValueError(law)
    bounds = {"fixed": fem.Boundary(field[0], mask=lattice.fixed_mask())}
    dof0, dof1 = fem.dof.partition(field, bounds)
    ext0 = fem.dof.apply(field, bounds, dof0)
    g = jet.nodal_load(lattice, a_m)
    top = np.flatnonzero(np.abs(g[:, 2]) > 0)
    load = fem.PointLoad(field, points=top, values=np.zeros((top.size, 3)))
    items.append(load)
    solver = OrderedLU(lattice, dof1)
    t_setup = time.time() - t_setup
    steps, x, wall = _felupe_load_steps(fem, field, items, load, g[top], p0, nsteps,
                                        dict(dof1=dof1, dof0=dof0, ext0=ext0, tol=tol,
                                             solver=solver, maxiter=maxiter),
                                        lattice.top_node, 2)
    its = sum(s["iterations"] for s in steps)
    import felupe
    return dict(law=law, p0_Pa=p0, nsteps=nsteps, deflection_m=steps[-1]["deflection_m"],
                steps=steps, newton_iterations=its, wall_s=wall, setup_s=t_setup,
                s_per_newton_iteration=wall / its, s_per_step=wall / nsteps,
                linear_solve_s=solver.seconds, felupe_version=felupe.__version__)


RING_TO_FELUPE = [2, 0]        # felupe's axisymmetric components (axial, radial) = our (z, r)


def felupe_ring_mesh(lattice):
    """felupe's axisymmetric mesh of a RingLattice: points (z, r) (felupe: coordinate 1
    axial, 2 radial), our counter-clockwise (r, z) quads reversed to stay counter-clockwise
    in (z, r) (swapping the axes is a reflection); cell ids unchanged."""
    import felupe as fem
    pts = lattice.points[:, RING_TO_FELUPE]
    return fem.Mesh(np.ascontiguousarray(pts), lattice.cells[:, [0, 3, 2, 1]].copy(), "quad")


def felupe_solve_ring(lattice, E_layers_MPa, p0, law="hencky", nsteps=5, tol=1e-9,
                      a_m=A_MM * 1e-3, nu=NU, maxiter=30):
    """felupe_solve on the ring lattice: felupe's FieldAxisymmetric on the same quads
    (RegionQuad, 2x2 Gauss points; F in felupe's (axial, radial, hoop) frame, F_33 =
    1 + u_r/R), the same fixed dofs (fixed_mask's u_z, u_r columns), the consistent dead
    load jet.nodal_load (per radian) times 2 pi, since felupe's axisymmetric forms integrate
    over dV = 2 pi R dA (LogMeanDilatation uses the same weighting for V and v)."""
    import felupe as fem
    E = np.array([E_layers_MPa[n] for n in LAYERS]) * 1e6
    G, K = E / (2 * (1 + nu)), E / (3 * (1 - 2 * nu))
    lay = lattice.cell_layer_id
    t_setup = time.time()
    region = fem.RegionQuad(felupe_ring_mesh(lattice))
    field = fem.FieldContainer([fem.FieldAxisymmetric(region, dim=2)])
    if law == "hencky":
        items = [fem.SolidBody(HenckyIsochoric(G[lay]), field), LogMeanDilatation(field, K[lay])]
    elif law == "neo-hooke":
        nh = fem.NeoHooke(mu=G[lay])
        nh.chunksize = None
        items = [fem.SolidBodyNearlyIncompressible(nh, field, bulk=K[lay])]
    else:
        raise ValueError(law)
    mask = lattice.fixed_mask()[:, RING_TO_FELUPE]
    bounds = {"fixed": fem.Boundary(field[0], mask=mask)}
    dof0, dof1 = fem.dof.partition(field, bounds)
    ext0 = fem.dof.apply(field, bounds, dof0)
    g = 2.0 * np.pi * jet.nodal_load(lattice, a_m)[:, RING_TO_FELUPE]     # per 2 pi
    top = np.flatnonzero(np.abs(g).sum(1) > 0)
    load = fem.PointLoad(field, points=top, values=np.zeros((top.size, 2)))
    items.append(load)
    solver = OrderedLU(lattice, dof1, dim=2)
    t_setup = time.time() - t_setup
    steps, x, wall = _felupe_load_steps(fem, field, items, load, g[top], p0, nsteps,
                                        dict(dof1=dof1, dof0=dof0, ext0=ext0, tol=tol,
                                             solver=solver, maxiter=maxiter),
                                        lattice.top_node, 0)
    its = sum(s["iterations"] for s in steps)
    u = np.zeros((lattice.n_nodes, 3))
    u[:, RING_TO_FELUPE] = x[0].values
    return dict(law=law, p0_Pa=p0, nsteps=nsteps, deflection_m=steps[-1]["deflection_m"],
                steps=steps, newton_iterations=its, wall_s=wall, setup_s=t_setup,
                s_per_newton_iteration=wall / its, s_per_step=wall / nsteps,
                linear_solve_s=solver.seconds, felupe_version=fem.__version__, u_m=u)


def ours_static(preset_or_spec, members: dict, kinematics="large", p0=P0, nsteps=5, extra=None):
    """Our static solves of several relaxed parameter sets (ensemble members) on one lattice."""
    spec = {"lattice.preset": preset_or_spec} if isinstance(preset_or_spec, str) else preset_or_spec
    names = list(members)
    base = {**spec, **static_schedule(nsteps), "solver.kinematics": kinematics,
            "jet.peak_pressure_Pa": p0, **(extra or {}), **members[names[0]]}
    sc = scene(base)
    t0 = time.time()
    sim = simulation(sc, [members[n] for n in names])
    setup = time.time() - t0
    res, wall = run_sim(sim)
    its = np.array([r.iterations[1:] for r in res])
    return sim, {n: dict(deflection_m=float(r.deflection_m[-1]),
                         history_m=r.deflection_m.tolist(), dr_iterations=r.iterations.tolist())
                 for n, r in zip(names, res)}, dict(
        lattice=sim.lattice.describe(), dofs=sim.lattice.n_dofs, members=len(names), steps=nsteps,
        wall_s=wall, setup_s=setup, s_per_step=wall / nsteps,
        s_per_dr_iteration=wall / max(int(its.max(axis=0).sum()), 1),
        mean_dr_iterations=float(its.mean()))


SMALL_LOAD = 100.0      # the small-load limit p0/100: strains ~1e-3, round-off still < 1e-7
SMALL_LOAD_SOLVER = {"solver.tolerance": 1e-7, "solver.residual_floor_N": 1e-14}


def part_c_felupe(lattices):
    """Same lattice in felupe and in taichi_skin: relaxed young and elderly, large strain,
    dead load 7277 Pa; and the small-load limit (p0 / SMALL_LOAD) where the laws coincide."""
    from taichi_skin.lattice import build_lattice
    out = dict(lattices=[])
    for spec_name, spec in lattices:
        ent = dict(name=spec_name)
        mem = {s: subject_moduli(s, relaxed=True) for s in SUBJECTS}
        sim, ours_L, tim_L = ours_static(spec, mem, "large", P0, 5)
        lat = sim.lattice
        ent.update(lattice=lat.describe(), dofs=lat.n_dofs, ours_large=ours_L, ours_large_timing=tim_L)
        del sim
        _, ours_s, tim_s = ours_static(spec, mem, "small", P0, 1)
        ent.update(ours_small=ours_s, ours_small_timing=tim_s)
        _, ours_l, tim_l = ours_static(spec, mem, "large", P0 / SMALL_LOAD, 1, SMALL_LOAD_SOLVER)
        ent.update(ours_large_smallload=ours_l)
        ent["felupe"] = {}
        for s in SUBJECTS:
            E = SUBJECTS[s]["E"]
            for law in ("hencky", "neo-hooke"):
                try:
                    r = felupe_solve(lat, E, P0, law, nsteps=5)
                except Exception as exc:           # felupe's Newton: retry in finer increments
                    log(f"  (c) {spec_name} {s} felupe {law}: {type(exc).__name__} in 5 "
                        "increments; retrying in 20")
                    r = felupe_solve(lat, E, P0, law, nsteps=20, maxiter=60)
                rs = felupe_solve(lat, E, P0 / SMALL_LOAD, law, nsteps=1, tol=1e-7)
                ent["felupe"][f"{s}/{law}"] = dict(full=r, small_load=rs)
                log(f"  (c) {spec_name} {s} felupe {law}: {1e3 * r['deflection_m']:.5f} mm "
                    f"(ours {1e3 * ours_L[s]['deflection_m']:.5f} mm), "
                    f"{r['s_per_newton_iteration']:.2f} s per Newton iteration, "
                    f"{r['newton_iterations']} iterations in 5 increments")
        out["lattices"].append(ent)
    return out


def reference_dir():
    for p in (os.environ.get("TAICHI_SKIN_REFERENCE"), ROOT / "taichi_skin" / "data" / "reference",
              ROOT / "shared" / "reference",
              ROOT.parent / "shared" / "reference"):
        if p and (Path(p) / "felupe_axisym_young_dwell_1s.csv").is_file():
            return Path(p)
    return None


def read_reference(name):
    d = reference_dir()
    if d is None:
        return None
    rows = list(csv.DictReader(open(d / f"felupe_axisym_{name}.csv")))
    return dict(t=np.array([float(r["time_s"]) for r in rows]),
                d_mm=np.array([float(r["deflection_mm"]) for r in rows]),
                phase=[r["phase"] for r in rows])


def reference_overrides(preset, dwell, eta_v=ETA_V_ISOCHORIC):
    """The reference's protocol: pressure ramp linear in time to 7277 Pa over 9.1 s, dwell,
    free return to 3600 s; no volumetric Maxwell stress (tau_v -> 0); dead load (ours)."""
    return {"lattice.preset": preset, "schedule.ramp_shape": "linear_pressure",
            "jet.peak_pressure_Pa": P0, "schedule.ramp_s": 9.1, "schedule.dwell_s": dwell,
            "schedule.return_s": 3600.0, "schedule.adaptive": True,
            **subject_moduli("young", eta_v=eta_v)}


def curve_rms(t_ref, d_ref, t, d, t_max=None, phase=None):
    """RMS of (ours - reference) on the reference's times (ours interpolated), and its max.
    The reference's "unload" rows (felupe's sub-increments of the instantaneous release, all
    at the release time) are a load path, not a time history: left out."""
    k = np.ones_like(t_ref, dtype=bool) if t_max is None else t_ref <= t_max
    if phase is not None:
        k &= np.array([p != "unload" for p in phase])
    diff = np.interp(t_ref[k], t, d) - d_ref[k]
    return float(np.sqrt(np.mean(diff ** 2))), float(np.max(np.abs(diff)))


def reference_metrics(row, ref):
    """Our stored curve (row t, d_mm) against the reference: RMS, max |diff|, to 60 s after
    the release, relative max deflection (recomputed from the stored curves by --doc-only)."""
    t, d_mm = np.asarray(row["t"]), np.asarray(row["d_mm"])
    rms, mx = curve_rms(ref["t"], ref["d_mm"], t, d_mm, phase=ref["phase"])
    rms60, _ = curve_rms(ref["t"], ref["d_mm"], t, d_mm, 9.1 + row["dwell_s"] + 60, ref["phase"])
    row.update(ref_max_mm=float(ref["d_mm"].max()), rms_mm=rms, max_abs_diff_mm=mx,
               rms_to_60s_after_release_mm=rms60, max_rel=float(d_mm.max() / ref["d_mm"].max() - 1))


def refresh_reference_metrics(R):
    rows = (R.get("c", {}).get("reference", {}).get("rows", [])
            + R.get("f", {}).get("reference", {}).get("rows", []))
    for row in rows:
        ref = read_reference(f"{row['subject']}_dwell_{row['dwell_s']:g}s")
        if ref is not None and "t" in row:
            reference_metrics(row, ref)


def part_c_reference(presets, dwells=(1.0, 100.0), variants=("isochoric", "K1 unrelaxed")):
    if reference_dir() is None:
        log("  (c) reference curves not found (set TAICHI_SKIN_REFERENCE): skipped")
        return dict(skipped="reference curves not found")
    rows = []
    for preset in presets:
        for dwell in dwells:
            for var in variants:
                if var != "isochoric" and dwell != 1.0:
                    continue
                eta_v = ETA_V_ISOCHORIC if var == "isochoric" else math.inf
                sc = scene(reference_overrides(preset, dwell, eta_v))
                mem = [subject_moduli(s, eta_v=eta_v) for s in SUBJECTS]
                t0 = time.time()
                sim = simulation(sc, mem)
                res, wall = run_sim(sim)
                for s, r in zip(SUBJECTS, res):
                    name = f"{s}_dwell_{dwell:g}s"
                    ref = read_reference(name)
                    d_mm = r.deflection_m * 1e3
                    row = dict(preset=preset, lattice=sim.lattice.describe(), subject=s, dwell_s=dwell,
                               variant=var, max_mm=float(d_mm.max()), wall_s=wall,
                               steps=int(len(r.time_s) - 1), t=r.time_s.tolist(), d_mm=d_mm.tolist())
                    if ref is not None:
                        reference_metrics(row, ref)
                    rows.append(row)
                    log(f"  (c) ref {preset} {name} {var}: max {row['max_mm']:.4f} mm "
                        f"(reference {row.get('ref_max_mm', float('nan')):.4f}), "
                        f"rms {row.get('rms_mm', float('nan')):.4f} mm, {wall:.0f} s")
                del sim
    return dict(rows=rows, reference=str(reference_dir()))


# ------------------------------------------------------------ (d) SC, large deflection

def part_d(preset="standard"):
    mem = {"with SC": subject_moduli("young", relaxed=True),
           "SC = VE": {**subject_moduli("young", relaxed=True),
                       "layers.SC.E_inf_MPa": YOUNG["E"]["VE"]}}
    out = dict(preset=preset, values={})
    for kin, nsteps in (("small", 1), ("large", 5)):
        sim, vals, tim = ours_static(preset, mem, kin, P0, nsteps)
        out["lattice"] = sim.lattice.describe()
        del sim
        for k, v in vals.items():
            out["values"][f"{kin}/{k}"] = v["deflection_m"]
        out[f"timing_{kin}"] = tim
    E_no = dict(YOUNG["E"], SC=YOUNG["E"]["VE"])
    out["analytic_small"] = {
        "with SC": analytic.central_deflection(P0, A_MM * 1e-3, analytic.skin_layers(
            [YOUNG["E"][n] for n in LAYERS])),
        "SC = VE": analytic.central_deflection(P0, A_MM * 1e-3, analytic.skin_layers(
            [E_no[n] for n in LAYERS]))}
    v = out["values"]
    log("  (d) " + ", ".join(f"{k} {1e3 * x:.4f} mm" for k, x in v.items()))
    return out


# ------------------------------------------------------------- (e) lattice convergence

def part_e(presets=("coarse", "standard", "fine"), protocol="in vivo"):
    rows = []
    for p in presets:
        if protocol == "in vivo":
            sc = scene({"lattice.preset": p})
        else:
            sc = scene({"lattice.preset": p, **static_schedule(5), **subject_moduli("young", True),
                        "jet.peak_pressure_Pa": P0})
        t0 = time.time()
        sim = simulation(sc)
        setup = time.time() - t0
        res, wall = run_sim(sim)
        r = res[0]
        area = hysteresis_area(r.deflection_m, -r.probe_szz_Pa[:, 0])
        rows.append(dict(preset=p, lattice=sim.lattice.describe(), cells=sim.lattice.n_cells,
                         dofs=sim.lattice.n_dofs, max_mm=float(r.deflection_m.max() * 1e3),
                         hysteresis_top_Pa_m=float(area), steps=int(len(r.time_s) - 1),
                         dr_iterations=int(np.sum(r.iterations)), wall_s=wall, setup_s=setup))
        log(f"  (e) {p}: {rows[-1]['lattice']} max {rows[-1]['max_mm']:.5f} mm, "
            f"hysteresis {area:.5f} Pa m, {wall:.0f} s")
        del sim
    return convergence(rows, protocol)


def convergence(rows, protocol):
    """Observed order and Richardson extrapolation of (e) from its rows (coarse to fine)."""
    out = dict(rows=rows, protocol=protocol)
    if len(rows) >= 3:
        h = np.array([r["cells"] ** (-1.0 / 3.0) for r in rows])
        for key in ("max_mm", "hysteresis_top_Pa_m"):
            f = np.array([r[key] for r in rows])
            p = order_unequal(h, f)
            out[f"order_{key}"] = p
            pe = p if np.isfinite(p) and 0.5 <= p <= 4 else 2.0
            out[f"extrapolated_{key}"] = float(f[-1] + (f[-1] - f[-2]) / ((h[-2] / h[-1]) ** pe - 1))
            out[f"order_used_{key}"] = pe
            out[f"extrapolated_p2_{key}"] = float(f[-1] + (f[-1] - f[-2]) / ((h[-2] / h[-1]) ** 2 - 1))
        ext = out["extrapolated_max_mm"]
        out["standard_rel_to_extrapolated"] = next(
            (r["max_mm"] / ext - 1 for r in rows if r["preset"] == "standard"), None)
    return out


def merge_e(R, other):
    """R with the (e) rows of `other` (same protocol) added, a preset in both taken from
    `other`; rows ordered coarse to fine and the summary recomputed."""
    order = ("tiny", "coarse", "standard", "fine")
    for key in ("e", "e_static"):
        if key not in other:
            continue
        mine = R.get(key, {"rows": [], "protocol": other[key]["protocol"]})
        if mine["protocol"] != other[key]["protocol"]:
            raise SystemExit(f"--merge-e: protocol {other[key]['protocol']!r} against "
                             f"{mine['protocol']!r} in {key}")
        rows = {r["preset"]: r for r in mine["rows"]}
        rows.update({r["preset"]: r for r in other[key]["rows"]})
        R[key] = convergence(sorted(rows.values(), key=lambda r: order.index(r["preset"])
                                    if r["preset"] in order else 99), mine["protocol"])
        R[key]["merged"] = True
    return R


def order_unequal(h, f):
    """Observed order p of f(h) = f0 + C h^p from three (h, f) with unequal ratios:
    solve (f1 - f2)/(f2 - f3) = (h1^p - h2^p)/(h2^p - h3^p) by bisection on p in [0.2, 6]."""
    d1, d2 = f[0] - f[1], f[1] - f[2]
    if d2 == 0 or d1 / d2 <= 0:
        return float("nan")
    target = d1 / d2

    def ratio(p):
        return (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p)

    lo, hi = 0.2, 6.0
    if not (min(ratio(lo), ratio(hi)) <= target <= max(ratio(lo), ratio(hi))):
        return float("nan")
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if (ratio(mid) - target) * (ratio(lo) - target) > 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


# --------------------------------------------------------- (f) the axisymmetric lattice

AXI = {"rev.geometry": "axisymmetric"}
F_FELUPE_TOL = 1e-7     # felupe's Newton on the ring: the f64 round-off floor of the relative
#                         residual sits at 3e-9 - 2e-8 (5 um SC cells beside 0.1-2 mm cells)


def part_f_slab(levels=(1, 2, 3, 4, 5), widths=(15.0, 45.0)):
    """(a) on the ring lattice: the homogeneous slab of part (a), family(level, width) with
    rev.geometry = "axisymmetric" (the same r-z nodes as the quarter's x-z nodes)."""
    return part_a(list(levels), widths, AXI, "(f)")


def _compare_static(spec, mem, nsteps):
    out = {}
    for geo in ("quarter", "axisymmetric"):
        sim, vals, tim = ours_static({**spec, "rev.geometry": geo}, mem, "large", P0, nsteps)
        out[geo] = dict(lattice=sim.lattice.describe(), dofs=sim.lattice.n_dofs,
                        wall_s=tim["wall_s"], mean_dr_iterations=tim["mean_dr_iterations"],
                        **{s: vals[s]["deflection_m"] for s in mem})
        del sim
    return out


def _compare_invivo(spec, subject="young"):
    out = {}
    for geo in ("quarter", "axisymmetric"):
        sc = taichi_skin.load_scene(str(ROOT / "scenes" / f"{subject}_in_vivo.toml"),
                                    {**spec, "rev.geometry": geo})
        sim = simulation(sc)
        res, wall = run_sim(sim)
        r = res[0]
        rel = sc.schedule.ramp_s + sc.schedule.dwell_s
        out[geo] = dict(lattice=sim.lattice.describe(), dofs=sim.lattice.n_dofs, wall_s=wall,
                        steps=int(len(r.time_s) - 1),
                        max_m=float(r.deflection_m.max()),
                        release_m=float(np.interp(rel, r.time_s, r.deflection_m)),
                        end_m=float(r.deflection_m[-1]),
                        hysteresis_top_Pa_m=float(hysteresis_area(r.deflection_m, -r.probe_szz_Pa[:, 0])))
        del sim
    return out


def part_f_compare(levels=(1, 2), widths=(15.0, 45.0), invivo_levels=(1,), nsteps=5,
                   invivo_subjects=("young", "elderly")):
    """The quarter box against the ring lattice on the same r-z nodes (family(level, width)
    with rev.geometry quarter / axisymmetric): relaxed static young and elderly (large
    strain, 7277 Pa in nsteps increments) and the in vivo protocols. In the 45 mm
    domain the lateral boundary hardly matters, so (difference at 15 mm) - (difference at
    45 mm) is the share of box against cylinder, the 45 mm difference the share of the
    discretisation (the quarter's cells away from the x axis against exact rings)."""
    mem = {s: subject_moduli(s, relaxed=True) for s in SUBJECTS}
    rows = []
    for w in widths:
        for lev in levels:
            c = _compare_static(family(lev, w), mem, nsteps)
            rows.append(dict(level=lev, width_mm=w, protocol="relaxed static", **c))
            log(f"  (f) quarter/ring level {lev} {w:g} mm static: " + ", ".join(
                f"{s} {1e3 * c['quarter'][s]:.5f} / {1e3 * c['axisymmetric'][s]:.5f} mm "
                f"({100 * (c['axisymmetric'][s] / c['quarter'][s] - 1):+.3f} %)" for s in mem)
                + f"; {c['quarter']['wall_s']:.0f} s / {c['axisymmetric']['wall_s']:.0f} s")
        for lev, subject in ((lev, s) for lev in invivo_levels for s in invivo_subjects):
            c = _compare_invivo(family(lev, w), subject)
            rows.append(dict(level=lev, width_mm=w, protocol="in vivo", subject=subject, **c))
            log(f"  (f) quarter/ring level {lev} {w:g} mm {subject} in vivo: max "
                f"{1e3 * c['quarter']['max_m']:.5f} / {1e3 * c['axisymmetric']['max_m']:.5f} mm "
                f"({100 * (c['axisymmetric']['max_m'] / c['quarter']['max_m'] - 1):+.3f} %); "
                f"{c['quarter']['wall_s']:.0f} s / {c['axisymmetric']['wall_s']:.0f} s")
    return dict(rows=rows, levels=list(levels), widths=list(widths), nsteps=nsteps,
                invivo_levels=list(invivo_levels), invivo_subjects=list(invivo_subjects))


def compare_quantities(row):
    """(name, quarter value, ring value) of one comparison row (not the deflection at the
    end of the return: about 0 on both, its ratio is noise)."""
    if row["protocol"] == "in vivo":
        s = row.get("subject", "young")
        return [(f"{s} {k}", row["quarter"][f"{k}_m"], row["axisymmetric"][f"{k}_m"])
                for k in ("max", "release")] + [
            (f"{s} hysteresis", row["quarter"]["hysteresis_top_Pa_m"],
             row["axisymmetric"]["hysteresis_top_Pa_m"])]
    return [(s, row["quarter"][s], row["axisymmetric"][s]) for s in SUBJECTS]


def part_f_felupe(presets=("axi_coarse", "axi_converged")):
    """part_c_felupe on ring lattices: felupe's FieldAxisymmetric on the same quads, the
    same fixed dofs and dead load, our law (Hencky user material + our mean dilatation)
    and felupe's stock NeoHooke; the small-load limit; timings of both codes."""
    out = dict(lattices=[], felupe_tol=F_FELUPE_TOL)
    mem = {s: subject_moduli(s, relaxed=True) for s in SUBJECTS}
    for p in presets:
        sim, ours_L, tim_L = ours_static(p, mem, "large", P0, 5)
        lat = sim.lattice
        del sim
        ent = dict(name=p, lattice=lat.describe(), dofs=2 * lat.n_nodes, ours_large=ours_L,
                   ours_large_timing=tim_L)
        _, ent["ours_small"], _ = ours_static(p, mem, "small", P0, 1)
        _, ent["ours_large_smallload"], _ = ours_static(p, mem, "large", P0 / SMALL_LOAD, 1,
                                                        SMALL_LOAD_SOLVER)
        ent["felupe"] = {}
        for s in SUBJECTS:
            E = SUBJECTS[s]["E"]
            for law in ("hencky", "neo-hooke"):
                r = felupe_solve(lat, E, P0, law, nsteps=5, tol=F_FELUPE_TOL)
                rs = felupe_solve(lat, E, P0 / SMALL_LOAD, law, nsteps=1, tol=F_FELUPE_TOL)
                r.pop("u_m", None)
                rs.pop("u_m", None)
                ent["felupe"][f"{s}/{law}"] = dict(full=r, small_load=rs)
                log(f"  (f) felupe {p} {s} {law}: {1e3 * r['deflection_m']:.6f} mm (ours "
                    f"{1e3 * ours_L[s]['deflection_m']:.6f} mm, "
                    f"{100 * (ours_L[s]['deflection_m'] / r['deflection_m'] - 1):+.2e} %), "
                    f"{r['newton_iterations']} Newton iterations, {r['s_per_step']:.2f} s/step")
        out["lattices"].append(ent)
    return out


def part_f(quick=False, previous=None, save=None):
    """Part (f) in stages (felupe, slab, the quarter against the ring, reference curves);
    `save(f)` is called after each stage (results.json and section (f) written), and a stage
    already in `previous` (an interrupted run of the same mode) is kept, not rerun."""
    t0 = time.time()
    prev = previous if previous and previous.get("meta", {}).get("mode") == (
        "quick" if quick else "full") else {}
    out = {k: v for k, v in prev.items() if k != "meta"}
    stages = [
        ("felupe", "felupe axisymmetric on the same ring lattice", lambda: part_f_felupe(
            ("axi_coarse",) if quick else ("axi_coarse", "axi_converged"))),
        ("slab", "slab closed form on the ring lattice", lambda: part_f_slab(
            (1, 2, 3) if quick else (1, 2, 3, 4, 5))),
        ("compare", "quarter against ring", lambda: part_f_compare(
            (1,) if quick else (1, 2), nsteps=3)),
        ("reference", "against the felupe axisymmetric reference curves", lambda: part_c_reference(
            ["axi_coarse"] if quick else ["axi_coarse", "axi_converged"]))]
    import taichi
    for key, what, fn in stages:
        if key in out:
            log(f"(f) {what}: kept from the previous run")
            continue
        log(f"(f) {what}")
        ts = time.time()
        out[key] = fn()
        out.setdefault("stage_s", {})[key] = time.time() - ts
        out["meta"] = dict(date=time.strftime("%Y-%m-%d %H:%M"), mode="quick" if quick else "full",
                           wall_s=sum(out["stage_s"].values()), commit=_git_commit(),
                           machine=f"{platform.node()} {os.cpu_count()} cpus, python "
                                   f"{platform.python_version()}, taichi {taichi.__version__}")
        if save is not None:
            save(out)
    return out


def _git_commit():
    import subprocess
    try:
        if os.environ.get("TAICHI_SKIN_SOLVER_COMMIT"):      # a run on a copy of the tree
            return os.environ["TAICHI_SKIN_SOLVER_COMMIT"]
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "taichi_skin"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return head + (" (taichi_skin modified)" if dirty else "") if head else "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


# ------------------------------------------------------------------- output helpers

_LOG = []


def log(msg):
    print(msg, flush=True)
    _LOG.append(msg)


def write_csv(path, header, rows):
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


def md_table(header, rows):
    def fmt(x):
        if isinstance(x, float):
            if not np.isfinite(x):
                return "n/a"
            return f"{x:.4g}" if abs(x) < 1e4 else f"{x:.3e}"
        return str(x)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


def slab_table(a, width_name):
    rows = []
    for r in a["rows"]:
        rows.append([r["level"], f"{r['width_mm']:g}", r["lattice"], round(r["w0_m"] * 1e6, 5),
                     round(r["w0_analytic_m"] * 1e6, 5), round(100 * r["rel_error"], 4),
                     r["dr_iterations"], round(r["wall_s"], 1)])
    return (["level", width_name, "lattice", "w(0) lattice (um)", "w(0) closed form (um)",
             "error (%)", "DR iterations", "run (s)"], rows)


def felupe_tables(F):
    """The felupe comparison and timing tables of (c) / (f) from part_c_felupe's dict."""
    rows = []
    for ent in F["lattices"]:
        for s in SUBJECTS:
            ours = ent["ours_large"][s]["deflection_m"]
            ours_sl = ent["ours_large_smallload"][s]["deflection_m"] * SMALL_LOAD
            small = ent["ours_small"][s]["deflection_m"]
            for law in ("hencky", "neo-hooke"):
                f = ent["felupe"][f"{s}/{law}"]
                rows.append([ent["name"], s, law, round(1e3 * f["full"]["deflection_m"], 5),
                             round(1e3 * ours, 5),
                             round(100 * (ours / f["full"]["deflection_m"] - 1), 4),
                             round(1e3 * f["small_load"]["deflection_m"] * SMALL_LOAD, 5),
                             round(1e3 * ours_sl, 5), round(1e3 * small, 5),
                             round(100 * (ours_sl / (f["small_load"]["deflection_m"] * SMALL_LOAD) - 1), 4)])
    felupe_t = (["lattice", "set", "felupe law", "felupe (mm)", "ours (mm)", "ours/felupe - 1 (%)",
                 "felupe p0/100 x100 (mm)", "ours large p0/100 x100 (mm)",
                 "ours small strain (mm)", "small-load diff (%)"], rows)
    rows = []
    for ent in F["lattices"]:
        f = ent["felupe"]["young/hencky"]["full"]
        fn = ent["felupe"]["young/neo-hooke"]["full"]
        t = ent["ours_large_timing"]
        rows.append([ent["name"], ent["dofs"], round(f["s_per_newton_iteration"], 2),
                     round(f["s_per_step"], 2), round(fn["s_per_newton_iteration"], 2),
                     round(f["linear_solve_s"] / f["newton_iterations"], 2),
                     round(t["s_per_step"], 2), round(t["s_per_step"] / t["members"], 2),
                     round(t["mean_dr_iterations"], 1), round(1e3 * t["s_per_dr_iteration"], 1)])
    timing_t = (["lattice", "dofs", "felupe Hencky s/Newton it", "felupe Hencky s/load step",
                 "felupe NH s/Newton it", "of which LU s/it", "ours s/step (2 members)",
                 "ours s/step per member", "ours DR it/step", "ours ms/DR it"], rows)
    return felupe_t, timing_t


def reference_table(ref_rows):
    rows = [[r["preset"], r["subject"], f"{r['dwell_s']:g}", r["variant"], round(r["max_mm"], 4),
             round(r.get("ref_max_mm", float("nan")), 4), round(100 * r.get("max_rel", float("nan")), 2),
             round(r.get("rms_mm", float("nan")), 4), round(r.get("rms_to_60s_after_release_mm", float("nan")), 4),
             round(r.get("max_abs_diff_mm", float("nan")), 4), r["steps"], round(r["wall_s"], 0)]
            for r in ref_rows]
    return (["lattice", "set", "dwell (s)", "Maxwell volumetric", "max ours (mm)",
             "max reference (mm)", "max diff (%)", "RMS diff (mm)", "RMS to release+60 s (mm)",
             "max abs diff (mm)", "steps", "run (s, 2 members)"], rows)


def tables(R):
    """All tables as (name, header, rows) from the results dict (also used for the doc)."""
    T = {}
    if "a" in R:
        T["a"] = slab_table(R["a"], "box half-width (mm)")
    if "b" in R:
        b = R["b"]
        rows = [[c["name"], c["ratio"], c["tau_s"], round(c["tau_ret_s"], 4),
                 round(100 * c["max_rel_error"]["ramp"], 4), round(100 * c["max_rel_error"]["dwell"], 4),
                 round(100 * c["max_rel_error"]["return"], 4)] for c in b["cases"]]
        T["b"] = (["case", "E1/E_inf", "tau_d (s)", "creep time (s)", "max error ramp (%)",
                   "max error dwell (%)", "max error return (%)"], rows)
    if "c" in R and "felupe" in R["c"]:
        T["c_felupe"], T["c_timing"] = felupe_tables(R["c"]["felupe"])
    if "c" in R and "reference" in R["c"] and "rows" in R["c"]["reference"]:
        T["c_reference"] = reference_table(R["c"]["reference"]["rows"])
    if "d" in R:
        d = R["d"]
        v = d["values"]
        an = d["analytic_small"]
        rows = [[k, round(1e3 * v[f"small/{k}"], 4), round(1e3 * v[f"large/{k}"], 4),
                 round(100 * (v[f"large/{k}"] / v[f"small/{k}"] - 1), 2), round(1e3 * an[k], 4)]
                for k in ("with SC", "SC = VE")]
        rows.append(["SC effect (with/without - 1, %)",
                     round(100 * (v["small/with SC"] / v["small/SC = VE"] - 1), 2),
                     round(100 * (v["large/with SC"] / v["large/SC = VE"] - 1), 2), "",
                     round(100 * (an["with SC"] / an["SC = VE"] - 1), 2)])
        T["d"] = (["young, relaxed, 7277 Pa", "small strain (mm)", "large strain (mm)",
                   "large/small - 1 (%)", "closed form, laterally infinite (mm)"], rows)
    for key in ("e", "e_static"):
        if key not in R:
            continue
        e = R[key]
        rows = [[r["preset"], r["lattice"], round(r["max_mm"], 5), round(r["hysteresis_top_Pa_m"], 5),
                 r["steps"], r["dr_iterations"], round(r["wall_s"], 0)] for r in e["rows"]]
        if "extrapolated_max_mm" in e:
            rows.append(["Richardson", f"p = {e['order_used_max_mm']:.2f} / {e['order_used_hysteresis_top_Pa_m']:.2f}",
                         round(e["extrapolated_max_mm"], 5), round(e["extrapolated_hysteresis_top_Pa_m"], 5),
                         "", "", ""])
            rows.append(["Richardson p = 2", "", round(e["extrapolated_p2_max_mm"], 5),
                         round(e["extrapolated_p2_hysteresis_top_Pa_m"], 5), "", "", ""])
        T[key] = (["lattice", "size", "max deflection (mm)", "hysteresis top probe (Pa m)", "steps",
                   "DR iterations", "run (s)"], rows)
    if "f" in R:
        T.update(tables_f(R["f"]))
    return T


def tables_f(f):
    T = {}
    if "slab" in f:
        T["f_slab"] = slab_table(f["slab"], "cylinder radius (mm)")
    if "compare" in f:
        rows, share = [], []
        for row in f["compare"]["rows"]:
            for name, q, a in compare_quantities(row):
                unit = 1.0 if "hysteresis" in name else 1e3
                rows.append([row["level"], f"{row['width_mm']:g}", row["protocol"], name,
                             round(unit * q, 5), round(unit * a, 5), round(100 * (a / q - 1), 3),
                             f"{row['quarter']['wall_s']:.0f} / {row['axisymmetric']['wall_s']:.0f}"])
        T["f_compare"] = (["level", "domain (mm)", "protocol", "quantity", "quarter (mm; Pa m)",
                           "ring (mm; Pa m)", "ring/quarter - 1 (%)", "run quarter / ring (s)"], rows)
        w0, w1 = f["compare"]["widths"][0], f["compare"]["widths"][-1]
        for row in f["compare"]["rows"]:
            if row["width_mm"] != w0:
                continue
            wide = next((r for r in f["compare"]["rows"] if r["width_mm"] == w1
                         and r["level"] == row["level"] and r["protocol"] == row["protocol"]
                         and r.get("subject", "young") == row.get("subject", "young")), None)
            if wide is None:
                continue
            for (name, q, a), (_, qw, aw) in zip(compare_quantities(row), compare_quantities(wide)):
                d0, d1 = a / q - 1, aw / qw - 1
                share.append([row["level"], row["protocol"], name, round(100 * d0, 3),
                              round(100 * d1, 3), round(100 * (d0 - d1), 3),
                              round(100 * (q / qw - 1), 3), round(100 * (a / aw - 1), 3)])
        T["f_share"] = (["level", "protocol", "quantity", f"ring/quarter - 1 at {w0:g} mm (%)",
                         f"at {w1:g} mm: discretisation (%)",
                         "difference: box against cylinder (%)",
                         f"quarter {w0:g}/{w1:g} mm - 1 (%)", f"ring {w0:g}/{w1:g} mm - 1 (%)"], share)
    if "felupe" in f:
        T["f_felupe"], T["f_timing"] = felupe_tables(f["felupe"])
    if "reference" in f and "rows" in f["reference"]:
        T["f_reference"] = reference_table(f["reference"]["rows"])
    return T


def write_tables(R):
    OUT.mkdir(parents=True, exist_ok=True)
    T = tables(R)
    for name, (h, rows) in T.items():
        write_csv(OUT / f"table_{name}.csv", h, rows)
        (OUT / f"table_{name}.md").write_text(md_table(h, rows) + "\n")
    return T


def plot_slab(plt, a, fname, title, word):
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for w in a["widths"]:
        rr = [r for r in a["rows"] if r["width_mm"] == w]
        h = [2.0 ** (-r["level"]) for r in rr]
        ax[0].loglog(h, [abs(r["rel_error"]) for r in rr], "o-", label=f"{word} {w:g} mm vs closed form")
    rr = [r for r in a["rows"] if r["width_mm"] == a["widths"][-1]]
    if len(rr) >= 2:
        h = np.array([2.0 ** (-r["level"]) for r in rr])
        ax[0].loglog(h, abs(rr[0]["rel_error"]) * (h / h[0]) ** 2, "k:", label="slope 2")
    ax[0].set_xlabel("relative cell size (level 1 = coarse)")
    ax[0].set_ylabel("|w(0) / w_closed - 1|")
    ax[0].legend(fontsize=8)
    ax[0].set_title(title)
    for w in a["widths"]:
        fin = [r for r in a["rows"] if r["width_mm"] == w][-1]
        x = np.array(fin["x_m"]) * 1e3
        ax[1].plot(x, np.array(fin["w_m"]) * 1e6, "o", ms=3, label=f"lattice, {word} {w:g} mm")
    xs = np.linspace(0, 15, 200)
    ax[1].plot(xs, slab_analytic(xs * 1e-3) * 1e6, "k-", label="closed form (infinite)")
    ax[1].set_xlim(0, 15)
    ax[1].set_xlabel("r (mm)")
    ax[1].set_ylabel("w (um)")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(OUT / fname, dpi=120)
    plt.close(fig)
    return fname


def plot_reference(plt, ref_rows, fname):
    rows = [r for r in ref_rows if r["variant"] == "isochoric"]
    if rows:
        names = sorted({(r["subject"], r["dwell_s"]) for r in rows})
        fig, axs = plt.subplots(1, len(names), figsize=(4 * len(names), 3.6), squeeze=False)
        for ax, (s, dw) in zip(axs[0], names):
            ref = read_reference(f"{s}_dwell_{dw:g}s")
            tmax = 9.1 + dw + 30
            if ref is not None:
                ax.plot(ref["t"], ref["d_mm"], "k-", lw=2, label="felupe axisym. (ref.)")
            for r in rows:
                if (r["subject"], r["dwell_s"]) == (s, dw):
                    ax.plot(r["t"], r["d_mm"], "--", label=f"ours {r['preset']}")
            ax.set_xlim(0, tmax)
            ax.set_title(f"{s}, dwell {dw:g} s", fontsize=9)
            ax.set_xlabel("t (s)")
            ax.set_ylabel("deflection (mm)")
            ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(OUT / fname, dpi=120)
        plt.close(fig)
        return True
    return False


def plots(R):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figs = {}
    if "a" in R:
        figs["a"] = plot_slab(plt, R["a"], "a_convergence.png", "(a) homogeneous slab, small strain",
                              "box")
    if "b" in R:
        b = R["b"]
        fig, ax = plt.subplots(1, 2, figsize=(10, 4))
        for c in b["cases"]:
            t = np.array(c["t"])
            ax[0].plot(t, np.array(c["u_m"]) * 1e3, lw=2, label=f"lattice {c['name']}")
            ax[0].plot(t, np.array(c["pred_m"]) * 1e3, "k--", lw=1)
            ax[1].plot(t, (np.array(c["u_m"]) - np.array(c["pred_m"])) / max(c["pred_m"]) * 100,
                       label=c["name"])
        ax[0].set_xlabel("t (s)")
        ax[0].set_ylabel("deflection (mm), dashed: elastic x creep convolution")
        ax[0].legend(fontsize=8)
        ax[1].set_xlabel("t (s)")
        ax[1].set_ylabel("(lattice - correspondence) / max (%)")
        ax[1].legend(fontsize=8)
        ax[0].set_title("(b) correspondence principle, small strain")
        fig.tight_layout()
        fig.savefig(OUT / "b_correspondence.png", dpi=120)
        plt.close(fig)
        figs["b"] = "b_correspondence.png"
    if "c" in R and "reference" in R["c"] and "rows" in R["c"]["reference"]:
        if plot_reference(plt, R["c"]["reference"]["rows"], "c_reference.png"):
            figs["c_reference"] = "c_reference.png"
    for key in ("e", "e_static"):
        if key not in R or len(R[key]["rows"]) < 2:
            continue
        e = R[key]
        fig, ax = plt.subplots(1, 2, figsize=(10, 4))
        h = np.array([r["cells"] ** (-1 / 3) for r in e["rows"]])
        for i, key in enumerate(("max_mm", "hysteresis_top_Pa_m")):
            f = np.array([r[key] for r in e["rows"]])
            ax[i].plot(h, f, "o-", label="lattices")
            if f"extrapolated_{key}" in e:
                ax[i].axhline(e[f"extrapolated_{key}"], color="k", ls=":", label="Richardson")
            for r, hh in zip(e["rows"], h):
                ax[i].annotate(r["preset"], (hh, r[key]), fontsize=8)
            ax[i].set_xlabel("cells^(-1/3)")
            ax[i].set_ylabel(key)
            ax[i].legend(fontsize=8)
        fig.suptitle(f"(e) lattice convergence, young {e['protocol']}")
        fig.tight_layout()
        fig.savefig(OUT / f"{key}_convergence.png", dpi=120)
        plt.close(fig)
        figs[key] = f"{key}_convergence.png"
    f = R.get("f", {})
    if "slab" in f:
        figs["f_slab"] = plot_slab(plt, f["slab"], "f_slab.png",
                                   "(f) homogeneous slab on the ring lattice", "cylinder")
    if "rows" in f.get("reference", {}):
        if plot_reference(plt, f["reference"]["rows"], "f_reference.png"):
            figs["f_reference"] = "f_reference.png"
    return figs


# ----------------------------------------------------------------------------- doc

def _pct(x, nd=3):
    return "n/a" if x is None or not np.isfinite(x) else f"{100 * x:+.{nd}f} %"


def slab_bullets(a, word):
    L = []
    for w in a["widths"]:
        o = a.get(f"order_{w:g}", [])
        ov = a.get(f"order_vs_analytic_{w:g}", [])
        L.append(f"- {word} {w:g} mm: observed order from successive differences "
                 f"{', '.join(f'{x:.2f}' for x in o) or 'n/a (needs 3 levels)'}; from the errors "
                 f"against the closed form {', '.join(f'{x:.2f}' for x in ov)}"
                 + (f"; Richardson extrapolation w(0) = {1e6 * a[f'extrapolated_{w:g}_m']:.5f} um, "
                    f"{_pct(a[f'extrapolated_{w:g}_m'] / a['rows'][0]['w0_analytic_m'] - 1)} from the closed form"
                    if f"extrapolated_{w:g}_m" in a else "") + ".")
    L.append(f"- {word} effect w(15 mm {word}) / w(45 mm {word}) - 1 at each level: "
             + ", ".join(f"level {b['level']}: {_pct(b['rel'])}" for b in a["box_effect"]) + ".")
    for w in a["widths"]:
        p = a[f"profile_{w:g}"]
        along = "along y = 0" if word == "box" else "of the r-z section"
        L.append(f"- surface profile {along}, r <= 10 mm, level {p['level']}, {word} {w:g} mm: "
                 f"max |w - w_closed| = {100 * p['max_abs_rel']:.3f} % of w(0), RMS {100 * p['rms_rel']:.3f} %.")
    return L


def write_doc(R, figs):
    T = tables(R)
    meta = R.get("meta", {})
    L = []
    L.append("# Verification of taichi-skin\n")
    L.append("Generated by `studies/verification.py` (do not edit by hand: rerun the study). "
             f"Run: {meta.get('date', '?')}, mode `{meta.get('mode', '?')}`, "
             f"parts {', '.join(meta.get('parts', []))}, on {meta.get('machine', '?')}; "
             f"total wall time {meta.get('wall_s', float('nan')) / 60:.1f} min. "
             "The CSV / Markdown tables and the figures are in `outputs/verification/` (not tracked "
             "by git; the study rewrites them).\n")
    L.append("Rerun:\n\n```sh\n. .venv/bin/activate\npip install -e '.[peer]'        # felupe, part (c)\n"
             "python studies/verification.py --quick      # coarse lattices only\n"
             "python studies/verification.py              # full study (standard and fine lattices)\n"
             "python studies/verification.py --parts a,b  # some parts; merged into results.json\n"
             "python studies/verification.py --doc-only   # this page from outputs/verification/results.json\n"
             "pytest tests/test_verification.py            # the fast checks (tiny / coarse lattices)\n```\n")

    L.append("## (a) Closed form: homogeneous slab, small strain\n")
    L.append(
        "All four layers get one material, E = 0.01 MPa, nu = 0.45 (no SC contrast), small-strain "
        "kinematics, dead Gaussian load p0 exp(-(r/a)^2), a = 1 mm, p0 = 1000 Pa (the model is "
        "linear; the load only has to keep round-off far below the solver tolerance, here 1e-9). "
        "Reference: `analytic.layer_deflection`, one layer of depth h = 11.11 mm bonded to a rigid "
        "base, laterally infinite:\n\n"
        "    w(r) = 2 (1 - nu^2)/E int_0^inf P(k) C(k h) J0(k r) dk,   P(k) = p0 a^2/2 exp(-k^2 a^2/4),\n"
        "    C(x) = (2 kappa sinh 2x - 4x) / (2 kappa cosh 2x + 1 + kappa^2 + 4x^2),  kappa = 3 - 4 nu.\n\n"
        "Lattices (`family(level)` in the study): level 1 is the `coarse` preset (12 x 12 cells in "
        "x-y, first cell 0.35 mm, 2/2/4/8 cells in SC/VE/DE/HY, HY grading 1.35); each level halves "
        "every cell in x, y and in VE, DE, HY (the 10 um top layer keeps 2 cells: it is 0.1 % of the "
        "depth of a homogeneous slab) and takes the square root of the grading ratios, so the "
        "levels are nested, refined by 2 in every direction. The simulated box (half-width 15 mm, "
        "outer faces u_x = u_y = 0, u_z free, bottom fixed) is not laterally infinite: the same "
        "levels are run in a 45 mm box that keeps the cells near the axis and the growth ratio.\n")
    if "a" in T:
        a = R["a"]
        L.append(md_table(*T["a"]) + "\n")
        L += slab_bullets(a, "box")
        L.append("")
        if "a" in figs:
            L.append(f"![(a) convergence and profile](../outputs/verification/{figs['a']})\n")

    L.append("## (b) Correspondence principle\n")
    L.append(
        "With tau_v = tau_d, one ratio r = E1_i / E_inf_i and one tau = eta_d_i / (2 G1_i) in every "
        "layer (so eta_d_i = tau E1_i / (1 + nu)), every relaxation function of the body is "
        "E_inf_i (1 + r exp(-t/tau)): one shape times a constant. In small strain, under a dead "
        "load of fixed shape p0 L(t) g(x) with fixed supports, the response is then\n\n"
        "    u(t) = u_el,inf int_{0-}^t phi(t - s) dL(s),   phi(t) = 1 - r/(1 + r) exp(-t / (tau (1 + r))),\n\n"
        "with u_el,inf the elastic response to L = 1 computed with the LONG-TERM moduli E_inf_i "
        "(`zener.normalized_creep_compliance` is E_inf J(t), so phi(0) = 1/(1 + r) and phi(inf) = 1). "
        "Equivalently u_el,0 (1 + r) phi with the instantaneous moduli E_inf_i (1 + r): the study also "
        "runs that elastic member and checks u_el,0 / u_el,inf = 1/(1 + r). The convolution is "
        "`zener.convolve_creep` on 8002 points of the exact load (quadratic flux ramp, dwell, the "
        "release as a repeated time). The lattice run uses the young E_i (so the contrast "
        "14 MPa / 2 kPa is kept), fixed steps dt, and return steps growing from 1e-4 s so that the "
        "release is resolved as a jump. Both cases are ensemble members of one run.\n")
    if "b" in T:
        b = R["b"]
        L.append(md_table(*T["b"]) + "\n")
        L.append(f"Lattice {b['lattice']} (`{b['preset']}`), dt = {b['dt_s']} s, {b['steps']} steps, "
                 f"protocol ramp {b['schedule']['ramp_s']} s ({b['schedule']['ramp_shape']}), dwell "
                 f"{b['schedule']['dwell_s']} s, return {b['schedule']['return_s']} s; run "
                 f"{b['wall_s']:.0f} s for 4 members. Elastic members: u_el,0 / u_el,inf = "
                 f"{b['inst_over_long']:.6f} (1/(1 + r) = {b['inst_expected']:.6f}); the long-term "
                 f"elastic member is proportional to L(t) to {b['elastic_linearity']:.1e}. The error is "
                 "the time discretisation of the exponential integrator (second order in dt); the "
                 "spatial discretisation cancels, since the principle holds for the discrete linear "
                 "system exactly.\n")
        if "b" in figs:
            L.append(f"![(b) correspondence](../outputs/verification/{figs['b']})\n")

    L.append("## (c) Independent code: felupe\n")
    L.append(
        "felupe (`pip install -e '.[peer]'`) solves the same problem on the same lattice: the nodes "
        "and hexahedra of `Simulation.lattice` (VTK order, felupe's `RegionHexahedron`, 2x2x2 Gauss "
        "points), the boundary conditions of `lattice.fixed_mask()` as one dof-wise "
        "`Boundary` mask, the dead load as external nodal forces p0 `jet.nodal_load(lattice, a)` "
        "(`PointLoad` on the top nodes), large strain, 5 equal load increments, Newton to a "
        "relative residual ||r|| / ||f_ext|| < 1e-9. Relaxed sets (per-layer E_i as the elastic "
        "modulus, E1 = 0), nu = 0.45, p0 = 7277 Pa.\n\n"
        "felupe has no Hencky material: its `LinearElasticLargeStrain` is a compressible "
        "neo-Hookean and its logarithmic-strain models need tensortrax, not a dependency. So two "
        "felupe laws are run:\n\n"
        "- `hencky`: our law written as a felupe user material, psi = G |dev ln U|^2 "
        "(`HenckyIsochoric`: spectral stress and exact tangent, checked against finite "
        "differences), plus a volumetric item `LogMeanDilatation` with the energy "
        "sum_cells V K/2 (ln J_bar)^2, J_bar = v/V, which is exactly our mean-dilatation "
        "element. Same law, same element, same load: the difference measures the two solvers "
        "(and bugs), not modelling;\n"
        "- `neo-hooke`: felupe's stock `NeoHooke` (psi = G/2 (J^(-2/3) tr C - 3)) in felupe's "
        "`SolidBodyNearlyIncompressible` (mean dilatation with U = K/2 (J_bar - 1)^2). Both laws "
        "have the same small-strain limit; at the full load they differ by the law, which the "
        "table measures.\n\n"
        "The small-load limit (p0/100, then x100; strains ~1e-3, and round-off in F - I still "
        "below the 1e-7 tolerance) must agree for every law and with our small-strain "
        "kinematics to O(strain).\n")
    if "c_felupe" in T:
        L.append(md_table(*T["c_felupe"]) + "\n")
        L.append("Timings (same machine, 2 cores shared with other jobs, so +-30 %): felupe's Newton "
                 "iteration = assembly of the tangent and residual + one sparse LU (SuperLU, in a "
                 "nested-dissection order computed here: SuperLU's own orderings fill 2-4x more); "
                 "ours = one quasi-static step of the preconditioned dynamic relaxation (both sets as "
                 "ensemble members of one run, so the per-member cost is the second figure).\n")
        L.append(md_table(*T["c_timing"]) + "\n")
    L.append(
        "(b') felupe's finite-strain viscoelastic material (`finite_strain_viscoelastic`, "
        "Shutov et al. 2013) needs tensortrax, which `.[peer]` does not install, and it cannot "
        "express our Zener branch exactly: it is an isochoric neo-Hookean Maxwell element "
        "psi = mu/2 (tr(C_hat C_i^-1) - 3) with a multiplicative split F_hat = F_e F_i, the "
        "evolution dC_i/dt = (mu/eta) C_hat integrated by an implicit Euler-type step (first "
        "order), and no volumetric Maxwell stress. Ours is additive in the Hencky strain of the "
        "rotated frame, Q_dev' + Q_dev/tau_d = 2 G1 d(dev H)/dt with an exponential integrator "
        "(exact for strain linear in a step), plus a volumetric branch with tau_v. They coincide "
        "in small strain when mu = G1, eta = tau_d G1 (relaxation time eta/mu) and tau_v -> 0; at "
        "finite strain they differ like neo-Hooke and Hencky do (table above). The reference "
        "curves below are exactly that felupe law (axisymmetric), so they are the creep "
        "comparison.\n")
    L.append("### Against the felupe axisymmetric reference curves\n")
    L.append(
        "`shared/reference/felupe_axisym_*.csv`: cylinder of radius 15 mm with a radially fixed "
        "rim, per-layer neo-Hookean E_i, one isochoric neo-Hookean Maxwell branch E1 with "
        "tau = eta_d/(2 G1), no volumetric Maxwell stress, pressure ramp linear in time to 7277 Pa "
        "over 9.1 s, follower pressure, free return to 3600 s. Ours: the quarter box, "
        "`ramp_shape = \"linear_pressure\"`, `peak_pressure_Pa = 7277`, adaptive steps, and a dead "
        "load (`jet.follower = false`, the paper's choice; the reference's follower pressure is one "
        "more difference beside the ~1 % its README gives for the geometry). \"No volumetric Maxwell stress\" is tau_v -> 0, spelled "
        f"`eta_v_MPa_s = {ETA_V_ISOCHORIC:g}` (tau_v ~ 1e-11 s): the Maxwell bulk stress relaxes "
        "within every step. `eta_v_MPa_s = inf` is the opposite (the Maxwell bulk modulus K1 "
        "never relaxes, an extra elastic bulk stiffness); it is run for the 1 s dwell as the "
        "row \"K1 unrelaxed\". RMS differences on the reference's time points (ours interpolated), "
        "over the whole record and up to 60 s after the release.\n")
    if "c_reference" in T:
        L.append(md_table(*T["c_reference"]) + "\n")
        if "c_reference" in figs:
            L.append(f"![(c) reference curves](../outputs/verification/{figs['c_reference']})\n")
    elif "c" in R and "reference" in R["c"]:
        L.append(f"Skipped: {R['c']['reference'].get('skipped')}\n")

    L.append("## (d) The stratum corneum in large deflection\n")
    L.append(
        "Young set, relaxed (per-layer E_i, E1 = 0), dead load 7277 Pa, with the SC (14 MPa) and "
        "with the SC given the VE modulus (0.06 MPa), in small- and large-strain kinematics. The "
        "last column is the laterally infinite small-strain closed form (`analytic."
        "central_deflection`, four bonded layers on a rigid base).\n")
    if "d" in T:
        L.append(md_table(*T["d"]) + "\n")
        L.append(f"Lattice: {R['d']['lattice']} (`{R['d']['preset']}`).\n")

    L.append("## (e) Lattice convergence\n")
    for key in ("e", "e_static"):
        if key not in T:
            continue
        e = R[key]
        what = ("the in vivo protocol of `scenes/young_in_vivo.toml` (9.1 s linear-flux "
                "ramp, 1 s dwell, 14 s return, adaptive steps)" if e["protocol"] == "in vivo" else
                "the relaxed elastic problem (the long-term moduli E_inf per layer, E1 = 0: the "
                "long-dwell limit), "
                "7277 Pa in 5 load increments, large strain; there is no return, so the "
                "hysteresis column is the area under the open loading path, not a cycle: "
                "read it only for its convergence")
        L.append(f"### {e['protocol']}\n")
        L.append(
            f"Young set, {what}, on the presets {', '.join(r['preset'] for r in e['rows'])}. "
            "Max deflection of the top centre, and the hysteresis area of the top probe, "
            "`records.hysteresis_area(deflection, -sigma_zz)`. The presets are not a uniform "
            "refinement, so h = cells^(-1/3) and the observed order p solves "
            "(f1 - f2)/(f2 - f3) = (h1^p - h2^p)/(h2^p - h3^p); Richardson: "
            "f_inf = f3 + (f3 - f2)/((h2/h3)^p - 1) (p = 2 when the observed p is outside [0.5, 4]).\n")
        L.append(md_table(*T[key]) + "\n")
        if e.get("merged"):
            L.append("Rows from separate runs (merged with `--merge-e`): the DR iterations and run "
                     "times are those of the solver and the machine load of each run, the "
                     "deflections agree to the solver tolerance whatever the solver version.\n")
        if "standard_rel_to_extrapolated" in e and e["standard_rel_to_extrapolated"] is not None:
            s = e["standard_rel_to_extrapolated"]
            L.append(f"Observed orders: max deflection {e['order_max_mm']:.2f}, hysteresis "
                     f"{e['order_hysteresis_top_Pa_m']:.2f}. The standard lattice is "
                     f"{_pct(s)} from the extrapolated max deflection: "
                     f"{'within' if abs(s) <= 0.01 else 'NOT within'} 1 %.\n")
        if key in figs:
            L.append(f"![(e) convergence](../outputs/verification/{figs[key]})\n")
    if "f" in R:
        L += doc_f(R["f"], T, figs)
    if R.get("notes"):
        L.append("## Findings\n")
        L += [f"- {n}" for n in R["notes"]]
        L.append("")
    DOC.write_text("\n".join(L) + "\n")


F_HEADER = "## (f) The axisymmetric lattice"


def doc_f(f, T, figs):
    """The lines of section (f) of docs/verification.md."""
    m = f.get("meta", {})
    L = [F_HEADER + "\n"]
    L.append(
        f"Run: {m.get('date', '?')}, mode `{m.get('mode', '?')}`, solver at commit "
        f"{m.get('commit', '?')}, on {m.get('machine', '?')}; wall time "
        f"{m.get('wall_s', float('nan')) / 60:.1f} min (`python studies/verification.py --only f`, "
        "which rewrites this section only).\n")
    L.append(
        "`rev.geometry = \"axisymmetric\"` (or a preset `axi_*`) replaces the quarter box by "
        "`RingLattice`: quadrilateral ring cells in (r, z) on the quarter's x and z nodes, 2x2 "
        "Gauss points, the hoop rows (0, N/r, 0) giving F_theta_theta = 1 + u_r/r, the same "
        "Hencky-Zener law and mean dilatation, every integral per radian (weight r det J). "
        "Boundary conditions: bottom fixed, u_r = 0 on the axis and on the rim r = size_mm[0] "
        "(the quarter's lateral supports become a cylinder with a radially fixed rim), u_theta "
        "= 0 everywhere. The load is the consistent dead nodal load `jet.nodal_load` per radian.\n")
    if "f_slab" in T:
        a = f["slab"]
        L.append("### Closed form: homogeneous slab, small strain\n")
        L.append(
            "Part (a) on the ring lattice: the same material (E = 0.01 MPa, nu = 0.45), load "
            "(p0 = 1000 Pa, a = 1 mm) and closed form (`analytic.layer_deflection`, laterally "
            "infinite), `family(level, width)` with `rev.geometry = \"axisymmetric\"`, so level L "
            "has the r-z nodes of the quarter's level L, nested and refined by 2 in r and z. "
            f"Levels {', '.join(str(x) for x in a['levels'])}, cylinders of radius "
            f"{' and '.join(f'{w:g}' for w in a['widths'])} mm.\n")
        L.append(md_table(*T["f_slab"]) + "\n")
        L += slab_bullets(a, "cylinder")
        L.append("")
        if "f_slab" in figs:
            L.append(f"![(f) slab on the ring lattice](../outputs/verification/{figs['f_slab']})\n")
    if "f_compare" in T:
        c = f["compare"]
        w0, w1 = c["widths"][0], c["widths"][-1]
        L.append("### The quarter against the ring lattice\n")
        L.append(
            "Same scene, same r-z nodes: `family(level, width)` run once with `rev.geometry = "
            "\"quarter\"` (the box, u_x = u_y = 0 on its outer faces) and once with "
            "`\"axisymmetric\"` (the cylinder of radius `width`). Large strain; relaxed young and "
            f"elderly sets (E1 = 0) at 7277 Pa in {c['nsteps']} load increments, and the young in "
            "vivo protocol of `scenes/young_in_vivo.toml` (max deflection, deflection at the "
            "release, at the end of the return, hysteresis area of the top probe). The two "
            "differ by (1) the lateral boundary, a square box against a cylinder of the same "
            "half-width, and (2) the discretisation away from the x axis: the quarter's "
            "hexahedra on the x-y tensor grid against exact rings. The split below takes the "
            f"{w1:g} mm domain (`family(level, {w1:g})`, the cells near the axis unchanged) as "
            f"one where the lateral boundary hardly matters: the {w1:g} mm difference is then "
            f"the discretisation share and (difference at {w0:g} mm) - (difference at {w1:g} mm) "
            "the box-against-cylinder share. The last two columns of the second table say how "
            f"far the premise holds: the change of each lattice from {w0:g} to {w1:g} mm.\n")
        L.append(md_table(*T["f_compare"]) + "\n")
        L.append(md_table(*T["f_share"]) + "\n")
    if "f_felupe" in T:
        F = f["felupe"]
        L.append("### Independent code: felupe on the ring lattice\n")
        L.append(
            "felupe's axisymmetric model of the same `RingLattice`: `FieldAxisymmetric` on "
            "`RegionQuad` (2x2 Gauss points), felupe's convention coordinate 1 = axial, 2 = "
            "radial, so the points are our (z, r) and the quads are reversed to stay "
            "counter-clockwise (swapping the axes is a reflection); F is then in felupe's "
            "(axial, radial, hoop) frame with F_33 = 1 + u_r/R, and since both laws are isotropic "
            "the frame order does not matter. felupe integrates its axisymmetric forms over "
            "dV = 2 pi R dA (`IntegralFormAxisymmetric`, as in `SolidBodyNearlyIncompressible`), "
            "so every felupe quantity is per 2 pi: the volumetric item `LogMeanDilatation` takes "
            "V = int 2 pi R dA and v = int J 2 pi R dA for J_bar = v/V, and the load is "
            "2 pi `jet.nodal_load(lattice, a)` (`PointLoad` on the top nodes, components "
            "(f_z, f_r)). Boundary conditions: the u_z and u_r columns of `lattice.fixed_mask()`. "
            "Laws: `hencky` (our law: `HenckyIsochoric` + `LogMeanDilatation`, the same element "
            "and law as ours) and `neo-hooke` (felupe's stock `NeoHooke` in "
            "`SolidBodyNearlyIncompressible`). Large strain, relaxed sets, 7277 Pa in 5 equal "
            f"increments, Newton to ||r|| / ||f_ext|| < {F['felupe_tol']:g} (on the ring lattice "
            "the f64 round-off floor of that ratio is 3e-9 to 2e-8: the 5 um SC cells beside "
            "0.1-2 mm cells; 1e-9 is not reached). Ours: `ours_static` on the same preset, DR to "
            "the default tolerance.\n")
        L.append(md_table(*T["f_felupe"]) + "\n")
        worst = max(abs(ent["ours_large"][s]["deflection_m"]
                        / ent["felupe"][f"{s}/hencky"]["full"]["deflection_m"] - 1)
                    for ent in F["lattices"] for s in SUBJECTS)
        L.append(f"Same law, same element, same load: the largest |ours/felupe - 1| of the "
                 f"centre deflection is {worst:.1e} ({'within' if worst <= 1e-3 else 'NOT within'} "
                 "the 0.1 % target).\n")
        L.append("Timings (same process, same machine, 2 cores shared with other jobs, so +-30 %): "
                 "felupe's Newton iteration = assembly + one sparse LU in nested-dissection order; "
                 "ours = one quasi-static step of the DR with the banded direct preconditioner "
                 "(both sets as ensemble members of one run). `benchmarks/bench_peer.py "
                 "--lattice axi_converged` measures the same side by side per member.\n")
        L.append(md_table(*T["f_timing"]) + "\n")
    if "f_reference" in T:
        L.append("### Against the felupe axisymmetric reference curves\n")
        L.append(
            "The runs of (c) (the reference's protocol and law: pressure ramp linear in time to "
            "7277 Pa over 9.1 s, dwell, free return to 3600 s, no volumetric Maxwell stress; ours "
            "with a dead load, Hencky law, adaptive steps) on the ring lattice presets, which have "
            "the reference's geometry (a cylinder of radius 15 mm with a radially fixed rim): what "
            "remains is the law (neo-Hooke against Hencky, see the felupe table above), the "
            "follower pressure of the reference, and the discretisations.\n")
        L.append(md_table(*T["f_reference"]) + "\n")
        if "f_reference" in figs:
            L.append(f"![(f) reference curves](../outputs/verification/{figs['f_reference']})\n")
    elif "reference" in f:
        L.append(f"Reference curves: skipped ({f['reference'].get('skipped')}).\n")
    return L


def splice_section(text, header, lines):
    """text with the section starting at `header` (up to the next '## ' header) replaced by
    `lines`; appended before '## Findings' (or at the end) when absent."""
    block = "\n".join(lines).rstrip("\n") + "\n\n"
    if header in text:
        i = text.index(header)
        j = text.find("\n## ", i + len(header))
        return text[:i] + block + (text[j + 1:] if j >= 0 else "")
    k = text.find("\n## Findings")
    if k >= 0:
        return text[:k + 1] + block + text[k + 1:]
    return text.rstrip("\n") + "\n\n" + block


def write_doc_f(R, figs):
    """Rewrite section (f) of docs/verification.md only (the other sections untouched)."""
    text = DOC.read_text() if DOC.is_file() else "# Verification of taichi-skin\n\n"
    DOC.write_text(splice_section(text, F_HEADER, doc_f(R["f"], tables(R), figs)).rstrip("\n") + "\n")


# ----------------------------------------------------------------------------- main

def strip_for_json(obj):
    if isinstance(obj, dict):
        return {k: strip_for_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strip_for_json(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="coarse lattices only")
    ap.add_argument("--parts", default="a,b,c,d,e,f", help="comma-separated subset of a,b,c,d,e,f")
    ap.add_argument("--only", default=None, metavar="PARTS",
                    help="run only these parts (e.g. f); merged into results.json; the doc "
                         "sections of the parts not in results.json are kept as they are")
    ap.add_argument("--doc-only", action="store_true", help="rewrite the doc from results.json")
    ap.add_argument("--f-resume", action="store_true",
                    help="(f): keep the stages already in results.json (an interrupted run)")
    ap.add_argument("--e-protocol", default="in vivo", choices=("in vivo", "relaxed static"))
    ap.add_argument("--reference-presets", default=None,
                    help="lattices of the felupe reference-curve runs of (c), comma-separated "
                         "(default: coarse with --quick, else coarse,standard)")
    ap.add_argument("--c-coarse-only", action="store_true",
                    help="(c): felupe on the coarse lattice only (the medium one takes ~1 h)")
    ap.add_argument("--c-skip-reference", action="store_true",
                    help="(c): felupe on the same lattice only, keep the reference-curve results")
    ap.add_argument("--e-presets", default=None,
                    help="lattices of (e), comma-separated (default: tiny,coarse,standard with "
                         "--quick, else coarse,standard,fine)")
    ap.add_argument("--merge-e", metavar="RESULTS_JSON",
                    help="merge the (e) rows of another run's results.json (e.g. the fine "
                         "lattice run alone, in TAICHI_SKIN_VERIFICATION_OUT) into these, "
                         "recompute the extrapolation, rewrite tables and doc")
    args = ap.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    rpath = OUT / "results.json"
    R = json.loads(rpath.read_text()) if rpath.is_file() else {}
    if args.merge_e:
        try:
            other = json.loads(Path(args.merge_e).read_text())
        except (OSError, ValueError) as exc:
            raise SystemExit(f"--merge-e {args.merge_e}: not a readable results.json ({exc})")
        if not any(k in other for k in ("e", "e_static")):
            raise SystemExit(f"--merge-e {args.merge_e}: no (e) results in it; allowed: a "
                             "results.json written by --parts e")
        R = merge_e(R, other)
        rpath.write_text(json.dumps(strip_for_json(R), indent=1))
        args.doc_only = True
    parts = [p.strip() for p in (args.only or args.parts).split(",") if p.strip()]
    t0 = time.time()
    if not args.doc_only:
        quick = args.quick
        if "a" in parts:
            log("(a) homogeneous slab against the closed form")
            R["a"] = part_a([0, 1] if quick else [0, 1, 2, 3], (15.0, 45.0))
        if "b" in parts:
            log("(b) correspondence principle")
            R["b"] = part_b("tiny" if quick else "coarse", 0.01)
        if "c" in parts:
            log("(c) felupe on the same lattice")
            lats = [("coarse", "coarse")]
            if not quick and not args.c_coarse_only:
                lats.append(("medium", family(2)))
            R["c"] = dict(R.get("c", {}), felupe=part_c_felupe(lats))
            if not args.c_skip_reference:
                log("(c) against the felupe axisymmetric reference curves")
                refp = (args.reference_presets.split(",") if args.reference_presets else
                        ["coarse"] if quick else ["coarse", "standard"])
                R["c"]["reference"] = part_c_reference(refp)
        if "d" in parts:
            log("(d) SC in large deflection")
            R["d"] = part_d("coarse" if quick else "standard")
        if "e" in parts:
            log("(e) lattice convergence")
            ep = (tuple(args.e_presets.split(",")) if args.e_presets else
                  ("tiny", "coarse", "standard") if quick else ("coarse", "standard", "fine"))
            R["e" if args.e_protocol == "in vivo" else "e_static"] = part_e(ep, args.e_protocol)
        if "f" in parts:
            def save_f(f):
                R["f"] = f
                rpath.write_text(json.dumps(strip_for_json(R), indent=1))
                if not all(k in R for k in "abcde"):
                    write_tables(R)
                    write_doc_f(R, plots(R))
            R["f"] = part_f(quick, R.get("f") if args.f_resume else None, save_f)
        import taichi
        R["meta"] = dict(date=time.strftime("%Y-%m-%d %H:%M"), mode="quick" if quick else "full",
                         parts=sorted(set(parts) | set(R.get("meta", {}).get("parts", []))),
                         wall_s=time.time() - t0 + (R.get("meta", {}).get("wall_s", 0.0)
                                                    if set(parts) != set("abcdef") else 0.0),
                         machine=f"{platform.node()} {os.cpu_count()} cpus, python "
                                 f"{platform.python_version()}, taichi {taichi.__version__}",
                         log=_LOG)
        rpath.write_text(json.dumps(strip_for_json(R), indent=1))
    refresh_reference_metrics(R)
    write_tables(R)
    figs = plots(R)
    if all(k in R for k in "abcde"):
        write_doc(R, figs)
    elif "f" in R:             # the other parts' results are not here: keep their sections
        write_doc_f(R, figs)
    else:
        log(f"results.json holds none of the parts: {DOC} left as it is")
    log(f"wrote {OUT} and {DOC} ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()

"""Which physics is missing? Rank candidate effects by how much of a fitted model's residual
they explain, confirm the best by refitting, and say it in words (docs/physics.md section 8;
docs/effects.md).

    diagnose(scene_fitted, measurements, free=["HY.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"])

The steps, each reported:
(i)   where the fitted base model fails: residual RMS per phase, the noise-or-structure test
      (compare.structure_test) of the residual after a linearised re-fit of the free parameters;
(ii)  fingerprints: one ensemble solve with the fitted base, one member per free parameter
      (ln p + h: the Jacobian J) and, per candidate effect, members "switched on a little"
      (its amplitude at the `typical` size and 1/4, 1/16 of it; a time-like shape parameter
      such as tau2 scanned over the protocol's time scales). A fingerprint F = m(effect) -
      m(base). With weights W = 1/sigma the directions of the free parameters are projected
      out (P = I - Q Q^T, Q an orthonormal basis of W J) and the explained fraction is
          EF = 1 - |P W r - P W F c|^2 / |P W r|^2,   c = argmin (with the physical sign),
      so an effect only scores with what the free parameters cannot already absorb. Each
      effect keeps its best column or adjacent pair (linearised BIC), or, better still, its
      columns interpolated as a one-parameter family (tau2 between scan points, a nonlinear
      amplitude between levels) and fitted on them; that fit also gives the linear estimate
      of the effect's parameters and the free parameters' step with it;
(iii) confirmation: the top candidates (at least 3) are added to the scene
      ("effects" = [..., {kind, start values from the estimate}]) and refitted with fit.fit
      (the free parameters plus the effect's), or, fast, evaluated at the estimate in one
      ensemble solve for all (confirm_mode "linear"; the first candidate also at 8 trial
      points along its nonlinear parameter). AIC = chi2 + 2k, BIC = chi2 + k ln N against the
      base (Gaussian likelihood with the estimated, fixed noise; k = free parameters);
(iv)  a verdict in words (`verdict`, a pure function of the above);
(v)   the numerical error floor: the fitted base re-run with halved time steps, a 10x tighter
      solver and the next finer lattice; its change after projecting out the free parameters
      (what a re-fit cannot absorb) is the floor; a "missing physics" verdict is refused when
      the residual RMS is below 2x the floor and the floor's own curves (each up to 2x its
      size) take the residual down to the noise: the numerics explain it.

`fingerprints` (the solves) and `analyse` (linear algebra only) are separate so that several
data sets on one model reuse one ensemble solve. `diagnose_loop` adds the winner, refits and
diagnoses again (two effects hidden at once are found in two rounds).
"""
from __future__ import annotations

import copy
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import compare as cmp
from . import fit as fitmod
from . import jsonio
from .effects import Param, effect_class, registry
from .fit import FIT_TOLERANCE, FitError, resolve_free
from .forward import (as_measurements, loop_scene, measurement_sigma, protocol_groups,
                      sample_model, scene_key, solve_members)
from .measurements import spikes_words
from .scene import FINER_PRESET, LATTICE_PRESETS, Scene, load_scene
from .solver.relax import ConvergenceError

log = logging.getLogger(__name__)

JAC_STEP = 1e-2                  # ln p step of the free-parameter Jacobian (direction only)
LEVELS = (1.0, 0.25, 0.0625)     # "switched on a little": typical size, scaled down
SCAN_LEVEL = 0.25                # amplitude of the shape-scan members
SCAN_POINTS = 5
MIRROR_LEVELS = (1.0, 0.25)      # levels below off of a two-sided ratio (_two_sided_ratio)
# ln steps of the extra trials of the first candidate's nonlinear parameter (confirm "linear")
TRIALS = (-0.2, -0.15, -0.1, -0.05, 0.05, 0.1, 0.15, 0.2)
MAX_LINEAR_STEP = 0.7            # a linear estimate moving a free parameter by more than x2
                                 # (ln 2) is not evaluated in the linear confirmation
EF_MIN = 0.5                     # an effect must explain at least half of the residual's
                                 # part above the noise
BIC_MIN = 10.0                   # and lower the BIC by at least this ("very strong" evidence)
NOISE_REACHED = 1.3              # a refit RMSE within 1.3x the noise explains the data
CLOSE_FACTOR = 2.0               # a rival's linear estimate this near the noise may reach it
BIC_DECISIVE = 10.0              # Delta BIC between two rivals that decides (Kass-Raftery)
# a candidate whose linear estimate lies this many times beyond its largest fingerprint
# level, where that fingerprint is this nonlinear, has an untrustworthy linear rank
EXTRAPOLATED_LEVEL, NONLINEAR_ETA = 2.0, 0.5
EXTRA_REFITS = 2                 # at most this many such candidates confirmed beyond the top
# a confirmation refit stops when a step gains under ~1 chi2 unit (ftol x chi2, chi2 ~ N at
# the noise): a tenth of BIC_DECISIVE, finer than any decision taken on it
REFIT_FTOL = (1e-4, 1e-3)
PROFILE_SCALES = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0)   # effect sizes x typical _profile visits
PROFILE_ITER = 4                 # free-parameter iterations at each profile point
START_BACKOFFS = 2               # a refit start where the model fails: moved back this often
FLOOR_FACTOR = 2.0               # refuse a missing-physics verdict below 2x the floor
PHI_MAX = 0.9                    # laser noise correlated over at most ~10 samples (AR(1))
S1_BAND = 1.5                    # its second differences within this factor of AR(1)'s
FINER = FINER_PRESET          # the floor's lattice: the next finer preset of the geometry
PHASE_WORDS = {"ramp": "loading ramp", "dwell": "dwell", "return": "free return"}


class DiagnoseError(ValueError):
    """A diagnosis that cannot be set up (no candidates, model failing, ...)."""


@dataclass
class FailedSolve:
    """A solve of the diagnosis that failed: its stage, what it evaluated, where and why."""
    stage: str                 # "fingerprint", "linear confirmation", "refit" or "floor"
    kind: str                  # the candidate effect (a Jacobian member, a floor check)
    values: dict[str, float]   # the parameter values of the failed solve ({} for the floor)
    message: str               # the solver's one-line message (or fit's)

    def words(self) -> str:
        """One line: what failed, at which values, and why."""
        at = ", ".join(f"{k} = {v:.4g}" for k, v in self.values.items())
        return f"{self.kind} ({self.stage}{' at ' + at if at else ''}: {self.message})"


# ============================================================================ candidates
@dataclass
class Column:
    """One fingerprint member: an effect switched on at given parameter values."""
    kind: str
    label: str
    values: dict               # every parameter of the effect in this member
    amp: tuple                 # the amplitude parameters varied in this column
    level: float               # their level between off (0) and typical (1)
    shape: dict                # shape parameters set away from typical (scan), else {}
    member: int | None = None  # index in the ensemble (None: measurement hook, post hoc)
    status: str = "ok"
    curve: list | None = None  # per measurement: model - base (m)


@dataclass
class Candidate:
    kind: str
    cls: type
    description: str
    amp: list
    shape: list
    columns: list
    pairs: list                # index pairs of columns that may be combined


def _first_line(cls) -> str:
    doc = (cls.__doc__ or cls.name).strip()
    return " ".join(doc.split("\n\n")[0].split()).split(". ")[0].rstrip(".")


def _level_value(p: Param, s: float) -> float:
    """A parameter a fraction s of the way from off to typical (geometric for log params
    whose off value is positive, e.g. a ratio with off = 1)."""
    if p.log and p.off > 0 and p.typical > 0:
        return p.off * (p.typical / p.off) ** s
    return p.off + s * (p.typical - p.off)


def _level_of(p: Param, v: float) -> float:
    """The inverse of _level_value: the fraction s of the way from off to typical at v."""
    if p.log and p.off > 0 and p.typical > 0:
        return math.log(v / p.off) / math.log(p.typical / p.off) if v > 0 else math.inf
    return (v - p.off) / (p.typical - p.off)


def _from_coefficient(p: Param, level_value: float, c: float) -> float:
    """Linear estimate: the column at level_value, scaled by c."""
    if p.log and p.off > 0 and level_value > 0:
        return p.off * (level_value / p.off) ** c
    return p.off + c * (level_value - p.off)


def _one_sided(p: Param, level_value: float) -> bool:
    """True when the parameter cannot cross its off value (c >= 0)."""
    if level_value >= p.off:
        return p.lower >= p.off
    return p.upper <= p.off


def _two_sided_ratio(p: Param) -> bool:
    """A log parameter whose off value is a positive ratio with room on both sides (the
    volumetric creep's tau_v / tau_d): switched on above or below off, with responses
    that are not mirror images (a fast volumetric relaxation saturates, a slow one does not)."""
    return p.log and p.off > 0 and p.lower < p.off < p.upper and p.typical != p.off


def _amplitude_params(cls) -> list[str]:
    """Parameters that switch the effect on by themselves (others at off)."""
    out = []
    for k, p in cls.params.items():
        vals = {q: (p.typical if q == k else cls.params[q].off) for q in cls.params}
        try:
            on = not cls([vals], None).is_off(0)
        except Exception:                         # a user class that needs its simulation
            on = p.typical != p.off
        if on:
            out.append(k)
    return out or list(cls.params)


def _scan_values(p: Param, durations) -> list[float]:
    """Scan grid of a shape parameter: a time (unit s) over the protocol's time scales
    (0.1 x the shortest ramp to 10 x the longest protocol, half-decade steps), else
    typical / 10 and x 10; values within a factor 2 of typical are left out (covered)."""
    if p.unit == "s" and durations:
        lo = max(p.lower, 0.1 * min(d[0] for d in durations))
        hi = min(p.upper, 10.0 * max(sum(d) for d in durations))
        vals = list(lo * math.sqrt(10.0) ** np.arange(0, 40))
        vals = [v for v in vals if v <= hi]
    else:
        vals = [p.typical / 10.0, p.typical * 10.0]
        vals = [min(max(v, p.lower), p.upper) for v in vals]
    vals = [v for v in vals if not (p.typical / 2 < v < 2 * p.typical)]
    if len(vals) > SCAN_POINTS:
        idx = np.round(np.linspace(0, len(vals) - 1, SCAN_POINTS)).astype(int)
        vals = [vals[i] for i in sorted(set(idx))]
    return [float(f"{v:.4g}") for v in vals]


def build_candidates(kinds=None, base_dir=None, durations=(), existing=()) -> list[Candidate]:
    """The candidate effects and their fingerprint columns (no solves).

    kinds: effect kinds (built-in names or "file.py:Class"), default every built-in one;
    durations: (ramp_s, dwell_s, return_s) per protocol, for the scan of time parameters;
    existing: kinds already in the scene (left out: one effect of a kind per scene)."""
    effect_class("second_maxwell")                # fills the registry
    kinds = list(kinds) if kinds else sorted(registry)
    out = []
    for kind in kinds:
        cls = effect_class(kind, base_dir)
        if cls.name in existing or kind in existing:
            continue
        amp = _amplitude_params(cls)
        shape = [k for k in cls.params if k not in amp]
        typ = {k: p.typical for k, p in cls.params.items()}
        off = {k: p.off for k, p in cls.params.items()}
        cols = []

        def col(label, amp_keys, s, shape_vals):
            vals = {k: (typ[k] if k in shape else off[k]) for k in cls.params}
            for a in amp_keys:
                vals[a] = _level_value(cls.params[a], s)
            vals.update(shape_vals)
            cols.append(Column(cls.name if ":" not in kind else kind, label, vals,
                               tuple(amp_keys), s, dict(shape_vals)))
            return len(cols) - 1

        joint = "+".join(amp)
        for s in LEVELS:
            col(f"{joint} at {s:g} x typical", amp, s, {})
        if len(amp) == 1 and _two_sided_ratio(cls.params[amp[0]]):
            for s in MIRROR_LEVELS:       # the other side of off: off * (off / typical)^s
                v = _level_value(cls.params[amp[0]], -s)
                col(f"{joint} = {v:.3g} (the other side of off, {s:g} x)", amp, -s, {})
        pairs = []
        if len(amp) > 1:
            alone = [col(f"{a} alone at {SCAN_LEVEL:g} x typical", [a], SCAN_LEVEL, {})
                     for a in amp]
            pairs.append(tuple(alone[:2]))
        at_scan = LEVELS.index(SCAN_LEVEL) if SCAN_LEVEL in LEVELS else None
        for q in shape:
            pq = cls.params[q]
            grid = _scan_values(pq, durations)
            idx = [col(f"{joint} at {SCAN_LEVEL:g} x typical, {q} = {v:g}", amp, SCAN_LEVEL,
                       {q: v}) for v in grid]
            if at_scan is not None:                 # the typical shape, same level
                idx.append(at_scan)
            order = sorted(idx, key=lambda i: cols[i].shape.get(q, pq.typical))
            pairs += list(zip(order[:-1], order[1:]))
        out.append(Candidate(cols[0].kind, cls, _first_line(cls), amp, shape, cols, pairs))
    if not out:
        raise DiagnoseError("no candidate effects left to test")
    return out


# ============================================================================ solves
_MEMO: dict = {}


def _solve(scene: Scene, members: list[dict], quiet=True):
    """One ensemble solve. Members that carry effects the scene lacks are run on a Simulation
    built for them (anchored to member 0); identical solves are remembered for the process."""
    key = (scene_key(scene), json.dumps(members, sort_keys=True, default=str))
    if key in _MEMO:
        return _MEMO[key]
    res = _run(scene, members, quiet)
    if any(r.interrupted for r in res):
        raise KeyboardInterrupt      # Simulation.run ends a Ctrl-C'd solve with a status
    bad = [b for b, r in enumerate(res) if r.status != "ok"]
    if bad and len(bad) < len(members) and res[0].status == "ok":
        # a member that fails can corrupt the others (Simulation._continuation hands every
        # member the equilibrium of a partial load step when one member never converges):
        # solve again with the failed members replaced by copies of the first
        again = _run(scene, [members[0] if b in bad else m for b, m in enumerate(members)],
                     quiet)
        if any(r.interrupted for r in again):
            raise KeyboardInterrupt
        res = [res[b] if b in bad else again[b] for b in range(len(members))]
    _MEMO[key] = res
    while len(_MEMO) > 16:
        _MEMO.pop(next(iter(_MEMO)))
    return res


def _run(scene, members, quiet):
    """Member 0 is the reference (the base, a linearised refit): the others, perturbations
    of it, are anchored to it (Simulation's anchor)."""
    if any("effects" in m for m in members):
        from .simulate import Simulation
        return Simulation(scene, members, quiet=quiet, anchor=True).run()
    return solve_members(scene, members, quiet, anchor=True)


def _effect_dicts(scene: Scene) -> list[dict]:
    """The scene's effects as override dicts, user files with absolute paths."""
    base_dir = Path(scene.source).parent if scene.source else None
    return [{"kind": _kind_for_scene(e.kind, base_dir), **e.params} for e in scene.effects]


def _freeparam_members(scene, params, h=JAC_STEP):
    out = []
    for p in params:
        out.append({k: p.value * math.exp(h) for k in p.keys})
    return out


@dataclass
class Fingerprints:
    """The model side of a diagnosis: base curve, Jacobian and effect columns per measurement."""
    scene: Scene                # the fitted base (with the solves' tolerance / lattice)
    free: list
    params: list                # fit.FreeParam of each free name
    candidates: list
    measurements: list          # the Measurement objects (times and protocols used)
    base: list                  # per measurement: base model at the measured times (m)
    jac: list                   # per measurement: (n_t, n_free) d model / d ln p (m)
    n_members: int
    wall_s: float
    failed: list = field(default_factory=list)
    extra: list = field(default_factory=list)   # per protocol: RunResults of extra_members
    column_lattice: str | None = None           # the preset of jac and the columns if not
    #                                             the scene's (fingerprints' jacobian_lattice)
    column_scale: list = field(default_factory=list)   # per measurement: their scale factor
    left_out: list = field(default_factory=list)       # FailedSolve: candidates that cannot
    #                                                    run on the scene's geometry


def fingerprints(scene_fitted, measurements, free, candidates=None, lattice=None,
                 quiet=True, tolerance=FIT_TOLERANCE, extra_members=None,
                 jacobian_lattice=None) -> Fingerprints:
    """One ensemble solve per protocol: the fitted base, its free-parameter perturbations and
    every candidate column (measurement-hook effects are applied to the base curve after
    the run: they only transform it). extra_members (override dicts) are solved along and
    returned in `extra` (synthetic truths for tests and demos: one solve instead of two).
    jacobian_lattice: the free-parameter Jacobian and the columns (changes of the curve,
    like the fit's Jacobian) from this cheaper preset, scaled by fit.lattice_scale; the base
    curve (the residual) on the scene's lattice."""
    t0 = time.time()
    scene = scene_fitted if isinstance(scene_fitted, Scene) else load_scene(scene_fitted)
    ms = as_measurements(measurements)
    if not ms:
        raise DiagnoseError("no measurements to diagnose")
    base = loop_scene(scene, lattice, tolerance)
    params = [resolve_free(base, n) for n in free]
    durations = [((m.protocol or base.schedule).ramp_s, (m.protocol or base.schedule).dwell_s,
                  (m.protocol or base.schedule).return_s) for m in ms]
    base_dir = Path(scene.source).parent if scene.source else None
    existing = {effect_class(e.kind, base_dir).name for e in scene.effects}
    cands = candidates if (candidates and isinstance(candidates[0], Candidate)) else \
        build_candidates(candidates, base_dir, durations, existing)
    cands, left_out = candidates_for_geometry(cands, base)
    if not cands:
        raise DiagnoseError("no candidate effect runs on the axisymmetric lattice: "
                            + "; ".join(f.message for f in left_out))
    have = _effect_dicts(base)
    members = [{}] + _freeparam_members(base, params)
    for c in cands:
        for col in c.columns:
            col.curve, col.status, col.member = [], "ok", None
            if c.cls.hook != "measurement":
                col.member = len(members)
                members.append({"effects": have + [{"kind": _kind_for_scene(c.kind, base_dir),
                                                    **col.values}]})
    n_own = len(members)
    extra_m = [dict(m) for m in (extra_members or [])]
    if jacobian_lattice and jacobian_lattice not in LATTICE_PRESETS:
        raise DiagnoseError(f"jacobian_lattice: unknown preset {jacobian_lattice!r}; allowed: "
                            f"{', '.join(LATTICE_PRESETS)}")
    cheap = jacobian_lattice if jacobian_lattice not in (None, base.lattice.preset) else None
    failed, extra, per_m, scale = [], [], {}, {}
    from .simulate import apply_overrides
    for g in protocol_groups(base, ms):
        if cheap:
            head = _solve(g.scene, [{}] + extra_m, quiet)
            res = _solve(apply_overrides(g.scene, {"lattice.preset": cheap}), members, quiet)
            r0, extra_g = head[0], head[1:]
        else:
            res = _solve(g.scene, members + extra_m, quiet)
            r0, extra_g = res[0], res[n_own:]
        extra.append(extra_g)
        for r, where in ((r0, ""), (res[0], f" (the {cheap} lattice of the fingerprints)")):
            if r.status != "ok":
                raise DiagnoseError(f"the fitted base model fails on the protocol of "
                                    f"{g.measurements[0].name}{where}: {r.status}")
        failed += [(b, r.status) for b, r in enumerate(res[:n_own]) if r.status != "ok"]
        for m in g.measurements:
            u0, ur = sample_model(r0, m), sample_model(res[0], m)
            # a cheaper lattice is stiffer: its changes of the curve are scaled by the ratio
            # of the two base curves (least squares), so that the linear estimates' sizes
            # are the scene lattice's to first order (one common factor: the explained
            # fractions stay the cheap columns')
            scale[id(m)] = fitmod.lattice_scale(u0, ur) if cheap else 1.0

            def change(i):
                return (sample_model(res[i], m) - ur) * scale[id(m)]
            J = [(change(1 + j) if res[1 + j].status == "ok" else np.zeros_like(u0))
                 / JAC_STEP for j in range(len(params))]
            per_m[id(m)] = (u0, np.column_stack(J) if J else np.zeros((u0.size, 0)))
            for c in cands:
                for col in c.columns:
                    if col.member is None:
                        curve = _observe_post_hoc(c.cls, col.values, r0, g.scene, m)
                    elif res[col.member].status != "ok":
                        col.status = res[col.member].status
                        curve = np.zeros_like(u0)
                    else:
                        curve = change(col.member)
                    col.curve.append((id(m), curve))
    for c in cands:                              # measurement order
        for col in c.columns:
            got = dict(col.curve)
            col.curve = [got[id(m)] for m in ms]
    return Fingerprints(base, list(free), params, cands, ms, [per_m[id(m)][0] for m in ms],
                        [per_m[id(m)][1] for m in ms], n_own, time.time() - t0, failed, extra,
                        cheap, [scale[id(m)] for m in ms], left_out)


def _kind_for_scene(kind: str, base_dir) -> str:
    """A user effect "file.py:Class" with an absolute path (members lose the scene's folder)."""
    if ":" in kind:
        file, cls = kind.rsplit(":", 1)
        path = Path(file)
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        return f"{path.resolve()}:{cls}"
    return kind


class _SimView:
    """What a measurement-hook effect sees of the simulation when applied after the run."""

    def __init__(self, scene):
        self.base, self.scenes, self.B = scene, [scene], 1


def _observe_post_hoc(cls, values, res, scene, m):
    """A measurement effect applied to the base run (exact: it only transforms the curve)."""
    e = cls([values], _SimView(scene))
    obs = e.observe(res.time_s, res.deflection_m, scene.schedule, 0)
    return res.deflection_at(m.time_s, np.asarray(obs, float)) - sample_model(res, m)


# ============================================================================ analysis
def _stack(lst):
    return np.concatenate(lst) if lst else np.zeros(0)


def _projector(Jw):
    """Orthonormal basis Q of the column space of W J (rank-revealing)."""
    if Jw.shape[1] == 0:
        return np.zeros((Jw.shape[0], 0))
    U, s, _ = np.linalg.svd(Jw, full_matrices=False)
    keep = s > 1e-10 * max(s[0], 1e-300)
    return U[:, keep]


def _perp(Q, x):
    return x - Q @ (Q.T @ x) if Q.shape[1] else x.copy()


def _bounded_lstsq(A, b, lower):
    """min |A c - b| with c_j >= 0 where lower[j] (the physical sign), else free."""
    from scipy.optimize import lsq_linear
    if A.shape[1] == 0:
        return np.zeros(0)
    lo = np.where(lower, 0.0, -np.inf)
    if not np.any(lower):
        return np.linalg.lstsq(A, b, rcond=None)[0]
    return lsq_linear(A, b, bounds=(lo, np.full(A.shape[1], np.inf)), method="bvls").x


def _structure(ms, resid, fp):
    out = []
    for m, r in zip(ms, resid):
        proto = m.protocol or fp.scene.schedule
        st = cmp.structure_test(r, m.time_s, cmp.phase_of(m.time_s, proto))
        met = cmp.metrics(m.time_s, m.deflection_m, m.deflection_m - r, proto, m.sigma_m)
        out.append({"name": m.name, "structure": st, "metrics": met})
    return out


def analyse(fp: Fingerprints, measurements=None, top=3) -> dict:
    """Rank the candidates against the data (linear algebra on the fingerprints, no solves).

    measurements: data on the same times and protocols as the fingerprints' (default theirs;
    their spikes are listed, not dropped: that would change the times).
    Per candidate: `explained` (EF, the fraction of the residual after projection),
    `explained_excess` (the fraction of its part above the noise: chi2 - (N - n_free)),
    the chosen columns and coefficients, `estimate` (effect parameters, linear) with
    `estimate_se`, the predicted RMSE, the linearised Delta BIC and `nonlinearity`.
    """
    ms = (as_measurements(measurements, drop_spikes=False) if measurements is not None
          else fp.measurements)
    if len(ms) != len(fp.measurements) or any(
            a.time_s.shape != b.time_s.shape or not np.allclose(a.time_s, b.time_s)
            for a, b in zip(ms, fp.measurements)):
        raise DiagnoseError("the data must be sampled at the fingerprints' times (same "
                            "measurements, other values); run fingerprints() for new times")
    s = _stack([measurement_sigma(m)[0] for m in ms])
    d = _stack([m.deflection_m for m in ms])
    m0 = _stack(fp.base)
    J = np.vstack(fp.jac) if fp.jac else np.zeros((d.size, 0))
    N, p = d.size, J.shape[1]
    r = d - m0
    rw = r / s
    Jw = J / s[:, None]
    Q = _projector(Jw)
    rp = _perp(Q, rw)                          # weighted residual of the linearised base refit
    dtheta = np.linalg.lstsq(Jw, rw, rcond=None)[0] if p else np.zeros(0)
    r_lin = r - J @ dtheta if p else r.copy()
    chi2_actual, chi2_lin = float(rw @ rw), float(rp @ rp)
    excess = chi2_lin - (N - Q.shape[1])        # chi2 above what white noise would leave
    splits = np.cumsum([m.time_s.size for m in ms])[:-1]
    resid_lin = np.split(r_lin, splits)
    per = _structure(ms, resid_lin, fp)
    systematic = any(not e["structure"]["verdict"].startswith("consistent") for e in per)
    rows = []
    for c in fp.candidates:
        row = _rank_candidate(c, Q, Jw, rw, rp, s, N, chi2_lin, excess, splits)
        row.setdefault("kind", c.kind)
        row.setdefault("description", c.description)
        row.setdefault("artefact", bool(getattr(c.cls, "artefact", False)))
        rows.append(row)
    rows.sort(key=lambda row: -row["explained"])
    for i, row in enumerate(rows):
        row["rank"] = i + 1
    return {"n_points": N, "noise_m": float(np.sqrt(np.mean(s ** 2))),
            "failed": _fingerprint_failures(fp),
            "chi2_actual": chi2_actual, "chi2_lin": chi2_lin, "chi2_excess": excess,
            "rmse_actual_m": float(np.sqrt(np.mean(r ** 2))),
            "rmse_lin_m": float(np.sqrt(np.mean(r_lin ** 2))),
            "dtheta_ln": dtheta.tolist(), "residual_lin": resid_lin,
            "residual_actual": np.split(r, splits), "per_measurement": per,
            "systematic": systematic, "ranking": rows, "top": [x["kind"] for x in rows[:top]],
            "correlated_noise": correlated_noise(resid_lin, [m.time_s for m in ms]),
            "free": list(fp.free), "sigma": np.split(s, splits),
            "data_m": [m.deflection_m for m in ms], "time_s": [m.time_s for m in ms]}


def candidates_for_geometry(cands, scene) -> tuple[list, list]:
    """The candidates whose every column (and so every refit) keeps the scene's symmetry,
    and a FailedSolve for each one left out (on the ring lattice: unequal pre-tension
    columns, a user effect that does not declare itself axisymmetric)."""
    if scene.geometry != "axisymmetric":
        return list(cands), []
    keep, out = [], []
    for c in cands:
        why = next((w for col in c.columns
                    if (w := c.cls([dict(col.values)], None).axisymmetric_problem())), None)
        if why is None:
            keep.append(c)
        else:
            out.append(FailedSolve("fingerprint", c.kind, {}, f"left out on the axisymmetric "
                                   f"lattice ({why}); a quarter lattice (--lattice standard) "
                                   "tests it"))
    return keep, out


def _fingerprint_failures(fp: Fingerprints) -> list[FailedSolve]:
    """The fingerprint members whose solve failed: effect columns (the candidate is ranked
    on the others) and free-parameter Jacobian members (their column is set to 0)."""
    out = list(fp.left_out) + [FailedSolve("fingerprint", c.kind, dict(col.values), col.status)
                               for c in fp.candidates for col in c.columns
                               if col.status != "ok"]
    jac = dict((b, st) for b, st in fp.failed if 1 <= b <= len(fp.params))
    for b, st in sorted(jac.items()):
        p = fp.params[b - 1]
        out.append(FailedSolve("fingerprint", f"the Jacobian member of {p.name}",
                               {p.name: p.value * math.exp(JAC_STEP)}, st))
    return out


def correlated_noise(residuals, times) -> dict:
    """Is a residual that fails the white-noise test short-range correlated laser noise (a
    sensor's internal filter: AR(1), e_i = phi e_i-1 + w_i) rather than a misfit?

    Per measurement: phi = the residual's lag-1 autocorrelation, sigma its std. Consistent
    when 0 < phi <= PHI_MAX (correlation time -dt / ln phi of at most ~10 samples: a creep
    misfit is smooth, phi -> 1), the prewhitened residual r_i - phi r_i-1 passes the
    structure test (a smooth misfit or a pulse survives prewhitening), and the variance of
    the residual's second differences (robust) is within S1_BAND of AR(1)'s
    sigma^2 (6 - 8 phi + 2 phi^2) (the high frequencies are those of the same process).
    The second-difference noise estimate of white noise undercounts such noise
    (by sqrt(1 - 4 phi / 3 + phi^2 / 3)), so its residual looks systematic."""
    per = []
    for r, t in zip(residuals, times):
        r = np.asarray(r, float)
        rc = r - r.mean()
        if r.size < 20 or not np.any(rc):
            per.append({"consistent": False, "phi": 0.0, "why": "too short"})
            continue
        phi = float(rc[1:] @ rc[:-1] / (rc @ rc))
        sigma = float(np.std(r))
        s1 = 6.0 * cmp.estimate_noise(r) ** 2      # robust variance of second differences
        s1_ratio = s1 / max(sigma ** 2 * (6.0 - 8.0 * phi + 2.0 * phi ** 2), 1e-300)
        white = cmp.structure_test(r[1:] - phi * r[:-1])
        dt = float(np.median(np.diff(np.asarray(t, float))))
        ok = (0.0 < phi <= PHI_MAX and white["verdict"] == "consistent with noise"
              and 1.0 / S1_BAND <= s1_ratio <= S1_BAND)
        per.append({"consistent": bool(ok), "phi": phi, "sigma_m": sigma, "s1_ratio": s1_ratio,
                    "corr_time_s": -dt / math.log(phi) if 0 < phi < 1 else math.inf,
                    "whitened_ljung_box_p": white["ljung_box_p"],
                    "whitened_verdict": white["verdict"]})
    return {"per_measurement": per, "consistent": bool(per) and all(p["consistent"]
                                                                    for p in per)}


def _rank_candidate(c, Q, Jw, rw, rp, s, N, chi2_lin, excess, splits) -> dict:
    """The best column (or pair) of one candidate by linearised BIC, and what it predicts."""
    cols = [col for col in c.columns if col.status == "ok"]
    if not cols:
        return {"explained": 0.0, "explained_excess": 0.0,
                "status": "every fingerprint run failed: " + c.columns[0].status}
    Fw = {id(col): _stack(col.curve) / s for col in cols}
    Fp = {k: _perp(Q, v) for k, v in Fw.items()}
    combos = [[col] for col in cols if np.any(Fp[id(col)])]
    for i, j in c.pairs:
        a, b = c.columns[i], c.columns[j]
        if a.status == "ok" and b.status == "ok":
            fa, fb = Fp[id(a)], Fp[id(b)]
            na, nb = np.linalg.norm(fa), np.linalg.norm(fb)
            if na > 0 and nb > 0 and abs(fa @ fb) / (na * nb) < 0.995:   # not collinear
                combos.append([a, b])
    if not combos:
        return {"explained": 0.0, "explained_excess": 0.0,
                "status": "switching it on does not change the model"}
    best, singles, fits = None, [], {}
    for combo in combos:
        A = np.column_stack([Fp[id(col)] for col in combo])
        lower = np.array([all(_one_sided(c.cls.params[k], col.values[k]) for k in col.amp)
                          for col in combo])
        coef = _bounded_lstsq(A, rp, lower)
        e = rp - A @ coef
        chi2 = float(e @ e)
        ef = 1.0 - chi2 / chi2_lin if chi2_lin > 0 else 0.0
        item = {"combo": combo, "coef": coef, "chi2": chi2, "explained": ef,
                "bic_lin": chi2 + len(combo) * math.log(N), "A": A}
        if len(combo) == 1:
            singles.append({"column": combo[0].label, "explained": ef, "coef": float(coef[0])})
            fits[id(combo[0])] = (chi2, float(coef[0]))
        if best is None or item["bic_lin"] < best["bic_lin"]:
            best = item
    combo, coef = best["combo"], best["coef"]
    Fc = np.column_stack([Fw[id(col)] for col in combo])
    beta_J = (np.linalg.lstsq(Jw, rw - Fc @ coef, rcond=None)[0] if Jw.shape[1]
              else np.zeros(0))
    e_w = rw - Jw @ beta_J - Fc @ coef
    A_full = np.column_stack([Jw, Fc])
    dof = max(N - A_full.shape[1], 1)
    cov_c = (np.linalg.pinv(A_full.T @ A_full) * float(e_w @ e_w) / dof)[-len(combo):,
                                                                        -len(combo):]
    est = _estimate(c, combo, coef)
    se = _estimate_se(c, combo, coef, cov_c, est)
    fam = _family_fit(c, Fp, rp, Fw)
    ef, chi2_best, how = best["explained"], best["chi2"], "columns"
    if fam is not None:
        for k, v in fam["estimate"].items():     # keep the columns' relative uncertainty
            if k in se and est.get(k) and math.isfinite(se[k]):
                se[k] = abs(se[k] * v / est[k])
        est = fam["estimate"]                    # and the free parameters' step with it
        if Jw.shape[1]:
            beta_J = np.linalg.lstsq(Jw, rw - fam["column_w"], rcond=None)[0]
        ef_fam = 1.0 - fam["chi2"] / chi2_lin if chi2_lin > 0 else 0.0
        if ef_fam > ef and fam["chi2"] + 2 * math.log(N) < best["bic_lin"]:
            ef, chi2_best, how = ef_fam, fam["chi2"], f"interpolated in {fam['param']}"
            e_w = fam["residual"]                # = rw - Jw beta - F c at the optimum beta
    gain = chi2_lin - chi2_best
    in_range = bool(np.all(np.abs(beta_J) <= MAX_LINEAR_STEP)) and all(
        c.cls.params[k].lower <= v <= c.cls.params[k].upper for k, v in est.items()
        if v != c.cls.params[k].off)
    return {"kind": c.kind, "description": c.description, "explained": ef, "fit": how,
            "linear_in_range": in_range,
            "explained_excess": (float(min(gain / excess, 1.0)) if excess > 0 else 0.0),
            "columns": [col.label for col in combo], "coef": coef.tolist(), "k": len(combo),
            "tied": [list(col.amp) for col in combo if len(col.amp) > 1],
            "interchangeable": _interchangeable(c, Fw),
            "delta_bic_lin": best["bic_lin"] - chi2_lin,
            "rmse_pred_m": float(np.sqrt(np.mean((e_w * s) ** 2))),
            "estimate": est, "estimate_se": se, "singles": singles,
            "dtheta_ln": beta_J.tolist(), "nonlinearity": _nonlinearity(c, Fp),
            "level_of_estimate": _level_of_estimate(c, est),
            "explained_curve_m": np.split(s * (rp - e_w), splits), "status": "ok",
            "trials": [{"estimate": est_t, "dtheta_ln": (np.linalg.lstsq(
                Jw, rw - col_t, rcond=None)[0].tolist() if Jw.shape[1] else [])}
                for est_t, col_t in (fam["trials"] if fam is not None else [])]}


def _interchangeable(c: Candidate, Fw) -> list:
    """Amplitude parameters whose own ("alone") columns at one level give the same curves
    (within 1e-3): the data cannot tell them apart, only their pattern (sigma_x and sigma_y
    seen from the jet axis of a lattice symmetric in x and y)."""
    alone = [col for col in c.columns if len(col.amp) == 1 and not col.shape
             and len(c.amp) > 1 and id(col) in Fw]
    out = []
    for i, a in enumerate(alone):
        for b in alone[i + 1:]:
            fa, fb = Fw[id(a)], Fw[id(b)]
            if a.level == b.level and np.linalg.norm(fa) > 0 and \
                    np.linalg.norm(fa - fb) <= 1e-3 * np.linalg.norm(fa):
                out.append([a.amp[0], b.amp[0]])
    return out


def _estimate(c: Candidate, combo, coef) -> dict:
    """Effect parameter values from the coefficients of the chosen columns (linear).

    One column: each amplitude parameter scaled from its level by c, shape values as in the
    column. Two scan points of a shape parameter q: amplitude from c1 + c2, q from the
    coefficient-weighted geometric mean. Two single-parameter columns: each on its own."""
    vals = dict(combo[0].values)
    coef = np.asarray(coef, float)
    qs = set(combo[0].shape) | (set(combo[1].shape) if len(combo) > 1 else set())
    if len(combo) == 2 and combo[0].amp == combo[1].amp and qs:
        q = next(iter(qs))
        v = [col.shape.get(q, c.cls.params[q].typical) for col in combo]
        w = np.maximum(coef, 0.0)
        tot = float(w.sum())
        if tot > 0:
            vals[q] = float(math.exp(sum(wi * math.log(vi) for wi, vi in zip(w, v)) / tot))
        for a in combo[0].amp:
            vals[a] = _from_coefficient(c.cls.params[a], combo[0].values[a], tot)
    else:
        for col, cf in zip(combo, coef):
            for a in col.amp:
                vals[a] = _from_coefficient(c.cls.params[a], col.values[a], float(cf))
            vals.update(col.shape)
    return {k: float(v) for k, v in vals.items()}


def _family(c: Candidate, Fp) -> tuple:
    """The candidate's columns that sample one nonlinear family, as (parameter, nodes):
    the scan of a shape parameter at SCAN_LEVEL, else the levels of a single amplitude
    parameter. nodes: [(ln value, projected weighted column, column)], sorted."""
    if c.shape:
        q = c.shape[0]
        p = c.cls.params[q]
        fam = [col for col in c.columns if id(col) in Fp and col.level == SCAN_LEVEL
               and col.amp == tuple(c.amp) and set(col.shape) <= {q}]
        nodes = sorted(((math.log(col.shape.get(q, p.typical)), Fp[id(col)], col)
                        for col in fam), key=lambda x: x[0])
        return q, nodes
    if len(c.amp) == 1:
        a = c.amp[0]
        p = c.cls.params[a]
        fam = [col for col in c.columns if id(col) in Fp and not col.shape
               and col.amp == (a,) and col.values[a] > 0]
        if p.log and p.off == 0:
            nodes = sorted(((math.log(col.values[a]), Fp[id(col)], col) for col in fam),
                           key=lambda x: x[0])
            return a, nodes
        if _two_sided_ratio(p):           # x = ln(a / off), the model itself at x = 0: 0
            nodes = [(math.log(col.values[a] / p.off), Fp[id(col)], col) for col in fam]
            nodes.append((0.0, np.zeros_like(nodes[0][1]), None))
            return a, sorted(nodes, key=lambda x: x[0])
    return None, []


def _interp_family(nodes, x):
    """Piecewise-quadratic (Lagrange, the 3 nearest nodes) interpolation in x; beyond the
    nodes the end node's vector."""
    xs = [n[0] for n in nodes]
    if x <= xs[0]:
        return nodes[0][1]
    if x >= xs[-1]:
        return nodes[-1][1]
    i = int(np.clip(np.searchsorted(xs, x), 1, len(xs) - 2))
    (x0, g0, _), (x1, g1, _), (x2, g2, _) = nodes[i - 1:i + 2]
    l0 = (x - x1) * (x - x2) / ((x0 - x1) * (x0 - x2))
    l1 = (x - x0) * (x - x2) / ((x1 - x0) * (x1 - x2))
    l2 = (x - x0) * (x - x1) / ((x2 - x0) * (x2 - x1))
    return l0 * g0 + l1 * g1 + l2 * g2


def _family_fit(c: Candidate, Fp, rp, Fw=None) -> dict | None:
    """A nonlinear one-parameter fit on the fingerprints themselves (no solve).

    Shape family (tau2 at SCAN_LEVEL): min over (A >= 0, x = ln q) of |rp - A G(x)|, G the
    columns interpolated in x. Amplitude family (the levels of one parameter a): the model is
    a H(ln a) with H = column / level value interpolated (constant for an effect linear in a,
    so the minimum is then the linear estimate), min over ln a, a factor 4 beyond the
    levels allowed. Returns the estimate, its chi2 and the parameter, or None."""
    q, nodes = _family(c, Fp)
    if q is None or len(nodes) < 3:
        return None
    shape = q in c.shape
    ratio = not shape and _two_sided_ratio(c.cls.params[q])
    per_unit = not shape and not ratio
    if per_unit:                                    # per unit of the parameter
        nodes = [(x, g / math.exp(x), col) for x, g, col in nodes]

    def chi(x):
        G = _interp_family(nodes, x)
        if shape:
            gg = float(G @ G)
            A = max(float(rp @ G) / gg, 0.0) if gg > 0 else 0.0
        else:
            A = 1.0 if ratio else math.exp(x)
        e = rp - A * G
        return float(e @ e), A

    lo, hi = nodes[0][0], nodes[-1][0]
    if per_unit:               # a ratio's end nodes are held beyond them: no extension
        lo, hi = lo - math.log(4.0), hi + math.log(4.0)
    grid = np.linspace(lo, hi, 201)
    vals = [chi(x)[0] for x in grid]
    k = int(np.argmin(vals))
    a_, b_ = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    g = (math.sqrt(5) - 1) / 2
    for _ in range(40):                                  # golden section
        x1, x2 = b_ - g * (b_ - a_), a_ + g * (b_ - a_)
        if chi(x1)[0] < chi(x2)[0]:
            b_ = x2
        else:
            a_ = x1
    xs = 0.5 * (a_ + b_)
    if not shape and min(xs - lo, hi - xs) < 1e-3:
        return None            # the amplitude wants to leave the levels: the linear estimate
    col = next(n[2] for n in nodes if n[2] is not None)
    off = c.cls.params[q].off if ratio else 1.0

    def estimate_at(x):
        A = chi(x)[1]
        est = dict(col.values)
        est[q] = float(off * math.exp(x))
        if shape:
            for a in c.amp:
                est[a] = _from_coefficient(c.cls.params[a], col.values[a], A)
        return {k_: float(v) for k_, v in est.items()}

    chi2, A = chi(xs)
    e = rp - A * _interp_family(nodes, xs)
    out = {"estimate": estimate_at(xs), "chi2": chi2, "x": float(math.exp(xs)), "param": q,
           "residual": e, "trials": []}
    if Fw is not None:                    # the same interpolation, not projected
        unp = [(x, (Fw[id(col)] if col is not None else 0.0 * g)
                / (math.exp(x) if per_unit else 1.0), col) for x, g, col in nodes]
        col_at = lambda x: chi(x)[1] * _interp_family(unp, x)  # noqa: E731
        out["column_w"] = col_at(xs)
        out["trials"] = [(estimate_at(xs + d), col_at(xs + d)) for d in TRIALS]
    return out


def _estimate_se(c: Candidate, combo, coef, cov_c, est) -> dict:
    """Standard errors of the estimated parameters: the coefficients' covariance propagated
    through _estimate (numerical derivative). Parameters the columns do not estimate
    (a shape at a single scan point) get nan."""
    coef = np.asarray(coef, float)
    keys = list(est)
    G = np.zeros((len(keys), coef.size))
    for j in range(coef.size):
        h = 1e-6 * max(abs(coef[j]), 1e-3)
        cp = coef.copy()
        cp[j] += h
        e2 = _estimate(c, combo, cp)
        G[:, j] = [(e2[k] - est[k]) / h for k in keys]
    var = np.einsum("ij,jk,ik->i", G, cov_c, G)
    out = {}
    for i, k in enumerate(keys):
        out[k] = float(math.sqrt(max(var[i], 0.0))) if np.any(G[i]) else math.nan
    return out


def _level_of_estimate(c: Candidate, est) -> float:
    """How far out the linear estimate lies, in units of the typical size (the largest
    fingerprint level, 1): the largest |s| of its amplitude parameters (_level_value's s)."""
    levels = [abs(_level_of(c.cls.params[q], est[q])) for q in c.amp
              if math.isfinite(est.get(q, math.nan))
              and c.cls.params[q].typical != c.cls.params[q].off]
    return max(levels, default=0.0)


def _rank_untrustworthy(row) -> bool:
    """A linear rank that says little: the estimate extrapolates a strongly nonlinear
    fingerprint far beyond its levels (a pre-tension of 18 kPa seen through columns of
    1.25-5 kPa explained 4 % where its refit may explain all)."""
    eta = max((x["eta"] for x in row.get("nonlinearity", [])), default=0.0)
    return (row.get("level_of_estimate", 0.0) > EXTRAPOLATED_LEVEL
            and eta > NONLINEAR_ETA)


def _nonlinearity(c: Candidate, Fp) -> list:
    """|F(s1) - (s1/s2) F(s2)| / |F(s1)| between consecutive levels of the joint column."""
    out = []
    lev = [col for col in c.columns if not col.shape and col.amp == tuple(c.amp)
           and col.status == "ok" and col.level > 0]
    for a, b in zip(lev[:-1], lev[1:]):
        fa, fb = Fp.get(id(a)), Fp.get(id(b))
        if fa is None or fb is None or not np.any(fa):
            continue
        out.append({"levels": (a.level, b.level),
                    "eta": float(np.linalg.norm(fa - (a.level / b.level) * fb) /
                                 np.linalg.norm(fa))})
    return out


# ============================================================================ floor
def error_floor(fp: Fingerprints, which=("steps", "solver", "lattice"), quiet=True) -> dict:
    """Re-run the fitted base with halved steps, a 10x tighter tolerance, the next finer
    lattice; per variant the max and RMS change of the model at the measured times and the
    RMS change after projecting out the free parameters (what a re-fit cannot absorb).
    A variant whose run fails is recorded ("failed": a FailedSolve) and left out of the
    floor, which the others give."""
    ms = fp.measurements
    sig = _stack([measurement_sigma(m)[0] for m in ms])
    J = np.vstack(fp.jac) if fp.jac else np.zeros((sig.size, 0))
    Q = _projector(J / sig[:, None])
    base = _stack(fp.base)
    out = {"variants": {}, "which": list(which)}
    sc = fp.scene
    for v in which:
        ov = {}
        if v == "steps":
            s = sc.schedule
            if s.adaptive:
                ov["schedule.adaptive_tol"] = s.adaptive_tol / 4
                label = f"adaptive_tol {s.adaptive_tol:g} -> {s.adaptive_tol / 4:g}"
            else:
                ov.update({"schedule.dt_ramp_s": s.dt_ramp_s / 2,
                           "schedule.dt_dwell_s": s.dt_dwell_s / 2,
                           "schedule.dt_return_s": s.dt_return_s / 2})
                if s.return_growth > 1:
                    ov["schedule.return_growth"] = math.sqrt(s.return_growth)
                    ov["schedule.dt_return_first_s"] = (s.dt_return_first_s or
                                                        10 * s.dt_dwell_s) / 2
                label = "fixed steps halved"
        elif v == "solver":           # both stopping rules: relative and the absolute floor
            ov["solver.tolerance"] = sc.solver.tolerance / 10
            ov["solver.residual_floor_N"] = sc.solver.residual_floor_N / 10
            label = (f"solver tolerance {sc.solver.tolerance:g} -> {sc.solver.tolerance / 10:g}"
                     f", floor {sc.solver.residual_floor_N:g} -> "
                     f"{sc.solver.residual_floor_N / 10:g} N")
        elif v == "lattice":
            nxt = FINER.get(sc.lattice.preset)
            if nxt is None:
                out["variants"][v] = {"label": f"no finer preset than {sc.lattice.preset}"}
                continue
            ov["lattice.preset"] = nxt
            label = f"lattice {sc.lattice.preset} -> {nxt}"
        else:
            raise DiagnoseError(f"error floor variant {v!r}; allowed: steps, solver, lattice")
        from .simulate import apply_overrides
        t0 = time.time()
        variant = apply_overrides(sc, ov)
        curves, failed = [], None
        for g in protocol_groups(variant, ms):
            res = _solve(g.scene, [{}, {}], quiet)[0]
            if res.status != "ok":
                failed = FailedSolve("floor", label, {}, res.status)
                break
            for m in g.measurements:
                curves.append((m, sample_model(res, m)))
        if failed is not None:
            out["variants"][v] = {"label": label, "failed": failed}
            continue
        order = {id(m): i for i, m in enumerate(ms)}
        curves.sort(key=lambda x: order[id(x[0])])
        dm = _stack([c for _, c in curves]) - base
        dp = _perp(Q, dm / sig) * sig
        out["variants"][v] = {"label": label, "max_abs_m": float(np.max(np.abs(dm))),
                              "rms_m": float(np.sqrt(np.mean(dm ** 2))),
                              "rms_after_refit_m": float(np.sqrt(np.mean(dp ** 2))),
                              "change_m": dm, "change_perp_m": dp, "wall_s": time.time() - t0}
    vals = [x["rms_after_refit_m"] for x in out["variants"].values() if "rms_m" in x]
    out["floor_m"] = float(math.sqrt(sum(v * v for v in vals))) if vals else 0.0
    out["floor_raw_max_m"] = max((x["max_abs_m"] for x in out["variants"].values()
                                  if "rms_m" in x), default=0.0)
    return out


def floor_share(ana: dict, floor: dict) -> dict:
    """How much of the residual the numerical floor explains: the residual of the linearised
    base refit against the floor's curves after the same refit (one per variant), each
    scaled by a coefficient within +-FLOOR_FACTOR (a finer run's change is the leading part
    of the discretisation error; twice it bounds the rest). Returns the coefficients, the
    explained fraction and the RMS left."""
    from scipy.optimize import lsq_linear
    r = _stack(ana["residual_lin"])
    s = _stack(ana["sigma"])
    cols = [v["change_perp_m"] for v in floor.get("variants", {}).values()
            if v.get("change_perp_m") is not None and np.any(v["change_perp_m"])]
    if not cols or not np.any(r):
        return {"coef": [], "explained": 0.0, "rms_after_m": float(np.sqrt(np.mean(r ** 2)))}
    D = np.column_stack(cols)
    sol = lsq_linear(D / s[:, None], r / s, bounds=(-FLOOR_FACTOR, FLOOR_FACTOR))
    left = r - D @ sol.x
    return {"coef": sol.x.tolist(),
            "explained": float(1.0 - np.sum((left / s) ** 2) / np.sum((r / s) ** 2)),
            "rms_after_m": float(np.sqrt(np.mean(left ** 2)))}


# ============================================================================ confirmation
def _aic_bic(chi2, k, N):
    return chi2 + 2 * k, chi2 + k * math.log(N)


def _effect_free_params(c: Candidate, row) -> list[str]:
    """The effect's parameters the data determine: its amplitudes and (estimated from the
    scan) its shape parameters, those away from their off value (positive ones for log
    parameters); the rest stay at the estimate."""
    names = list(c.amp) + list(c.shape)
    return [n for n in names if n in row["estimate"] and row["estimate"][n] != c.cls.params[n].off
            and (row["estimate"][n] > 0 or not c.cls.params[n].log)]


def _fit_free(names, est) -> list[str]:
    """Of those, the ones fit.fit refits: every nonzero one (it works in ln(p / p_start),
    keeping the sign: a downward sensor drift is refitted as a negative value; holding it at
    its linear estimate froze it for a later round, where a second drift-like effect then
    could not be found)."""
    return [n for n in names if est.get(n, 0) != 0]


def _a_little(p: Param, like: float) -> float:
    """The effect switched on a little (the smallest fingerprint level), on the side of off
    where `like` lies (a signed parameter estimated below 0 is started below 0)."""
    v = _level_value(p, LEVELS[-1])
    return p.off - (v - p.off) if like < 0 <= p.off and not p.log else v


def _start_and_bounds(c: Candidate, row, names) -> tuple[dict, dict]:
    """Start at the linear estimate (inside the effect's bounds), bounds the effect's."""
    start, bounds = {}, {}
    for k in names:
        p = c.cls.params[k]
        v = row["estimate"][k]
        if math.isfinite(v) and v < 0:        # a signed parameter below 0 stays below 0
            lo, hi = p.lower, min(p.upper, 0.0)
            v = min(max(v, lo / 1.05), hi * 1.05 if hi < 0 else v)
        else:
            lo, hi = max(p.lower, 1e-300), p.upper
            if not (math.isfinite(v) and v > 0 and v != p.off):
                v = _level_value(p, LEVELS[-1])
            v = min(max(v, lo * 1.05), hi / 1.05)
        start[k], bounds[k] = v, (lo, hi)
    return start, bounds


def confirm(fp: Fingerprints, ana, top=3, mode="fit", lattice=None, max_iter=12,
            quiet=True, kinds=None, jacobian_lattice=None, on_entry=None) -> list:
    """The model with each of the top candidates added, against the base (AIC, BIC).

    mode "fit": fit.fit refits the free parameters plus the effect's (start: the best point
    of the linearised path; bounds: the effect's; _refit), the second start only where it
    can change the answer (the loop below). mode "linear": one ensemble solve evaluates every
    top candidate at its linearised estimate (free parameters stepped too) and the base at its
    linearised refit; standard errors are the linear ones. `ana` may be a list of analyses of
    data on the same fingerprints (mode "linear": one solve for all; a list of lists back).
    mode "auto": the linear confirmation, then fit.fit refits when it does not settle the
    question: of the same candidates when no linearised refit reaches the noise
    (NOISE_REACHED x noise: a nonlinear effect or a poor linear estimate), of the winner and
    its close rivals when one does but a rival's linear estimate is within CLOSE_FACTOR x
    the noise (a linearisation error of that size can reverse the order). A decisive
    linear answer costs one solve.
    kinds: confirm these candidates instead of the top ones. jacobian_lattice: the refits
    take their Jacobian from this cheaper preset (fit.fit's option, secant-corrected).
    on_entry: called with the entries so far each time one ends (diagnose writes its
    partial report there). A candidate whose solves all fail is an entry with a status
    other than "ok" and `failed` (a FailedSolve: stage, values, message)."""
    if mode == "auto":
        lin = confirm(fp, ana, top, "linear", lattice, max_iter, quiet, kinds,
                      on_entry=on_entry)
        if _linear_decisive(lin, ana["noise_m"]):
            return lin

        def merged(fits):
            # a refit that fails keeps its linear figures (marked mode "linear"), its
            # failure noted beside them
            fits = {e["kind"]: e for e in fits}
            return [fits[e["kind"]] if fits.get(e["kind"], {}).get("status") == "ok" else
                    dict(e, refit_failed=fits[e["kind"]]["failed"])
                    if "failed" in fits.get(e["kind"], {}) else e for e in lin]
        fits = confirm(fp, ana, top, "fit", lattice, max_iter, quiet,
                       _refit_kinds(lin, ana["noise_m"]), jacobian_lattice,
                       on_entry=(lambda so_far: on_entry(merged(so_far))) if on_entry
                       else None)
        return merged(fits)
    if mode == "linear":
        many = isinstance(ana, (list, tuple))
        out = _confirm_linear(fp, list(ana) if many else [ana], top, quiet, kinds)
        if on_entry is not None and not many:
            on_entry(list(out[0]))
        return out if many else out[0]
    if mode != "fit":
        raise DiagnoseError(f"confirm mode {mode!r}; allowed: auto, fit, linear, none")
    ms = _analysed_data(fp, ana)
    cands = {c.kind: c for c in fp.candidates}
    # one ensemble solve: each candidate along its linearised path, the best point the start
    lin = {e["kind"]: e for e in _confirm_linear(fp, [ana], top, quiet, kinds, path=True)[0]}
    rows = _chosen(ana, top, kinds)
    noise = ana["noise_m"]
    out = []

    def ended():
        if on_entry is not None:
            on_entry(list(out))
    for row in rows:     # in ranked order: a refit that reached the noise is the next's rival
        out.append(_refit(fp, ana, ms, cands[row["kind"]], row, lattice, max_iter, quiet,
                          lin.get(row["kind"]), jacobian_lattice, which=(0,),
                          rival=_rival(out, noise)))
        ended()
    # the second start (the effect switched on a little) where the first ended above the
    # base (a bad region) or failed, and, while no candidate has reached the noise, where
    # one fell short of it (a local minimum may hide the effect that explains the data)
    reached = any(_reaches(e, noise) for e in out)
    for i, (row, e) in enumerate(zip(rows, out)):
        if e.get("status") != "ok" or e.get("no_gain") or not (reached or _reaches(e, noise)):
            out[i] = _refit(fp, ana, ms, cands[row["kind"]], row, lattice, max_iter, quiet,
                            lin.get(row["kind"]), jacobian_lattice, which=(1,),
                            prior=e if e.get("status") == "ok" else None,
                            rival=_rival(out[:i] + out[i + 1:], noise))
            ended()
    # a nonlinear effect whose linear estimate lies far beyond its fingerprints and whose
    # refit did not win: its starts were guesses (a 20 kPa pre-tension that the moduli had
    # absorbed sits in another basin than any of them); profile its size (_profile) and
    # refit from the profile's best point. Not where another refit reached the noise and
    # this one ended beyond fit's RIVAL_FACTOR of it: at its best it could tie with that
    # one, not replace it (the diagnosis benchmark: a volumetric creep at 3.55 um against
    # second Maxwell's 0.50 um, profiled for 5 min in vain)
    profiled = set()
    for i, (row, e) in enumerate(zip(rows, out)):
        rival = _rival(out[:i] + out[i + 1:], noise)
        if _rank_untrustworthy(row) and e is not _bic_best(out) and not (
                rival is not None and e.get("chi2", math.inf) > fitmod.RIVAL_FACTOR * rival):
            profiled.add(i)
            alt = _profiled_refit(fp, ana, ms, cands[row["kind"]], row, lattice, max_iter,
                                  quiet, jacobian_lattice, rival)
            if alt is not None and alt.get("status") == "ok" and (
                    e.get("status") != "ok" or e.get("no_gain") or alt["chi2"] < e["chi2"]):
                out[i] = alt
                ended()
    # a tied refit (sigma_x = sigma_y: its column moved them together) that is not the
    # winner: the data may want them unequal, which the tied fit cannot reach and an untied
    # one started equal cannot leave (a response symmetric in them has no first-order
    # difference there): once more untied, from a one-sided start (_untied_start)
    for i, (row, e) in enumerate(zip(rows, out)):
        if e.get("tied") and i not in profiled and e is not _bic_best(out):
            alt = _refit(fp, ana, ms, cands[row["kind"]], row, lattice, max_iter, quiet,
                         None, jacobian_lattice, which=(0,), untie=True,
                         rival=_rival(out[:i] + out[i + 1:], noise))
            if alt.get("status") == "ok" and not alt.get("no_gain") and \
                    (e.get("status") != "ok" or alt["chi2"] < e["chi2"]):
                alt["tied_refit_rmse_m"] = e.get("rmse_m", math.nan)
                out[i] = alt
                ended()
    # the optimiser's budget must not decide: a refit stopped by its evaluation limit that
    # its own Gauss-Newton forecast puts within BIC_DECISIVE of the best goes on once from
    # where it stopped; if it is still unsettled after that, the verdict names it beside
    # the winner (_inseparable)
    for i, (row, e) in enumerate(zip(rows, out)):
        if _unsettled(e, out):
            out[i] = _refit(fp, ana, ms, cands[row["kind"]], row, lattice, max_iter, quiet,
                            None, jacobian_lattice, which=(2,), prior=e)
            out[i].update(resumed=True, unsettled=_unsettled(out[i], out))
            ended()
    return out


def _unsettled(e, entries) -> bool:
    """A refit that hit its evaluation limit (fit status 0) behind the best of `entries`
    whose Gauss-Newton forecast (FitResult.chi2_forecast, in BIC) comes within
    BIC_DECISIVE of that best: the comparison is not decided yet."""
    fr = e.get("fit")
    if e.get("status") != "ok" or e.get("no_gain") or fr is None or fr.status != 0:
        return False
    others = [x for x in entries if x["kind"] != e["kind"] and x.get("status") == "ok"
              and not x.get("no_gain")]
    if not others:
        return False
    best = min(x["delta_bic"] for x in others)
    gain = e["chi2"] - min(fr.chi2_forecast, e["chi2"])
    return e["delta_bic"] > best and e["delta_bic"] - gain < best + BIC_DECISIVE


def _bic_best(entries):
    """The entry with the lowest Delta BIC among usable confirmations that gained (None if
    none; linear ones never carry no_gain)."""
    ok = [e for e in _usable(entries) if not e.get("no_gain")]
    return min(ok, key=lambda e: e["delta_bic"]) if ok else None


def _rival(entries, noise):
    """The lowest chi2 among refits that reached the noise (None if none did): a refit that
    cannot come near it is stopped (fit's rival_chi2), since the BIC decision between the
    two is already taken by a wide margin (docs/effects.md, "Confirmation")."""
    chis = [e["chi2"] for e in entries if _reaches(e, noise)]
    return min(chis) if chis else None


def _reaches(e, noise) -> bool:
    """A confirmation entry whose refit explains the data to the noise (NOISE_REACHED)."""
    return (e.get("status") == "ok" and not e.get("no_gain")
            and e.get("rmse_m", math.inf) <= NOISE_REACHED * noise)


def _effect_value(fr, i, q, default):
    """Parameter q of effect i in a fit's scene (a held one keeps its start value)."""
    try:
        return float(getattr(fr.scene.effects[i], "params", {}).get(q, default[q]))
    except (AttributeError, IndexError, TypeError):
        return default[q]


def _tie_groups(row, fit_names) -> list[list[str]]:
    """The fitted parameters the chosen fingerprint column moves together (one column with
    several amplitudes, e.g. sigma_x = sigma_y): refitted as one value, since data that
    only saw them together cannot split them (a degenerate pair stalls the optimiser)."""
    groups = [[q for q in g if q in fit_names] for g in row.get("tied", [])]
    groups = [g for g in groups if len(g) > 1
              and len({round(row["estimate"][q] / row["estimate"][g[0]], 9) for q in g}) == 1]
    tied = {q for g in groups for q in g}
    return groups + [[q] for q in fit_names if q not in tied]


def _profile(fp: Fingerprints, ms, c: Candidate, row, lead, lattice, quiet,
             jacobian_lattice) -> dict | None:
    """The misfit along the size of an effect (profile likelihood): the amplitude
    parameters `lead` at PROFILE_SCALES x typical, on the estimate's side of off (the other
    amplitudes a little on, shape parameters at the estimate), the free parameters refitted
    at each (PROFILE_ITER iterations) from the previous size's values: a continuation that
    follows the basin where the moduli take up what the effect does not. Up to 1.5x the
    linear estimate's size; stops where the model fails or the misfit rises (past its best).
    Returns the best point: chi2, RMSE, effect values, the free parameters' step
    (dtheta_ln), the lead and the scale."""
    from .simulate import apply_overrides
    base_dir = Path(fp.scene.source).parent if fp.scene.source else None
    top = max(1.5 * row.get("level_of_estimate", 0.0), 2.0)
    est = row["estimate"]        # on the side of off where the estimate lies
    side = {q: -1.0 if math.isfinite(est.get(q, math.nan))
            and c.cls.params[q].typical != c.cls.params[q].off
            and _level_of(c.cls.params[q], est[q]) < 0 else 1.0 for q in lead}
    theta = [0.0] * len(fp.free)
    best = None
    for s in [x for x in PROFILE_SCALES if x <= top]:
        vals = dict(_clip_values(c, row["estimate"]))
        for q in c.amp:
            p = c.cls.params[q]
            vals[q] = _level_value(p, side[q] * s) if q in lead else _a_little(p, 1.0)
        if any(not (c.cls.params[q].lower <= vals[q] <= c.cls.params[q].upper) for q in lead):
            break
        spec = {"kind": _kind_for_scene(c.kind, base_dir), **vals}
        sc = apply_overrides(fp.scene, _with_effect(fp, theta, spec))
        sc.name, sc.source = fp.scene.name, fp.scene.source
        try:
            fr = fitmod.fit(sc, ms, list(fp.free), lattice=lattice, max_iter=PROFILE_ITER,
                            quiet=True, tolerance=fp.scene.solver.tolerance,
                            jacobian_lattice=jacobian_lattice)
        except (FitError, ValueError, ConvergenceError):
            break
        theta = [math.log(fr.values[n] / p.value) for n, p in zip(fp.free, fp.params)]
        _say(quiet, f"diagnose: profile of {c.kind} at {s:g} x typical ("
             + ", ".join(f"{q} = {vals[q]:.4g}" for q in c.amp)
             + f"): RMSE {fr.rmse * 1e6:.3f} um")
        if best is None or fr.chi2 < best["chi2"]:
            best = {"chi2": fr.chi2, "rmse_m": fr.rmse, "values": vals,
                    "dtheta_ln": list(theta), "lead": list(lead), "scale": s}
        else:                # a continuation is smooth: one rise is past the minimum
            break
    return best


def _profiled_refit(fp, ana, ms, c: Candidate, row, lattice, max_iter, quiet,
                    jacobian_lattice, rival) -> dict | None:
    """_profile along the estimate's direction (all amplitudes together) and, for
    amplitudes a column tied, along each alone; _refit from the best point (untied when
    that was an alone direction; of parameters the data see alike, one only). None when
    no profile point ran."""
    dirs, alike = [list(c.amp)], row.get("interchangeable", [])
    for q in [q for g in row.get("tied", []) for q in g if len(c.amp) > 1]:
        if not any(q in g and d[0] in g for g in alike for d in dirs[1:]):
            dirs.append([q])
    pts = [pt for pt in (_profile(fp, ms, c, row, d, lattice, quiet, jacobian_lattice)
                         for d in dirs) if pt is not None]
    if not pts:
        return None
    pt = min(pts, key=lambda x: x["chi2"])
    e = _refit(fp, ana, ms, c, {**row, "estimate": {**row["estimate"], **pt["values"]}},
               lattice, max_iter, quiet, None, jacobian_lattice, which=(0,), rival=rival,
               untie=len(pt["lead"]) < len(c.amp) and bool(row.get("tied")),
               start_at=(pt["dtheta_ln"], pt["values"]))
    if e.get("status") == "ok":
        e["profiled"] = {"scale": pt["scale"], "lead": pt["lead"], "rmse_m": pt["rmse_m"]}
    return e


def _toward(sv: dict, small: dict) -> dict:
    """Each start value halfway toward its "a little" value."""
    return {q: 0.5 * (v + small[q]) for q, v in sv.items()}


def _untied_start(c: Candidate, row, start_v: dict) -> dict:
    """One-sided start of an untied refit: in each group a column tied, the parameter whose
    own ("alone") column explains most, at that column's linear estimate (else the group's
    sum), the others switched on a little."""
    singles = {s["column"]: s for s in row.get("singles", [])}
    alone = {col.amp[0]: (col, singles[col.label]) for col in c.columns
             if len(col.amp) == 1 and not col.shape and col.label in singles}
    out = dict(start_v)
    for g in row.get("tied", []):
        g = [q for q in g if q in start_v]
        if len(g) < 2:
            continue
        lead = max(g, key=lambda q: alone[q][1]["explained"] if q in alone else -1.0)
        p = c.cls.params[lead]
        if lead in alone and alone[lead][1]["coef"] > 0:
            col, single = alone[lead]
            out[lead] = _from_coefficient(p, col.values[lead], single["coef"])
        else:
            out[lead] = sum(start_v[q] for q in g)
        for q in g:
            if q != lead:
                out[q] = _a_little(c.cls.params[q], out[lead])
    return _start_and_bounds(c, {"estimate": out}, list(out))[0]


def _refit(fp: Fingerprints, ana, ms, c: Candidate, row, lattice, max_iter, quiet,
           lin=None, jacobian_lattice=None, which=(0, 1), prior=None, rival=None,
           untie=False, start_at=None) -> dict:
    """fit.fit with the free parameters plus the candidate's (mode "fit" of confirm).

    Start: the best point of the linearised path (`lin`, from _confirm_linear), else the
    linear estimate. The extended model nests the base (the effect at its off value), so its
    best chi2 is at most the base's: a refit that ends above it was stopped in a bad region
    (a poor start for a strongly nonlinear effect), and one short of the noise may sit in a
    local minimum. Either is run once more from the effect switched on a little (the
    smallest fingerprint level) at the base's free values, and the better kept; if both end
    above the base, the entry reports the base point (effect off, marked "no_gain"), the
    best the extended model was seen to do. Parameters that the chosen column moved
    together are fitted as one tied value (_tie_groups). which: the starts to try, by
    preference (0: the path's point where it beat the base, else the effect switched on a
    little; 1: the other; 2: on from the end of prior's fit, confirm's second round for a
    refit stopped by its evaluation limit); untie: every parameter fitted on its own, the
    only start _untied_start's (or start_at); start_at: (dtheta_ln, effect values), the
    only start (a _profile point); prior: an entry of an earlier call whose fit competes with these
    (confirm runs the second start only where it is needed); rival: the chi2 of another
    candidate's refit that reached the noise (fit.fit stops once this one cannot come near
    it: the entry is marked "out_of_reach", its figures those of the stopping point)."""
    from .simulate import apply_overrides
    N, k0 = ana["n_points"], len(fp.free)
    base_dir = Path(fp.scene.source).parent if fp.scene.source else None
    aic0, bic0 = _aic_bic(ana["chi2_actual"], k0, N)
    names = _effect_free_params(c, row)
    fit_names = _fit_free(names, row["estimate"])
    groups = [[q] for q in fit_names] if untie else _tie_groups(row, fit_names)
    start_v, bnds = _start_and_bounds(c, row, fit_names)
    if start_at is not None:
        start_v = _start_and_bounds(c, {"estimate": {q: start_at[1][q] for q in fit_names}},
                                    fit_names)[0]
    elif untie:
        start_v = _untied_start(c, row, start_v)
    vals = _clip_values(c, row["estimate"])
    vals.update(start_v)
    i = len(fp.scene.effects)
    gname = lambda g: "+".join(f"effects.{i}.{q}" for q in g)  # noqa: E731
    free2 = list(fp.free) + [gname(g) for g in groups]
    k = len(fp.free) + len(names)              # held parameters count too
    entry = {"kind": row["kind"], "mode": "fit", "free_added": names, "fit_free": fit_names,
             "base_chi2": ana["chi2_actual"], "base_rmse_m": ana["rmse_actual_m"],
             "units": {q: c.cls.params[q].unit for q in names}, "start": start_v,
             "tied": [g for g in groups if len(g) > 1]}
    small = {q: _a_little(c.cls.params[q], start_v[q]) for q in fit_names}
    starts = [(row["dtheta_ln"], {**vals, **start_v}, start_v),
              ([0.0] * k0, {**vals, **small}, small)]
    entry["untied"] = untie
    if start_at is not None:
        starts[0] = (list(start_at[0]), {**vals, **start_v}, start_v)
        which = (0,)
    elif untie:          # from the base's free values; a start with all a little on is
        starts[0] = ([0.0] * k0, {**vals, **start_v}, start_v)    # equal again: not tried
        which = (0,)
    elif lin and lin.get("status") == "ok" and lin.get("point"):   # the path's best point
        pt = lin["point"]
        sv = _start_and_bounds(c, {"estimate": pt["estimate"]}, fit_names)[0]
        first = (pt["dtheta_ln"], {**_clip_values(c, pt["estimate"]), **sv}, sv)
        starts = [first, starts[1]] if lin["chi2"] < ana["chi2_actual"] else \
            [starts[1], first]
        entry["start"] = sv
    best, errors = (prior or {}).get("fit"), []
    n_ev = (prior or {}).get("n_evaluations", 0)
    for j in which:
        for _ in range(START_BACKOFFS + 1):
            if j == 2:                 # on from where the prior refit stopped (_unsettled)
                sc = copy.deepcopy(prior["fit"].scene)
                sv = {q: prior["fit"].values[gname(g)] for g in groups for q in g}
                solved, how = None, "on from its evaluation limit at"
                start_vals = {**vals, **sv}
            else:
                dtheta, start_vals, sv = starts[j]
                spec = {"kind": _kind_for_scene(c.kind, base_dir), **start_vals}
                ov = _with_effect(fp, dtheta, spec)
                # the path's member at this very start: its curves are the first evaluation
                solved = (lin.get("model") if lin and lin.get("status") == "ok"
                          and lin.get("scene_overrides") == ov
                          and lattice in (None, fp.scene.lattice.preset) else None)
                sc, how = apply_overrides(fp.scene, ov), "from"
            sc.name, sc.source = fp.scene.name, fp.scene.source
            _say(quiet, f"diagnose: refit with {c.kind} ({', '.join(fit_names)} free) {how} "
                 + ", ".join(f"{q} = {v:.4g}" for q, v in sv.items()))
            try:
                fr = fitmod.fit(sc, ms, free2, start={gname(g): sv[g[0]] for g in groups},
                                bounds={gname(g): bnds[g[0]] for g in groups},
                                lattice=lattice, max_iter=max_iter, quiet=quiet,
                                tolerance=fp.scene.solver.tolerance,
                                jacobian_lattice=jacobian_lattice,
                                ftol=float(np.clip(1.0 / N, *REFIT_FTOL)), rival_chi2=rival,
                                start_models=solved if jacobian_lattice else None)
                break
            except (FitError, ValueError, ConvergenceError) as exc:
                fr = None
                errors.append(FailedSolve("refit", row["kind"], dict(start_vals), str(exc)))
                # a start beyond where the model runs (an extrapolated linear estimate of a
                # nonlinear effect: a 30 kPa uniaxial pre-tension diverges at once) is moved
                # halfway toward the effect switched on a little, at most twice
                if j == 2 or "at the start values" not in str(exc) or sv == small:
                    break
                sv = _toward(sv, small)
                starts[j] = (starts[j][0], {**starts[j][1], **sv}, sv)
        if fr is None:
            continue
        n_ev += fr.n_evaluations
        if best is None or fr.chi2 < best.chi2:
            best = fr
        if best.chi2 <= ana["chi2_actual"] and best.rmse <= NOISE_REACHED * ana["noise_m"]:
            break                       # the other start only where this one fell short
    if best is None:
        entry.update(status=f"refit failed: {errors[0].message}", rmse_m=math.nan,
                     failed=errors[0])
        return entry
    fitted = {q: best.values[gname(g)] for g in groups for q in g}
    ses = {q: best.std_error[gname(g)] for g in groups for q in g}
    entry.update(status="ok", k=k, free=free2, fit=best, n_evaluations=n_ev,
                 warnings=list(best.warnings), free_values=dict(best.values),
                 out_of_reach=best.status == fitmod.STATUS_OUT_OF_REACH)
    if best.chi2 > ana["chi2_actual"]:
        entry.update(no_gain=True, chi2=ana["chi2_actual"], rmse_m=ana["rmse_actual_m"],
                     values={q: c.cls.params[q].off for q in names},
                     std_error={q: math.nan for q in names},
                     residual=[r for r in ana["residual_actual"]],
                     refit_rmse_m=best.rmse)
        entry["warnings"].append(
            f"both refits ended above the base (RMSE {best.rmse * 1e6:.3g} um > "
            f"{ana['rmse_actual_m'] * 1e6:.3g} um): the best point seen is the effect off")
    else:
        entry.update(chi2=best.chi2, rmse_m=best.rmse,
                     values={q: fitted.get(q, _effect_value(best, i, q, vals)) for q in names},
                     std_error={q: ses.get(q, row["estimate_se"].get(q, math.nan))
                                for q in names},
                     residual=[e["data"] - e["model"] for e in best.per_measurement])
    aic, bic = _aic_bic(entry["chi2"], k, N)
    entry.update(delta_aic=aic - aic0, delta_bic=bic - bic0)
    return entry


def _analysed_data(fp: Fingerprints, ana) -> list:
    """The measurements the analysis ran on: fp's (times, protocols) with ana's data values
    (analyse() takes other data on the fingerprints' times: the refits must fit those)."""
    import dataclasses
    return [m if np.array_equal(m.deflection_m, d) else
            dataclasses.replace(m, deflection_m=np.asarray(d, float))
            for m, d in zip(fp.measurements, ana["data_m"])]


def _usable(entries) -> list:
    return [e for e in entries if e.get("status") == "ok" and math.isfinite(e.get("rmse_m",
                                                                                math.nan))]


def _close_rivals(entries, noise) -> list:
    """Linear entries other than the lowest-BIC one whose estimate is within CLOSE_FACTOR x
    the noise: their own refit may reach the noise too. So may one whose ranking predicted
    that close but whose linear estimate could not be evaluated (out of range: a large,
    nonlinear effect) or evaluated far worse than predicted: the linearisation failed there
    (a standoff exponent of 1.28 predicted at the noise, evaluated at 2.9x it, whose refit
    reaches it), so only a refit can tell."""
    ok = _usable(entries)
    win = _bic_best(entries)
    return [e for e in entries if e["kind"] != win["kind"]
            and min(e["rmse_m"] if e in ok else math.inf,
                    e.get("rmse_pred_m", math.inf)) <= CLOSE_FACTOR * noise]


def _linear_decisive(entries, noise) -> bool:
    """The linearised confirmations settle the question when the one with the lowest BIC
    reaches the noise and no rival comes close to it: the data are explained, a refit could
    only confirm it."""
    win = _bic_best(entries)
    if win is None:
        return False
    return win["rmse_m"] <= NOISE_REACHED * noise and not _close_rivals(entries, noise)


def _refit_kinds(entries, noise) -> list:
    """What auto mode refits when the linear answer is not decisive: every entry when no
    linear estimate reaches the noise, else the winner and its close rivals."""
    win = _bic_best(entries)
    if win is not None and win["rmse_m"] <= NOISE_REACHED * noise:
        return [win["kind"]] + [e["kind"] for e in _close_rivals(entries, noise)]
    return [e["kind"] for e in entries]


def _chosen(ana, top, kinds=None) -> list:
    """The candidates to confirm: the top ones by explained fraction; and, when even the
    first explains less than half of the residual (the ranking has not found its cause),
    up to EXTRA_REFITS more whose linear rank is untrustworthy (_rank_untrustworthy)."""
    ok = [r for r in ana["ranking"] if r.get("status") == "ok"]
    if kinds:
        return [r for r in ok if r["kind"] in kinds]
    rows = ok[:max(top, 1)]
    if ok and ok[0]["explained"] < 0.5:
        rows += [r for r in ok[len(rows):] if _rank_untrustworthy(r)][:EXTRA_REFITS]
    return rows


def _confirm_linear(fp: Fingerprints, anas: list, top, quiet, kinds=None, path=False) -> list:
    """Each chosen candidate at its linear estimate (the first also at its family trials);
    path: also part of the way along the linearised step (_path_points), for the refits'
    starts (confirm mode "fit"); the linear confirmation itself keeps to its estimates."""
    ms = fp.measurements
    cands = {c.kind: c for c in fp.candidates}
    base_dir = Path(fp.scene.source).parent if fp.scene.source else None
    members, meta, out_of_range = [], [], []
    for a, ana in enumerate(anas):
        members.append(_ov_at(fp.params, ana["dtheta_ln"]))
        meta.append((a, None, None))
        for j, row in enumerate(_chosen(ana, top, kinds)):
            c = cands[row["kind"]]
            if not row.get("linear_in_range", True):
                out_of_range.append((a, row))
                continue
            points = [(row["estimate"], row["dtheta_ln"])] + (_path_points(c, row) if path
                                                               else [])
            if j == 0 and not path:       # the first: trials along its nonlinear parameter
                # (not for the refits' starts: a refit moves that parameter itself)
                points += [(t["estimate"], t["dtheta_ln"]) for t in row.get("trials", [])]
            for est, dth in points:
                spec = {"kind": _kind_for_scene(c.kind, base_dir), **_clip_values(c, est)}
                members.append(_with_effect(fp, dth, spec))
                meta.append((a, row, (est, list(dth))))
    curves = [[] for _ in members]
    for g in protocol_groups(fp.scene, ms):
        res = _solve(g.scene, members, quiet)
        for i, rr in enumerate(res):
            for m in g.measurements:
                curves[i].append((id(m), sample_model(rr, m) if rr.status == "ok" else None,
                                  rr.status))
    out = [[] for _ in anas]
    base_of, best_of = {}, {}
    for i, (a, row, est) in enumerate(meta):
        ana = anas[a]
        got = {k: (u, st) for k, u, st in curves[i]}
        us = [got[id(m)][0] for m in ms]
        if any(u is None for u in us):
            chi = None
        else:
            rs = [d - u for d, u in zip(ana["data_m"], us)]
            rw = _stack([r / sg for r, sg in zip(rs, ana["sigma"])])     # the data's noise
            chi = (float(rw @ rw), float(np.sqrt(np.mean(_stack(rs) ** 2))), rs)
        if row is None:
            base_of[a] = chi or (ana["chi2_actual"], ana["rmse_actual_m"],
                                 ana["residual_actual"])
            continue
        key = (a, row["kind"])
        status = next((st for _, st in got.values() if st != "ok"), "ok")
        n_tried = best_of.get(key, (None, None, None, 0))[3] + 1
        prev = best_of.get(key)
        if prev is None or (chi is not None and (prev[0] is None or chi[0] < prev[0][0])):
            best_of[key] = (chi, est, (i, status), n_tried)
        else:
            best_of[key] = (*prev[:3], n_tried)
    for (a, kind), (chi, (est, dth), (i, status), n_tried) in best_of.items():
        ana = anas[a]
        row = next(r for r in ana["ranking"] if r["kind"] == kind)
        c = cands[kind]
        names = _effect_free_params(c, row)
        b = base_of[a]
        N, k0 = ana["n_points"], len(fp.free)
        entry = {"kind": kind, "mode": "linear", "free_added": names,
                 "fit_free": _fit_free(names, est), "values": {k: est[k] for k in names},
                 "std_error": {k: row["estimate_se"].get(k, math.nan) for k in names},
                 "units": {k: c.cls.params[k].unit for k in names},
                 "base_chi2": b[0], "base_rmse_m": b[1], "points_tried": n_tried,
                 "point": {"estimate": dict(est), "dtheta_ln": dth},
                 "rmse_pred_m": row.get("rmse_pred_m", math.nan)}
        if chi is None:
            entry.update(status=f"the model with this effect failed: {status}", rmse_m=math.nan,
                         failed=FailedSolve("linear confirmation", kind, dict(est), status))
        else:
            k = k0 + len(names)
            aic0, bic0 = _aic_bic(b[0], k0, N)
            aic, bic = _aic_bic(chi[0], k, N)
            got = {key_m: u for key_m, u, _ in curves[i]}
            entry.update(status="ok", chi2=chi[0], rmse_m=chi[1], k=k, delta_aic=aic - aic0,
                         delta_bic=bic - bic0, residual=chi[2], scene_overrides=members[i],
                         model=[got[id(m)] for m in ms])
        out[a].append(entry)
    for a, row in out_of_range:
        c = cands[row["kind"]]
        names = _effect_free_params(c, row)
        out[a].append({"kind": row["kind"], "mode": "linear", "free_added": names,
                       "values": {k: row["estimate"][k] for k in names},
                       "std_error": {k: math.nan for k in names},
                       "units": {k: c.cls.params[k].unit for k in names},
                       "base_chi2": base_of[a][0], "base_rmse_m": base_of[a][1],
                       "status": "linear estimate out of range (a refit is needed)",
                       "rmse_m": math.nan, "points_tried": 0,
                       "rmse_pred_m": row.get("rmse_pred_m", math.nan)})
    for a in range(len(out)):
        rank = {r["kind"]: i for i, r in enumerate(anas[a]["ranking"])}
        out[a].sort(key=lambda e: rank.get(e["kind"], 99))
    return out


PATH_FRACTIONS = (0.5, 0.25)


def _path_points(c: Candidate, row, fractions=PATH_FRACTIONS) -> list:
    """Points part of the way along the linearised step (effect amplitudes and the free
    parameters' step scaled by s; shape parameters kept): a strongly nonlinear effect's
    linear estimate overshoots (the fingerprint's slope at a small size overstates what a
    large one does), and the best of these is where a refit starts."""
    out = []
    for f in fractions:
        est = dict(row["estimate"])
        for q in c.amp:
            if q in est:
                p, v = c.cls.params[q], est[q]
                est[q] = (p.off * (v / p.off) ** f if p.log and p.off > 0 and v > 0
                          else p.off + f * (v - p.off))
        out.append((est, [f * d for d in row["dtheta_ln"]]))
    return out


def _with_effect(fp: Fingerprints, dtheta_ln, spec) -> dict:
    """Overrides: the free parameters stepped by dtheta_ln and the effect `spec` appended to
    the scene's effects (a stepped free effect parameter goes into its effect's entry: the
    whole "effects" list replaces the scene's)."""
    ov = _ov_at(fp.params, dtheta_ln)
    effs = _effect_dicts(fp.scene)
    for k in [k for k in ov if k.startswith("effects.")]:
        _, i, q = k.split(".", 2)
        effs[int(i)][q] = ov.pop(k)
    ov["effects"] = effs + [spec]
    return ov


def _ov_at(params, dtheta_ln) -> dict:
    return {k: p.value * math.exp(float(d)) for p, d in zip(params, dtheta_ln) for k in p.keys}


def _clip_values(c: Candidate, vals: dict) -> dict:
    out = {}
    for k, v in vals.items():
        p = c.cls.params[k]
        if v == p.off:
            out[k] = float(v)
            continue
        out[k] = float(min(max(v, p.lower), p.upper)) if (v - p.off) * (p.typical - p.off) > 0 \
            or p.lower < p.off else float(p.off)
    return out


# ============================================================================ verdict
def _fmt_param(k, v, se, unit):
    u = f" {unit}" if unit and unit != "-" else ""
    if se is None or not math.isfinite(se):
        return f"{k} = {v:.4g}{u} (fixed at a scan point)"
    return f"{k} = {v:.4g} +- {se:.2g}{u}"


def failures(ana: dict, confirmations: list | None = None, floor: dict | None = None
             ) -> list[FailedSolve]:
    """Every solve of the diagnosis that failed: fingerprint members, confirmations (a
    refit that failed where auto mode kept the linear figures too) and floor checks."""
    out = list(ana.get("failed", []))
    for cf in confirmations or []:
        out += [f for f in (cf.get("failed"), cf.get("refit_failed")) if f is not None]
    out += [v["failed"] for v in (floor or {}).get("variants", {}).values() if "failed" in v]
    return out


def not_evaluated(ana: dict, confirmations: list | None = None, floor: dict | None = None
                  ) -> list[FailedSolve]:
    """The failures that left a candidate or a floor check without figures: every
    fingerprint of a candidate, its confirmation, a floor check (the first failure each)."""
    out = {}
    for r in ana.get("ranking", []):
        if str(r.get("status", "ok")).startswith("every fingerprint run failed"):
            f = next((f for f in ana.get("failed", []) if f.kind == r["kind"]), None)
            if f is not None:
                out.setdefault(r["kind"], f)
    for cf in confirmations or []:
        if cf.get("status") != "ok" and cf.get("failed") is not None:
            out.setdefault(cf["kind"], cf["failed"])
    for v in (floor or {}).get("variants", {}).values():
        if "failed" in v:
            out.setdefault(v["label"], v["failed"])
    return list(out.values())


def _failure_text(ana, confirmations, floor) -> str:
    """The verdict's sentences on what could not be evaluated ("" if all was)."""
    lost = not_evaluated(ana, confirmations, floor)
    kept = [cf["refit_failed"] for cf in confirmations or [] if cf.get("status") == "ok"
            and cf.get("refit_failed") is not None]
    checks = [f for f in lost if f.stage == "floor"]
    lost = [f for f in lost if f.stage != "floor"]
    text = ""
    if lost:
        text += (" Could not be evaluated, so the verdict is on the others: "
                 + "; ".join(f.words() for f in lost) + ".")
    if checks:
        text += (" The numerical floor leaves out a check that failed: "
                 + "; ".join(f.words() for f in checks) + ".")
    if kept:
        text += (" Refit failed, its linearised figures kept: "
                 + "; ".join(f.words() for f in kept) + ".")
    return text


def verdict(ana: dict, confirmations: list | None = None, floor: dict | None = None) -> dict:
    """The diagnosis in words and a code: "no_effect_needed", "missing_physics",
    "unexplained", "below_floor" (a pure function of the analysis, confirmations and floor).
    A candidate or floor check whose solves failed is named at the end with the stage,
    parameter values and message of its failure (`failed`: their names); the rules below
    act on what was evaluated.

    - the residual passes the structure test: no effect needed;
    - its RMS is below FLOOR_FACTOR x the numerical floor and the floor's curves take it down
      to NOISE_REACHED x the noise (floor_share): refused (refine the numerics); a residual
      the floor's shape does not explain goes on, with the floor named in the text;
    - the best candidate explains < EF_MIN of the residual's part above the noise, or no
      candidate lowers the BIC (linearised, and in the confirmation when it ran): at the
      noise level (chi2 per point within 3 standard deviations of 1) no effect needed, else
      unexplained (the signature is drawn);
    - else the confirmed candidate with the lowest BIC is named, with its refit; when that
      refit does not reach the noise, rivals whose refits come as close are named with it
      ("alternatives": the protocol cannot separate them)."""
    v = _verdict(ana, confirmations, floor)
    v["text"] += _failure_text(ana, confirmations, floor)
    v["failed"] = [f.kind for f in not_evaluated(ana, confirmations, floor)]
    return v


def _verdict(ana: dict, confirmations, floor) -> dict:
    """verdict's code and text, without the failures."""
    N = ana["n_points"]
    noise = ana["noise_m"]
    um = lambda x: f"{x * 1e6:.2f} um"  # noqa: E731
    worst = max(ana["per_measurement"], key=lambda e: e["structure"].get("rms", 0) / max(
        e["structure"].get("noise", 0) or 1e-300, 1e-300))
    st = worst["structure"]
    phases = st.get("rms_over_noise_phase", {})
    phase = max(phases, key=phases.get) if phases else None
    chi2n = ana["chi2_lin"] / max(N, 1)
    band = 1.0 + 3.0 * math.sqrt(2.0 / max(N, 1))
    ranking = [r for r in ana["ranking"] if r.get("status") == "ok"]
    best = ranking[0] if ranking else None
    lost = {cf["kind"] for cf in confirmations or [] if cf.get("status") != "ok"
            and cf.get("failed") is not None}
    where = (f"The misfit is systematic in the {PHASE_WORDS.get(phase, phase)} "
             f"(lag-1 autocorrelation {st['lag1_autocorr']:.2f}; residual RMS "
             f"{um(ana['rmse_lin_m'])} against a noise of {um(noise)}).")
    if not ana["systematic"]:
        return {"code": "no_effect_needed",
                "text": f"No effect needed: the residual of the fitted base model is consistent "
                        f"with noise (RMS {um(ana['rmse_lin_m'])}, noise {um(noise)}, chi2 per "
                        f"point {chi2n:.2f}; Ljung-Box p {st['ljung_box_p']:.2g}, runs z "
                        f"{st['runs_z']:.2f})." + (
                            " It is white but larger than the noise estimated from the "
                            "data's second differences: outliers or heavy-tailed noise, not "
                            "a missing effect." if chi2n > band + 1.0 else "")}
    near_floor = floor is not None and ana["rmse_lin_m"] < FLOOR_FACTOR * floor["floor_m"]
    share = floor_share(ana, floor) if near_floor else None
    if near_floor and share["rms_after_m"] <= NOISE_REACHED * noise:
        return {"code": "below_floor",
                "text": f"{where} But it is below {FLOOR_FACTOR:g}x the numerical error floor "
                        f"({um(floor['floor_m'])}: the model's own change with finer steps, "
                        "tolerance and lattice that a re-fit cannot absorb): refine the "
                        "numerics before attributing it to missing physics (the floor's "
                        f"curves explain {share['explained']:.0%} of it, leaving "
                        f"{um(share['rms_after_m'])})."}
    if near_floor:
        where += (f" The numerical floor ({um(floor['floor_m'])}) is as large, but its shape "
                  f"explains only {share['explained']:.0%} of the residual (RMS left "
                  f"{um(share['rms_after_m'])}): the rest is not numerics.")
    explains = best is not None and best["explained_excess"] >= EF_MIN and \
        best["delta_bic_lin"] < -BIC_MIN
    confirmed = [cf for cf in (confirmations or []) if cf.get("status") == "ok"
                 and cf["delta_bic"] < -BIC_MIN]
    # a large or strongly nonlinear effect defeats the linear screening, not a solve: a
    # confirmation that reaches the noise explains the misfit whatever its linear fraction
    reached = [] if explains or chi2n <= band else [
        cf for cf in confirmed
        if cf["rmse_m"] <= NOISE_REACHED * _effective_noise(cf, ana, noise)[0]]
    screened_out = bool(reached)
    explains = explains or screened_out
    if screened_out:
        confirmed = reached
    if not explains or (confirmations is not None and not confirmed):
        if chi2n <= band:
            return {"code": "no_effect_needed",
                    "text": f"No effect needed: the residual is at the noise level (chi2 per "
                            f"point {chi2n:.3f} <= {band:.3f}; RMS {um(ana['rmse_lin_m'])}, "
                            f"noise {um(noise)}); what the structure test flags "
                            f"({', '.join(st.get('rejected_by', []))}) no candidate explains "
                            f"(best: {best['kind'] if best else '-'}, "
                            f"{(best or {}).get('explained_excess', 0):.0%} of the excess)."}
        cn = ana.get("correlated_noise", {})
        if cn.get("consistent"):
            p = max(cn["per_measurement"], key=lambda e: e["phi"])
            return {"code": "no_effect_needed",
                    "text": f"No effect needed: the residual is correlated noise, not a misfit "
                            f"(AR(1): lag-1 correlation {p['phi']:.2f}, correlation time "
                            f"{p['corr_time_s'] * 1e3:.3g} ms, noise {um(p['sigma_m'])}; "
                            f"prewhitened it passes the structure test, Ljung-Box p "
                            f"{p['whitened_ljung_box_p']:.2g}); the white-noise estimate from "
                            f"second differences ({um(noise)}) undercounts it, which is why "
                            f"the residual looked systematic. No candidate explains it "
                            f"(best: {best['kind'] if best else '-'}, "
                            f"{(best or {}).get('explained_excess', 0):.0%} of the excess)."}
        if best is None:
            why = "no candidate changes the model"
        else:
            why = (f"the best, {best['kind']}, explains {best['explained']:.0%} of the "
                   f"residual, {best['explained_excess']:.0%} of its part above the noise")
            if explains and best["kind"] in lost:
                why += ", but its confirmation could not be evaluated (below)"
            elif explains:
                why += ", but no refit lowers the BIC"
        per = _periodic(ana, _rest(ana, best))
        return {"code": "unexplained",
                "text": f"{where} No candidate explains it ({why}). The unexplained signature "
                        "(the residual after re-fitting the free parameters and removing the "
                        "best candidate) is drawn in unexplained.png: a new effect must "
                        "produce that shape." + _periodic_text(ana, per),
                "periodic": per}
    win = min(confirmed, key=lambda cf: cf["delta_bic"]) if confirmed else None
    row = next(r for r in ranking if r["kind"] == (win["kind"] if win else best["kind"]))
    what = ("Most likely cause, a measurement artefact rather than skin physics"
            if row.get("artefact") else "Most likely missing")
    text = (f"{where} {what}: {row['description'][0].lower()}"
            f"{row['description'][1:]} ({row['kind']}); it explains {row['explained']:.0%} "
            f"of the residual")
    if screened_out:
        text += (" as a linear fingerprint, under the screening's "
                 f"{EF_MIN:.0%} (a large or strongly nonlinear effect: its change is not "
                 "proportional to its size), but the model with it reaches the noise")
    if win is not None:
        pars = "; ".join(_fmt_param(k, win["values"][k], win["std_error"].get(k),
                                    win["units"].get(k)) for k in win["free_added"])
        how = "refit" if win["mode"] == "fit" else "linearised refit"
        text += (f"; {how} RMSE {um(win['base_rmse_m'])} -> {um(win['rmse_m'])} against a "
                 f"noise of {um(noise)} (Delta BIC {win['delta_bic']:+.4g}); {pars}.")
        swap = [g for g in row.get("interchangeable", [])
                if len({round(win["values"].get(q, 0.0), 12) for q in g}) > 1]
        if swap:
            text += (" " + "; ".join(" and ".join(g) for g in swap) + " act alike on these "
                     "data: which one is the larger is not determined, only the pair.")
        if row["kind"] != best["kind"] and best["kind"] in lost:
            text += (f" (First by explained fraction: {best['kind']}, "
                     f"{best['explained']:.0%}, whose confirmation could not be evaluated.)")
        elif row["kind"] != best["kind"]:
            text += (f" (First by explained fraction: {best['kind']}, "
                     f"{best['explained']:.0%}; the refits prefer {row['kind']}.)")
        noise, rest_note = _effective_noise(win, ana, noise)
        alts = _inseparable(win, confirmed, noise)
        if win["mode"] == "linear" and win["rmse_m"] > NOISE_REACHED * noise:
            # a linear-mode evaluation holds the other parameters at their linear values: a
            # rival that the linear analysis predicts at the noise is not rejected by it
            pred = {r["kind"]: r.get("rmse_pred_m", math.inf) for r in ranking}
            alts += [cf for cf in confirmed if cf["kind"] != win["kind"] and cf not in alts
                     and pred.get(cf["kind"], math.inf) <= NOISE_REACHED * noise]
        if alts:
            why = ("both refits reach the noise and their BIC differs by less than "
                   f"{BIC_DECISIVE:g}" if win["rmse_m"] <= NOISE_REACHED * noise else
                   "neither refit reaches the noise, so the BIC difference is not decisive")
            text += (" Not separable from it with this protocol: " + ", ".join(
                f"{cf['kind']} (refit RMSE {um(cf['rmse_m'])}, Delta BIC "
                f"{cf['delta_bic']:+.4g}" + ("; its refit stopped at the evaluation limit "
                                            "still gaining" if cf.get("unsettled") else "")
                + ")" for cf in alts) +
                f"; {why}. A longer dwell or return, or another probe depth, tells them "
                "apart" + ("; with linearised refits only (confirm linear) a refit of "
                           "each (confirm fit) may decide." if win["mode"] == "linear"
                           else "."))
    else:
        alts, rest_note = [], ""
        text += (f"; predicted RMSE after adding it {um(row['rmse_pred_m'])} (linear, not "
                 "confirmed by a refit).")
    text += rest_note
    complete = None if win is None else bool(win["rmse_m"] <= NOISE_REACHED * noise)
    if complete is False:
        rest = [np.asarray(x) for x in win["residual"]] if win.get("residual") is not None \
            else _rest(ana, row)
        text += (f" It explains part of the misfit only: with it the RMSE is "
                 f"{um(win['rmse_m'])}, {win['rmse_m'] / noise:.1f}x the noise, so another "
                 "effect is missing as well (or a different one mimics part of it): the rest "
                 "is drawn in unexplained.png; a second round (`--rounds 2`, diagnose_loop) "
                 "looks for it."
                 + _periodic_text(ana, _periodic(ana, rest)))
    if row.get("artefact"):
        text += (" Correct the record for it (or keep the effect in the scene) before reading "
                 "skin parameters from the fit.")
    return {"code": "missing_physics", "text": text, "winner": row["kind"],
            "alternatives": [cf["kind"] for cf in alts], "complete": complete}


def _rest(ana, row) -> list:
    """Per measurement: the linearised residual less a candidate's explained curve."""
    cur = (row or {}).get("explained_curve_m")
    return [r - (cur[i] if cur is not None else 0.0)
            for i, r in enumerate(ana.get("residual_lin", []))]


def _periodic(ana, rest) -> list:
    """periodic_part of each measurement's rest (None where there is none)."""
    ts = ana.get("time_s") or [None] * len(rest)
    sig = ana.get("sigma") or [None] * len(rest)
    return [cmp.periodic_part(t, r, float(np.sqrt(np.mean(s ** 2))))
            if t is not None and s is not None else None for t, r, s in zip(ts, rest, sig)]


def _periodic_text(ana, periodic) -> str:
    """The sentence on the strongest periodic part of _periodic's list ("" if none)."""
    found = [(e["name"], p) for e, p in zip(ana["per_measurement"], periodic) if p]
    if not found:
        return ""
    name, p = max(found, key=lambda x: x[1]["z"])
    return f" What is left of {name} holds " + cmp.periodic_words(p)


def _effective_noise(win, ana, noise) -> tuple[float, str]:
    """The noise the winner's refit is judged against, and a sentence: where the refit stays
    above NOISE_REACHED x the white-noise estimate but leaves correlated noise
    (correlated_noise), that noise's std (the white estimate undercounts it)."""
    if win["rmse_m"] <= NOISE_REACHED * noise or win.get("residual") is None:
        return noise, ""
    cn = correlated_noise(win["residual"], ana["time_s"])
    if not cn["consistent"]:
        return noise, ""
    p = max(cn["per_measurement"], key=lambda e: e["phi"])
    sigma = max(noise, max(e["sigma_m"] for e in cn["per_measurement"]))
    return sigma, (f" What it leaves is correlated noise (AR(1): lag-1 correlation "
                   f"{p['phi']:.2f}, noise {sigma * 1e6:.2f} um; prewhitened it passes the "
                   f"structure test), which the white-noise estimate ({noise * 1e6:.2f} um) "
                   "undercounts: the refit reaches that noise (rivals are judged against it "
                   "too).")


def _inseparable(win, confirmed, noise, noise_factor=NOISE_REACHED, rmse_ratio=1.2):
    """Confirmed rivals of the winner that the data cannot reject. When the winner's refit
    does not reach the noise (RMSE > noise_factor x noise, so both models are misspecified
    and their BIC gap says little), a rival whose refit RMSE is within rmse_ratio of the
    winner's is as plausible. When it does, a rival that reaches the noise as well with a
    BIC within BIC_DECISIVE of the winner's explains the data as well. A rival whose refit
    is still unsettled (confirm: at its evaluation limit twice, forecast within reach) is
    not rejected either."""
    rivals = [cf for cf in confirmed if cf is not win and cf["kind"] != win["kind"]]
    if win["rmse_m"] <= noise_factor * noise:
        return [cf for cf in rivals if (cf["rmse_m"] <= noise_factor * noise
                and cf["delta_bic"] - win["delta_bic"] < BIC_DECISIVE) or cf.get("unsettled")]
    return [cf for cf in rivals if cf["rmse_m"] <= rmse_ratio * win["rmse_m"]
            or cf.get("unsettled")]


# ============================================================================ driver
@dataclass
class DiagnoseResult:
    verdict: str
    code: str
    winner: str | None
    analysis: dict
    confirmations: list
    floor: dict | None
    fingerprints: Fingerprints
    report: Path | None
    ladder: list                          # (label, RMSE m)
    wall_s: float
    scene_with_winner: Scene | None = None
    free_with_winner: list | None = None
    complete: bool | None = None          # missing_physics: does the winner's refit reach the noise
    replaces: str | None = None           # a stepwise revision: the round-1 effect it replaces
    failed: list = field(default_factory=list)   # FailedSolve of every solve that failed

    @property
    def ranking(self) -> list:
        return self.analysis["ranking"]


def diagnose(scene_fitted, measurements, free: list[str], candidates=None, out=None, top=3,
             confirm_mode="fit", floor=True, lattice=None, max_iter=12, quiet=True,
             fp: Fingerprints | None = None, ladder=None,
             jacobian_lattice=None) -> DiagnoseResult:
    """Diagnose the misfit of a fitted base model (module docstring: steps i-v).

    Parameters
    ----------
    scene_fitted : Scene or path
        The fitted base model (its parameters are the fit's).
    measurements : Measurement, CSV path or folder, or a list of them
    free : list of str
        The fitted parameter names (`fit.resolve_free`), refitted with every candidate.
    candidates : list of str, optional
        Effect kinds (default every built-in one; a user effect as "file.py:Class").
    out : path, optional
        Folder of report.md and diagnose.json (default outputs/<scene>/diagnose).
    top : int
        Candidates confirmed (at least 3 where there are 3).
    confirm_mode : {"fit", "linear", "auto", "none"}
        Refits with fit.fit, one solve at the linear estimates, linear then refits where no
        linear estimate reaches the noise, or no confirmation.
    floor : bool or tuple of str
        The numerical error floor: True (steps, solver, lattice), False, or those names.
    lattice : str, optional
        Preset for the solves (default the scene's).
    max_iter : int
        Model evaluations per refit.
    quiet : bool
        No stage lines (log records of taichi_skin.diagnose).
    fp : Fingerprints, optional
        Fingerprints to reuse (same scene, free parameters and measurement times).
    ladder : list, optional
        The error ladder so far (diagnose_loop's rounds).
    jacobian_lattice : str, optional
        The fingerprints (free-parameter Jacobian, effect columns) and the refits' Jacobian
        from this cheaper preset; the residual and every refitted curve stay on `lattice`.

    Returns
    -------
    DiagnoseResult
        The verdict code and words, the ranking, confirmations, the error floor, the ladder.

    What it has computed is on disk as it goes (report.md and diagnose.json in `out`, from
    the ranking on, again after the floor and each confirmation): a diagnosis that is
    interrupted (KeyboardInterrupt) or fails leaves a partial report that says so, then the
    exception goes on."""
    t0 = time.time()
    scene = scene_fitted if isinstance(scene_fitted, Scene) else load_scene(scene_fitted)
    if lattice:
        from .simulate import apply_overrides
        scene = apply_overrides(scene, {"lattice.preset": lattice})
    ms = as_measurements(measurements)
    outdir = Path(out) if out else Path(scene.outputs.directory) / scene.name / "diagnose"
    if fp is None:
        _say(quiet, f"diagnose: fingerprints of {scene.name} (one ensemble solve per protocol)")
        fp = fingerprints(scene, ms, free, candidates, None, quiet,
                          jacobian_lattice=jacobian_lattice)
        _say(quiet, f"diagnose: {fp.n_members} members in {fp.wall_s:.0f} s")
    ana = analyse(fp, ms, top)
    _say(quiet, "diagnose: ranking " + ", ".join(f"{r['kind']} {r['explained']:.0%}"
                                                  for r in ana["ranking"][:4]))
    here = "base" + "".join(f" + {e.kind}" for e in fp.scene.effects)
    lad = list(ladder) if ladder else [(here, ana["rmse_actual_m"])]
    part = _Partial(fp, ana, lad, outdir, t0, "the error floor" if floor else
                    "the confirmation")
    part.write()
    try:
        res = _diagnose_steps(part, ms, top, confirm_mode, floor, max_iter, quiet,
                              jacobian_lattice)
    except BaseException as exc:
        try:
            part.stop(exc)
        except Exception as err:       # the original exception matters more than this one
            _say(False, f"diagnose: the partial report could not be written: {err}")
        raise
    res.wall_s = time.time() - t0
    res.report = write_report(res, outdir)
    return res


class _Partial:
    """What a running diagnosis has computed, written as a partial report at each stage."""

    def __init__(self, fp, ana, ladder, outdir, t0, stage):
        self.fp, self.ana, self.ladder, self.outdir, self.t0 = fp, ana, ladder, outdir, t0
        self.stage, self.floor, self.confirmations = stage, None, []

    def result(self, code, text) -> DiagnoseResult:
        """A DiagnoseResult of what is there, with code and text in place of a verdict."""
        return DiagnoseResult(text, code, None, self.ana, list(self.confirmations), self.floor,
                              self.fp, None, self.ladder, time.time() - self.t0,
                              failed=failures(self.ana, self.confirmations, self.floor))

    def write(self):
        """report.md and diagnose.json of a diagnosis still running (no pictures)."""
        done = len(self.confirmations)
        text = (f"Partial report, the diagnosis is running: {self.stage} next"
                + (f" ({done} confirmation(s) done)" if done else "") + ".")
        write_report(self.result("in_progress", text), self.outdir, pictures=False)

    def stop(self, exc: BaseException):
        """The partial report of a diagnosis that an exception ended, saying which."""
        why = ("interrupted (KeyboardInterrupt)" if isinstance(exc, KeyboardInterrupt) else
               f"failed ({type(exc).__name__}: {' '.join(str(exc).split())})")
        code = "interrupted" if isinstance(exc, KeyboardInterrupt) else "failed"
        done = len(self.confirmations)
        text = (f"Partial report: the diagnosis was {why} during {self.stage}; no verdict. "
                "What the diagnosis had computed is below: the ranking"
                + (", the error floor" if self.floor is not None else "")
                + (f", {done} confirmation(s)" if done else "") + ".")
        write_report(self.result(code, text), self.outdir, pictures=False)


def _diagnose_steps(part: _Partial, ms, top, confirm_mode, floor, max_iter, quiet,
                    jacobian_lattice) -> DiagnoseResult:
    """diagnose's steps after the ranking (iii-v), each written to `part` as it ends."""
    fp, ana = part.fp, part.ana
    fl = None
    if floor:
        which = ("steps", "solver", "lattice") if floor is True else tuple(floor)
        _say(quiet, f"diagnose: numerical error floor ({', '.join(which)})")
        fl = part.floor = error_floor(fp, which, quiet)
        part.stage = "the confirmation"
        part.write()
    confs = None
    pre = verdict(ana, None, fl)           # would the linear analysis name an effect?
    if confirm_mode not in (None, "none") and (
            pre["code"] == "missing_physics" or _screened_out(pre, ana)):
        _say(quiet, f"diagnose: confirming the top candidates ({confirm_mode})")

        def ended(entries):
            part.confirmations = list(entries)
            part.write()
        confs = confirm(fp, ana, max(top, min(3, len(fp.candidates))), confirm_mode, None,
                        max_iter, quiet, jacobian_lattice=jacobian_lattice, on_entry=ended)
        part.confirmations = list(confs)
        _say(quiet, "diagnose: " + "; ".join(
            f"{c['kind']} ({c.get('mode')}) " + (f"RMSE {c['rmse_m'] * 1e6:.3g} um"
                                                 if c.get("status") == "ok" else c["status"])
            for c in confs))
    part.stage = "the verdict"
    v = verdict(ana, confs, fl)
    spikes = [w for w in map(spikes_words, ms) if w]
    if spikes:                     # what the data lost (or kept) before the analysis
        v["text"] += " Data screening: " + "; ".join(spikes) + "."
    here = "base" + "".join(f" + {e.kind}" for e in fp.scene.effects)
    lad = list(part.ladder)
    winner_conf = None
    if v["code"] == "missing_physics" and confs:
        winner_conf = next((c for c in confs if c["kind"] == v["winner"]
                            and c.get("status") == "ok"), None)
        if winner_conf is not None:
            lad.append((f"{here} + {v['winner']}", winner_conf["rmse_m"]))
    res = DiagnoseResult(v["text"], v["code"], v.get("winner"), ana, confs or [], fl, fp,
                         None, lad, 0.0, complete=v.get("complete"),
                         failed=failures(ana, confs, fl))
    if winner_conf is not None:
        res.scene_with_winner, res.free_with_winner = _scene_with(fp, winner_conf)
    return res


def _screened_out(pre, ana) -> bool:
    """An "unexplained" linear verdict that the confirmation must still test: a misfit
    well above the noise (RMSE > CLOSE_FACTOR x noise) with candidates that change the
    model. Linear fingerprints, built at sizes up to `typical`, can underrate an effect much
    larger than that (the blind trials' linear screening at the true base, sizes 5-20x the
    tests': standoff exponents of 6.7-15 ranked first but under 50 %); a refit does not. A
    safeguard: after a fit of the base those two explained 99 % and were named anyway."""
    ranked = [r for r in ana["ranking"] if r.get("status") == "ok"]
    return (pre["code"] == "unexplained" and bool(ranked)
            and ana["rmse_lin_m"] > CLOSE_FACTOR * ana["noise_m"])


def _say(quiet, msg):
    """A stage line on stderr for a long diagnosis (the solves print their own progress)."""
    if not quiet:
        log.info("[%s] %s", time.strftime("%H:%M:%S"), msg)


def _status(conf: dict) -> str:
    if conf.get("refit_failed") is not None:
        return (f"{conf['status']} (linearised figures: its refit failed, "
                f"{conf['refit_failed'].message})")
    if conf.get("no_gain"):
        return (f"no gain: both refits ended at {_um(conf['refit_rmse_m'])} µm, above the "
                "base; shown at the effect off")
    if conf.get("unsettled"):
        return (f"{conf['status']} (unsettled: at the evaluation limit twice, its forecast "
                "within reach of the best)")
    if conf.get("resumed"):
        return f"{conf['status']} (run on once from its evaluation limit)"
    if conf.get("out_of_reach"):
        return (f"{conf['status']} (stopped after {conf.get('n_evaluations')} evaluations: "
                "out of reach of the best refit)")
    if conf.get("tied"):
        return f"{conf['status']} (tied: {'; '.join(' = '.join(g) for g in conf['tied'])})"
    if conf.get("profiled"):
        pr = conf["profiled"]
        return (f"{conf['status']} (from a profile of its size: best at {pr['scale']:g} x "
                f"typical of {' + '.join(pr['lead'])}, RMSE {_um(pr['rmse_m'])} µm"
                + ("; untied)" if conf.get("untied") else ")"))
    if conf.get("untied"):
        return (f"{conf['status']} (untied, from a one-sided start: the tied refit ended at "
                f"{_um(conf.get('tied_refit_rmse_m', math.nan))} µm)")
    return conf["status"]


def _scene_with(fp: Fingerprints, conf: dict):
    """The scene with the confirmed effect added at its refitted (or linear) values, and the
    free names extended by the effect's."""
    from .simulate import apply_overrides
    if conf["mode"] == "fit":
        sc = copy.deepcopy(conf["fit"].scene)
        sc.name = fp.scene.name
        return sc, list(conf["free"])
    sc = apply_overrides(fp.scene, dict(conf["scene_overrides"]))
    i = len(fp.scene.effects)
    return sc, list(fp.free) + [f"effects.{i}.{k}" for k in conf.get("fit_free",
                                                                     conf["free_added"])]


def diagnose_loop(scene, measurements, free: list[str], rounds=2, candidates=None, out=None,
                  fit_base=True, confirm_mode="fit", floor=False, lattice=None, max_iter=12,
                  quiet=True, jacobian_lattice=None) -> list[DiagnoseResult]:
    """Diagnose, add the winning effect, refit, diagnose again (up to `rounds`); stops when no
    effect is needed or none explains the rest. fit_base: fit the free parameters first
    (else the scene is taken as fitted). Reports in out/round<k>/, the ladder in out/.
    jacobian_lattice: every fit's Jacobian from this cheaper preset (fit.fit)."""
    from .simulate import apply_overrides
    sc = scene if isinstance(scene, Scene) else load_scene(scene)
    if lattice:
        sc = apply_overrides(sc, {"lattice.preset": lattice})
    ms = as_measurements(measurements)
    free = list(free)
    ladder = []
    if fit_base:
        fr = fitmod.fit(sc, ms, free, max_iter=max_iter, quiet=quiet,
                        jacobian_lattice=jacobian_lattice)
        if fr.iterations:
            ladder.append(("start", fr.iterations[0]["rmse_m"]))
        ladder.append(("base fitted", fr.rmse))
        sc = apply_overrides(sc, fr.overrides)
    results = []
    root = Path(out) if out else Path(sc.outputs.directory) / sc.name / "diagnose"
    for k in range(rounds):
        res = diagnose(sc, ms, free, candidates, root / f"round{k + 1}",
                       confirm_mode=confirm_mode, floor=floor if k == 0 else False,
                       max_iter=max_iter, quiet=quiet, ladder=ladder or None,
                       jacobian_lattice=jacobian_lattice)
        results.append(res)
        ladder = res.ladder
        if res.code != "missing_physics" or res.scene_with_winner is None:
            break
        sc, free = res.scene_with_winner, res.free_with_winner
    if _pair_short(results):
        rev = _revise_first(results, ms, candidates, root / "revision", confirm_mode,
                            max_iter, quiet, jacobian_lattice)
        if rev is not None:
            results.append(rev)
            ladder = rev.ladder
    _write_ladder(root / "ladder.png", ladder, results[-1].analysis["noise_m"],
                  results[-1].floor)
    return results


def _pair_short(results) -> bool:
    """Two rounds named two effects and the pair's refit still falls short of the noise."""
    if len(results) != 2 or any(r.code != "missing_physics" or r.scene_with_winner is None
                                for r in results):
        return False
    return results[1].ladder[-1][1] > NOISE_REACHED * results[1].analysis["noise_m"]


def _without_effect(scene: Scene, free: list, i: int) -> tuple:
    """The scene without its effect i, the free names re-indexed (effects.j.q with j > i
    -> effects.(j-1).q, effect i's own dropped; tied names "a+b" alike)."""
    sc = copy.deepcopy(scene)
    del sc.effects[i]

    def rename(name):
        keys = []
        for k in name.split("+"):
            if k.startswith("effects."):
                _, j, q = k.split(".", 2)
                if int(j) == i:
                    return None
                k = f"effects.{int(j) - (int(j) > i)}.{q}"
            keys.append(k)
        return "+".join(keys)
    return sc, [n for n in map(rename, free) if n]


def _revise_first(results, ms, candidates, out, confirm_mode, max_iter, quiet,
                  jacobian_lattice):
    """Stepwise selection's backward step. Round 1 chose its effect while round 2's was
    missing from the model, so its ranking saw both misfits at once (blind trial
    `--seed 18` #9: incomplete recovery + a standoff exponent of 1.5, round 1 named a sensor
    drift, the pair ended at 2.4x the noise). Round 1's effect is dropped, the model with
    round 2's alone refitted and diagnosed again; a different winner whose pair ends below
    the first pair's RMSE replaces round 1's (the result marked `replaces`), else None."""
    from .simulate import apply_overrides
    first, second = results
    sc, free = _without_effect(second.scene_with_winner, second.free_with_winner, 0)
    _say(quiet, f"diagnose: {first.winner} + {second.winner} leave the data unexplained; "
         f"{first.winner} was chosen before {second.winner} was in the model: "
         f"{second.winner} alone refitted and diagnosed again")
    try:
        fr = fitmod.fit(sc, ms, free, max_iter=max_iter, quiet=quiet,
                        jacobian_lattice=jacobian_lattice)
    except (FitError, ValueError, ConvergenceError) as exc:
        _say(quiet, f"diagnose: revision not possible: {exc}")
        return None
    sc = apply_overrides(sc, fr.overrides)
    lad = list(second.ladder) + [(f"base + {second.winner}", fr.rmse)]
    res = diagnose(sc, ms, free, candidates, out, confirm_mode=confirm_mode, floor=False,
                   max_iter=max_iter, quiet=quiet, ladder=lad,
                   jacobian_lattice=jacobian_lattice)
    before, after = second.ladder[-1][1], res.ladder[-1][1]
    if res.code != "missing_physics" or res.winner in (None, first.winner) \
            or res.scene_with_winner is None or not after < before:
        _say(quiet, f"diagnose: revision kept {first.winner} ({res.code}, "
             f"{res.winner or '-'})")
        return None
    res.replaces = first.winner
    res.verdict = (f"Stepwise revision: with {second.winner} in the model, {res.winner} "
                   f"replaces {first.winner} (chosen in round 1 while {second.winner} was "
                   f"missing); the pair's RMSE {before * 1e6:.3g} um -> {after * 1e6:.3g} um. "
                   + res.verdict)
    res.report = write_report(res, out)
    return res


# ============================================================================ report
def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _write_residual(path, res: DiagnoseResult, n_best=3):
    plt = _plt()
    ana = res.analysis
    ms = res.fingerprints.measurements
    fig, axes = plt.subplots(len(ms), 1, figsize=(8, 3.4 * len(ms)), layout="constrained",
                             squeeze=False)
    rows = [r for r in ana["ranking"] if r.get("status") == "ok"][:n_best]
    for i, (ax, m) in enumerate(zip(axes[:, 0], ms)):
        proto = m.protocol or res.fingerprints.scene.schedule
        cmp.shade_phases(ax, m.time_s, proto)
        r = ana["residual_lin"][i]
        ax.plot(m.time_s, r * 1e6, ".", ms=2, color="0.35", label="residual (base refitted)")
        for j, row in enumerate(rows):
            ax.plot(m.time_s, row["explained_curve_m"][i] * 1e6, "-", lw=1.5,
                    color=f"C{j + 1}", label=f"{row['kind']} ({row['explained']:.0%})")
        noise = ana["noise_m"] * 1e6
        ax.axhspan(-noise, noise, color="0.6", alpha=0.3, lw=0)
        ax.set(xlabel="time (s)", ylabel="residual (µm)", xlim=(m.time_s[0], m.time_s[-1]))
        name = ana["per_measurement"][i]["name"]
        ax.set_title(f"{name}: residual and the best fingerprints (scaled by their fit)",
                     pad=16, fontsize=10)
        ax.legend(fontsize=8, loc="best")
        ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _write_unexplained(path, res: DiagnoseResult):
    plt = _plt()
    ana = res.analysis
    ms = res.fingerprints.measurements
    best = next((r for r in ana["ranking"] if r.get("status") == "ok"), None)
    win = next((c for c in res.confirmations if c["kind"] == res.winner
                and c.get("residual") is not None), None) if res.complete is False else None
    rests = [np.asarray(x) for x in win["residual"]] if win else _rest(ana, best)
    after = (f"the free parameters and {res.winner} refitted" if win else
             "the free parameters and the best candidate")
    fig, axes = plt.subplots(len(ms), 1, figsize=(8, 3.2 * len(ms)), layout="constrained",
                             squeeze=False)
    for i, (ax, m) in enumerate(zip(axes[:, 0], ms)):
        cmp.shade_phases(ax, m.time_s, m.protocol or res.fingerprints.scene.schedule)
        rest = rests[i]
        w = max(5, min(51, m.time_s.size // 50) | 1)
        sm = np.convolve(rest, np.ones(w) / w, mode="same")
        ax.plot(m.time_s, rest * 1e6, ".", ms=2, color="0.6", label="unexplained")
        ax.plot(m.time_s, sm * 1e6, "-", color="tab:red", lw=1.5, label=f"moving mean ({w})")
        ax.set(xlabel="time (s)", ylabel="µm")
        ax.set_title(f"{ana['per_measurement'][i]['name']}: unexplained signature (residual "
                     f"after {after})", pad=16, fontsize=10)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _write_bars(path, res: DiagnoseResult):
    plt = _plt()
    rows = res.analysis["ranking"]
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(rows) + 1.4), layout="constrained")
    y = np.arange(len(rows))[::-1]
    ef = [max(r["explained"], 0.0) * 100 for r in rows]
    ax.barh(y, ef, color=["tab:red" if i == 0 else "tab:blue" for i in range(len(rows))])
    ax.set_yticks(y, [r["kind"] for r in rows])
    ax.axvline(EF_MIN * 100, color="0.4", ls="--", lw=1, label=f"{EF_MIN:.0%}")
    for yi, v in zip(y, ef):
        inside = v > 85
        ax.text(v - 1 if inside else v + 1, yi, f"{v:.1f} %", va="center", fontsize=8,
                ha="right" if inside else "left", color="white" if inside else "black")
    ax.set(xlim=(0, 100), xlabel="explained fraction of the residual (%), free parameters "
           "projected out")
    ax.legend(fontsize=8, loc="lower right")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _write_ladder(path, ladder, noise, floor):
    plt = _plt()
    items = [(lab, v) for lab, v in ladder if v is not None and math.isfinite(v)]
    fig, ax = plt.subplots(figsize=(6, 4), layout="constrained")
    x = np.arange(len(items))
    ax.semilogy(x, [v * 1e6 for _, v in items], "o-", color="tab:red", label="RMSE")
    ax.axhline(noise * 1e6, color="0.3", ls="--", label=f"noise ({noise * 1e6:.3g} µm)")
    if floor is not None and floor.get("floor_m", 0) > 0:
        ax.axhline(floor["floor_m"] * 1e6, color="tab:purple", ls=":",
                   label=f"numerical floor ({floor['floor_m'] * 1e6:.3g} µm)")
    ax.set_xticks(x, [lab for lab, _ in items], rotation=15)
    ax.set(ylabel="RMSE (µm)", title="error ladder")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _correlated_text(ana) -> str:
    per = (ana.get("correlated_noise") or {}).get("per_measurement", [])
    if not per or not any(e.get("phi", 0) > 0.1 for e in per):
        return ""
    return " Short-range correlation of the residual (AR(1), correlated_noise): " + "; ".join(
        f"lag-1 {e['phi']:.2f}, prewhitened {e.get('whitened_verdict', '-')}, second "
        f"differences {e.get('s1_ratio', math.nan):.2f}x AR(1)'s -> "
        + ("correlated noise" if e["consistent"] else "not noise alone") for e in per) + "."


def _um(x):
    return "-" if x is None or not math.isfinite(x) else f"{x * 1e6:.3g}"


PARTIAL_CODES = ("in_progress", "interrupted", "failed")   # DiagnoseResult.code, no verdict


def write_report(res: DiagnoseResult, outdir, pictures=True) -> Path:
    """report.md, residual.png, explained.png, ladder.png (unexplained.png) and
    diagnose.json in outdir; pictures=False: the two text files only (a partial report,
    res.code one of PARTIAL_CODES: its words stand where the verdict would)."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    ana, fp = res.analysis, res.fingerprints
    if pictures:
        _write_residual(outdir / "residual.png", res)
        _write_bars(outdir / "explained.png", res)
        _write_ladder(outdir / "ladder.png", res.ladder, ana["noise_m"], res.floor)
        if res.code == "unexplained" or res.complete is False:
            _write_unexplained(outdir / "unexplained.png", res)
    title = ("Partial diagnosis" if res.code in PARTIAL_CODES else "Diagnosis")
    L = [f"# {title} of {fp.scene.name}", "", f"**{res.verdict}**", "",
         f"Free parameters: {', '.join(fp.free) or '-'}; {len(fp.measurements)} measurement(s), "
         f"{ana['n_points']} points; the fingerprints: {fp.n_members} members per protocol"
         + (f", the Jacobian and the effect columns on the {fp.column_lattice} lattice "
            f"(scaled by {', '.join(f'{x:.3g}' for x in fp.column_scale)} to this one's)"
            if fp.column_lattice else "")
         + f" ({fp.wall_s:.0f} s); {res.wall_s:.0f} s in all.", "",
         "## (i) Where the fitted base model fails", "",
         "| measurement | RMSE (µm) | ramp | dwell | return | noise (µm) | lag-1 | runs z | "
         "Ljung-Box p | verdict |", "|---|---|---|---|---|---|---|---|---|---|"]
    for e in ana["per_measurement"]:
        m, st = e["metrics"], e["structure"]
        ph = m["rmse_phase"]
        L.append(f"| {e['name']} | {_um(m['rmse'])} | {_um(ph.get('ramp'))} | "
                 f"{_um(ph.get('dwell'))} | {_um(ph.get('return'))} | {_um(m['noise'])} | "
                 f"{st['lag1_autocorr']:.3f} | {st['runs_z']:.2f} | {st['ljung_box_p']:.2g} | "
                 f"{st['verdict']} |")
    L += ["", f"Residual after a linearised re-fit of the free parameters (used above): RMSE "
          f"{_um(ana['rmse_lin_m'])} µm; of the model as given: {_um(ana['rmse_actual_m'])} µm "
          f"(chi2 {ana['chi2_actual']:.4g} -> {ana['chi2_lin']:.4g})."
          + (" The given parameters are not at the least-squares minimum." if
             ana["chi2_actual"] > 1.05 * ana["chi2_lin"] + 10 else "")
          + _correlated_text(ana), "",
          "## (ii) Candidate effects ranked by the fraction of the residual they explain", "",
          "Fingerprint = model(effect on a little) - model(base), with the free parameters' "
          "directions projected out (weights 1/noise); explained fraction EF = "
          "1 - |r - F c|^2 / |r|^2 after projection.", "",
          "| rank | effect | EF | EF of the excess over noise | columns used | fit | predicted "
          "RMSE (µm) | ΔBIC (linear) | linear estimate | nonlinearity |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in ana["ranking"]:
        if r.get("status") != "ok":
            L.append(f"| {r['rank']} | {r['kind']} | 0 | 0 | {r['status']} | | | | | |")
            continue
        est = ", ".join(f"{k} = {v:.3g}" for k, v in r["estimate"].items())
        nl = ", ".join(f"{x['eta']:.2f}" for x in r["nonlinearity"])
        L.append(f"| {r['rank']} | {r['kind']} | {r['explained']:.1%} | "
                 f"{r['explained_excess']:.1%} | {'; '.join(r['columns'])} | {r['fit']} | "
                 f"{_um(r['rmse_pred_m'])} | {r['delta_bic_lin']:+.4g} | {est} | {nl} |")
    L += ["", f"chi2 of the linearised base refit {ana['chi2_lin']:.5g} for {ana['n_points']} "
          f"points: {ana['chi2_excess']:.5g} above what white noise leaves (N - n_free). "
          "Nonlinearity: |F(s) - (s/s') F(s')| / |F(s)| between the levels 1, 1/4, 1/16 of the "
          "typical size."]
    if pictures:
        L += ["", "![explained fractions](explained.png)", "",
              "![residual and fingerprints](residual.png)"]
    L += ["", "## (iii) Confirmation by refitting", ""]
    if res.confirmations:
        L += ["| effect | mode | RMSE (µm) base -> with it | ΔAIC | ΔBIC | parameters | status |",
              "|---|---|---|---|---|---|---|"]
        for c in res.confirmations:
            pars = "; ".join(f"{k} = {c['values'][k]:.4g} +- {c['std_error'][k]:.2g} "
                             f"{c['units'][k]}" for k in c.get("free_added", [])
                             if k in c.get("values", {}))
            L.append(f"| {c['kind']} | {c['mode']} | {_um(c['base_rmse_m'])} -> "
                     f"{_um(c.get('rmse_m'))} | {c.get('delta_aic', math.nan):+.4g} | "
                     f"{c.get('delta_bic', math.nan):+.4g} | {pars} | {_status(c)} |")
        L += ["", "AIC = chi2 + 2k, BIC = chi2 + k ln N with the noise fixed at its estimate "
              "(Gaussian likelihood; k = number of free parameters); negative Δ favours the "
              "effect."]
    elif res.code in PARTIAL_CODES:
        L.append("None finished yet.")
    else:
        L.append("Not run (no systematic misfit, below the floor, no candidate above "
                 f"{EF_MIN:.0%}, or confirm_mode none).")
    L += ["", "## (v) Numerical error floor", ""]
    if res.floor:
        L += ["| check | max change (µm) | RMS change (µm) | RMS after re-fit (µm) |",
              "|---|---|---|---|"]
        for v in res.floor["variants"].values():
            if "rms_m" not in v:
                why = f"failed: {v['failed'].message}" if "failed" in v else ""
                L.append(f"| {v['label']} | {why} | | |")
                continue
            L.append(f"| {v['label']} | {_um(v['max_abs_m'])} | {_um(v['rms_m'])} | "
                     f"{_um(v['rms_after_refit_m'])} |")
        L += ["", f"Floor (root sum of squares of the after-re-fit changes): "
              f"{_um(res.floor['floor_m'])} µm, noise {_um(ana['noise_m'])} µm, residual RMS "
              f"{_um(ana['rmse_lin_m'])} µm; a missing-physics verdict needs the residual above "
              f"{FLOOR_FACTOR:g}x the floor, or a residual that the floor's curves (each within "
              f"+-{FLOOR_FACTOR:g}x) do not take down to the noise."]
    elif res.code in PARTIAL_CODES:
        L.append("Not finished yet (or skipped: floor=False / --no-floor).")
    else:
        L.append("Skipped (floor=False / --no-floor).")
    L += ["", "## Error ladder", "", "| model | RMSE (µm) |", "|---|---|"]
    L += [f"| {lab} | {_um(v)} |" for lab, v in res.ladder]
    if pictures:
        L += ["", "![error ladder](ladder.png)", ""]
    if pictures and res.code == "unexplained":
        L += ["![unexplained signature](unexplained.png)", ""]
    if res.failed:
        L += ["", "## Solves that failed", "",
              "Recorded and left out; the diagnosis went on with the rest.", "",
              "| stage | what | parameter values | message |", "|---|---|---|---|"]
        L += [f"| {f.stage} | {f.kind} | "
              + ", ".join(f"{k} = {v:.4g}" for k, v in f.values.items())
              + f" | {f.message} |" for f in res.failed]
        L.append("")
    p = outdir / "report.md"
    p.write_text("\n".join(L) + "\n", encoding="utf-8")
    summary = {"verdict": res.verdict, "code": res.code, "winner": res.winner,
               "free": fp.free, "noise_m": ana["noise_m"], "rmse_actual_m": ana["rmse_actual_m"],
               "rmse_lin_m": ana["rmse_lin_m"], "n_points": ana["n_points"],
               "ranking": [{k: v for k, v in r.items() if k not in ("explained_curve_m",)}
                           for r in ana["ranking"]],
               "confirmations": [{k: v for k, v in c.items()
                                  if k not in ("residual", "fit", "scene_overrides")}
                                 for c in res.confirmations],
               "floor": None if res.floor is None else
               {"floor_m": res.floor["floor_m"],
                "variants": {k: {kk: vv for kk, vv in v.items()
                                 if kk not in ("change_m", "change_perp_m")}
                             for k, v in res.floor["variants"].items()}},
               "ladder": res.ladder, "structure": [e["structure"] for e in
                                                   ana["per_measurement"]],
               "failed": res.failed}
    jsonio.write(outdir / "diagnose.json", summary)
    return p

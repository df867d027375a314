"""Fingerprints: one ensemble solve per protocol of the fitted base, its free-parameter
perturbations (the Jacobian) and every candidate column; F = m(effect) - m(base) at the
measured times (docs/physics.md section 8)."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import fit as fitmod
from ..effects import effect_class
from ..fit import FIT_TOLERANCE, resolve_free
from ..forward import as_measurements, loop_scene, protocol_groups, sample_model
from ..lattice_presets import LATTICE_PRESETS
from ..scene import Scene, load_scene
from .candidates import Candidate, build_candidates, candidates_for_geometry, kind_for_scene
from .options import DiagnoseOptions
from .results import DiagnoseError, FailedSolve
from .solves import effect_dicts, solve_once

JAC_STEP = 1e-2                  # ln p step of the free-parameter Jacobian (direction only)


def _freeparam_members(scene, params, h=JAC_STEP):
    """One member per free parameter: its keys at value x e^h."""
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


def fingerprints(scene_fitted, measurements, free, *, options: DiagnoseOptions | None = None,
                 tolerance=FIT_TOLERANCE, extra_members=None) -> Fingerprints:
    """One ensemble solve per protocol: the fitted base, its free-parameter perturbations and
    every candidate column.

    Parameters
    ----------
    scene_fitted : Scene or path
        The fitted base model.
    measurements : Measurement, path, or a list of them
        The data whose times and protocols the curves are sampled at.
    free : list of str
        The free parameter names (`fit.resolve_free`).
    options : DiagnoseOptions, optional
        Its candidates (effect kinds, default every built-in one; or built Candidates),
        lattice (preset of the solves, default the scene's), quiet, and jacobian_lattice:
        the free-parameter Jacobian and the columns (changes of the curve, like the fit's
        Jacobian) from this cheaper preset, scaled by `fit.lattice_scale`; the base curve
        (the residual) stays on the scene's lattice.
    tolerance : float
        Solver tolerance of the solves (`forward.loop_scene`).
    extra_members : list of dict, optional
        Override dicts solved along and returned in `extra` (synthetic truths for tests and
        demos: one solve instead of two).

    Returns
    -------
    Fingerprints
        Measurement-hook effects are applied to the base curve after the run (they only
        transform it); a failed column keeps its status and a zero curve.
    """
    opts = options or DiagnoseOptions()
    jacobian_lattice, quiet = opts.jacobian_lattice, opts.quiet
    t0 = time.time()
    scene = scene_fitted if isinstance(scene_fitted, Scene) else load_scene(scene_fitted)
    ms = as_measurements(measurements)
    if not ms:
        raise DiagnoseError("no measurements to diagnose")
    base = loop_scene(scene, opts.lattice, tolerance)
    params = [resolve_free(base, n) for n in free]
    cands, left_out = _candidates(scene, base, ms, opts.candidates)
    members = _members(base, params, cands)
    n_own = len(members)
    extra_m = [dict(m) for m in (extra_members or [])]
    if jacobian_lattice and jacobian_lattice not in LATTICE_PRESETS:
        raise DiagnoseError(f"jacobian_lattice: unknown preset {jacobian_lattice!r}; allowed: "
                            f"{', '.join(LATTICE_PRESETS)}")
    cheap = jacobian_lattice if jacobian_lattice not in (None, base.lattice.preset) else None
    failed, extra, per_m, scale = [], [], {}, {}
    for g in protocol_groups(base, ms):
        res, r0, extra_g = _solve_group(g, members, extra_m, cheap, quiet)
        extra.append(extra_g)
        failed += [(b, r.status) for b, r in enumerate(res[:n_own]) if r.status != "ok"]
        for m in g.measurements:
            per_m[id(m)], scale[id(m)] = _sample(m, g.scene, res, r0, len(params), cands,
                                                 cheap)
    for c in cands:                              # measurement order
        for col in c.columns:
            got = dict(col.curve)
            col.curve = [got[id(m)] for m in ms]
    return Fingerprints(base, list(free), params, cands, ms, [per_m[id(m)][0] for m in ms],
                        [per_m[id(m)][1] for m in ms], n_own, time.time() - t0, failed, extra,
                        cheap, [scale[id(m)] for m in ms], left_out)


def _candidates(scene, base, ms, candidates) -> tuple[list, list]:
    """The candidates (built unless given built) that run on the base's geometry, and the
    FailedSolve of each one left out."""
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
    return cands, left_out


def _members(base, params, cands) -> list[dict]:
    """The ensemble: the base, one member per free parameter, one per solved column (each
    column's `member` set; measurement-hook columns get none)."""
    base_dir = Path(base.source).parent if base.source else None
    have = effect_dicts(base)
    members = [{}] + _freeparam_members(base, params)
    for c in cands:
        for col in c.columns:
            col.curve, col.status, col.member = [], "ok", None
            if c.cls.hook != "measurement":
                col.member = len(members)
                members.append({"effects": have + [{"kind": kind_for_scene(c.kind, base_dir),
                                                    **col.values}]})
    return members


def _solve_group(g, members, extra_m, cheap, quiet):
    """One protocol's solves: (the members' runs, the base run on the scene's lattice, the
    extra members' runs); the base failing on either lattice is a DiagnoseError."""
    from ..scene_overrides import apply_overrides
    n_own = len(members)
    if cheap:
        head = solve_once(g.scene, [{}] + extra_m, quiet)
        res = solve_once(apply_overrides(g.scene, {"lattice.preset": cheap}), members, quiet)
        r0, extra_g = head[0], head[1:]
    else:
        res = solve_once(g.scene, members + extra_m, quiet)
        r0, extra_g = res[0], res[n_own:]
    for r, where in ((r0, ""), (res[0], f" (the {cheap} lattice of the fingerprints)")):
        if r.status != "ok":
            raise DiagnoseError(f"the fitted base model fails on the protocol of "
                                f"{g.measurements[0].name}{where}: {r.status}")
    return res, r0, extra_g


def _sample(m, scene, res, r0, n_params, cands, cheap):
    """One measurement's base curve and Jacobian ((u0, J), and the columns' scale factor);
    each column's curve appended to its `curve` as (id(m), curve)."""
    u0, ur = sample_model(r0, m), sample_model(res[0], m)
    # a cheaper lattice is stiffer: its changes of the curve are scaled by the ratio of the
    # two base curves (least squares), so that the linear estimates' sizes are the scene
    # lattice's to first order (one common factor: the explained fractions stay the cheap
    # columns')
    scale = fitmod.lattice_scale(u0, ur) if cheap else 1.0

    def change(i):
        return (sample_model(res[i], m) - ur) * scale
    J = [(change(1 + j) if res[1 + j].status == "ok" else np.zeros_like(u0))
         / JAC_STEP for j in range(n_params)]
    for c in cands:
        for col in c.columns:
            if col.member is None:
                curve = observe_post_hoc(c.cls, col.values, r0, scene, m)
            elif res[col.member].status != "ok":
                col.status = res[col.member].status
                curve = np.zeros_like(u0)
            else:
                curve = change(col.member)
            col.curve.append((id(m), curve))
    return (u0, np.column_stack(J) if J else np.zeros((u0.size, 0))), scale


class _SimView:
    """What a measurement-hook effect sees of the simulation when applied after the run."""

    def __init__(self, scene):
        self.base, self.scenes, self.B = scene, [scene], 1


def observe_post_hoc(cls, values, res, scene, m):
    """A measurement-hook effect (class `cls` at `values`) applied to the base run `res` of
    `scene` (exact: it only transforms the curve).

    Returns
    -------
    numpy.ndarray
        Its column at the times of measurement `m`: model with the effect - base (m).
    """
    e = cls([values], _SimView(scene))
    obs = e.observe(res.time_s, res.deflection_m, scene.schedule, 0)
    return res.deflection_at(m.time_s, np.asarray(obs, float)) - sample_model(res, m)


def fingerprint_failures(fp: Fingerprints) -> list[FailedSolve]:
    """The fingerprint members whose solve failed.

    Returns
    -------
    list of FailedSolve
        The candidates left out on the geometry, effect columns (the candidate is ranked on
        the others) and free-parameter Jacobian members (their column is set to 0).
    """
    out = list(fp.left_out) + [FailedSolve("fingerprint", c.kind, dict(col.values), col.status)
                               for c in fp.candidates for col in c.columns
                               if col.status != "ok"]
    jac = dict((b, st) for b, st in fp.failed if 1 <= b <= len(fp.params))
    for b, st in sorted(jac.items()):
        p = fp.params[b - 1]
        out.append(FailedSolve("fingerprint", f"the Jacobian member of {p.name}",
                               {p.name: p.value * math.exp(JAC_STEP)}, st))
    return out

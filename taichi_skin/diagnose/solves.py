"""The diagnosis's ensemble solves: one solve per (scene, members), remembered for the process,
and the override dicts that put an effect or a free-parameter step into a member."""
from __future__ import annotations

import json
import math
from pathlib import Path

from ..forward import scene_key, solve_members
from ..scene import Scene
from .candidates import kind_for_scene

_MEMO: dict = {}


def solve_once(scene: Scene, members: list[dict], quiet=True):
    """One ensemble solve. Members that carry effects the scene lacks are run on a Simulation
    built for them (anchored to member 0); identical solves are remembered for the process.

    Parameters
    ----------
    scene : Scene
        The base scene.
    members : list of dict
        Dotted scene-key overrides per member.
    quiet : bool
        No progress line.

    Returns
    -------
    list of RunResult
        One per member, in order.

    Raises
    ------
    KeyboardInterrupt
        When the solve was interrupted.
    """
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
        from ..simulate import Simulation
        return Simulation(scene, members, quiet=quiet, anchor=True).run()
    return solve_members(scene, members, quiet, anchor=True)


def effect_dicts(scene: Scene) -> list[dict]:
    """The scene's effects as override dicts, user files with absolute paths.

    Parameters
    ----------
    scene : Scene
        The scene (reads effects and source).

    Returns
    -------
    list of dict
        {"kind": ..., **params} per effect.
    """
    base_dir = Path(scene.source).parent if scene.source else None
    return [{"kind": kind_for_scene(e.kind, base_dir), **e.params} for e in scene.effects]


def with_effect(scene: Scene, params, dtheta_ln, spec) -> dict:
    """Overrides of `scene`: the free parameters `params` (fit.FreeParam) stepped by dtheta_ln
    and the effect `spec` appended to the scene's effects (a stepped free effect parameter
    goes into its effect's entry: the whole "effects" list replaces the scene's).

    Parameters
    ----------
    scene : Scene
        The base scene.
    params : list of FreeParam
        The free parameters.
    dtheta_ln : sequence of float
        Their steps in ln p.
    spec : dict
        The effect to append ({"kind": ..., **params}).

    Returns
    -------
    dict
        Dotted scene-key overrides, with the whole "effects" list.
    """
    ov = overrides_at(params, dtheta_ln)
    effs = effect_dicts(scene)
    for k in [k for k in ov if k.startswith("effects.")]:
        _, i, q = k.split(".", 2)
        effs[int(i)][q] = ov.pop(k)
    ov["effects"] = effs + [spec]
    return ov


def overrides_at(params, dtheta_ln) -> dict:
    """Overrides of the free parameters `params` (fit.FreeParam) stepped by dtheta_ln.

    Parameters
    ----------
    params : list of FreeParam
        The free parameters.
    dtheta_ln : sequence of float
        Their steps in ln p.

    Returns
    -------
    dict of str to float
        Dotted scene key -> value (in the key's unit).
    """
    return {k: p.value * math.exp(float(d)) for p, d in zip(params, dtheta_ln) for k in p.keys}

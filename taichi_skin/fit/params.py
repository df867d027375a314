"""The fitted quantities: names onto scene keys, units, start values and bounds."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..scene import Scene
from ..scene_checks import MATERIAL_KEYS
from .options import DEFAULT_BOUND_FACTOR, FitError


@dataclass
class FreeParam:
    """One fitted quantity: its name, the scene keys it sets, the scene's value and unit."""
    name: str
    keys: tuple[str, ...]
    value: float
    unit: str


_UNITS = (("MPa_s", "MPa s"), ("Pa_s", "Pa s"), ("nl_min", "NL/min"), ("kg_m3", "kg/m3"),
          ("MPa", "MPa"), ("Pa", "Pa"), ("mm", "mm"), ("um", "um"), ("s", "s"), ("K", "K"),
          ("m", "m"))


def unit_of(key: str) -> str:
    """The unit a scene key carries in its name.

    Parameters
    ----------
    key : str
        A dotted scene key (`layers.HY.eta_d_MPa_s`) or its last part.

    Returns
    -------
    str
        The unit ("MPa s" for `eta_d_MPa_s`); "" if the name carries none.
    """
    last = key.rsplit(".", 1)[-1]
    for suffix, unit in _UNITS:
        if last.endswith("_" + suffix):
            return unit
    return ""


_NOT_FREE = ("schedule", "lattice", "probes", "rev", "outputs", "solver", "name")


def _scene_value(scene: Scene, key: str):
    """Value of a dotted scene key read from the dataclasses (None if absent)."""
    parts = key.split(".")
    if parts[0] == "layers" and len(parts) == 3:
        return getattr(scene.layer(parts[1]), parts[2])
    if parts[0] == "effects" and len(parts) == 3 and parts[1].isdigit():
        return scene.effects[int(parts[1])].params.get(parts[2])
    if key == "jet.peak_pressure_Pa":
        return scene.jet.peak_pressure_Pa_effective
    obj = scene
    for p in parts:
        obj = getattr(obj, p)
    return obj


def _tied(scene: Scene, name: str) -> FreeParam:
    """Several names joined by "+": one value sets them all."""
    parts = [resolve_free(scene, n) for n in name.split("+")]
    vals = [q.value for q in parts]
    if max(vals) > min(vals) * (1 + 1e-12):
        raise FitError(f"free parameter {name!r}: the tied keys differ "
                       f"({dict((q.name, q.value) for q in parts)}); allowed: tied keys "
                       "of one value")
    return FreeParam(name, tuple(k for q in parts for k in q.keys), vals[0], parts[0].unit)


def _keys_of(scene: Scene, name: str) -> tuple[str, ...]:
    """The scene keys a single (untied) name sets; FitError for names that cannot be free."""
    layers = [l.name for l in scene.layers]
    parts = name.split(".")
    if len(parts) == 2 and parts[0] in ("all", "material", *layers):
        if parts[1] not in MATERIAL_KEYS:
            raise FitError(f"free parameter {name!r}: {parts[1]!r} is not a layer key; allowed: "
                           f"{', '.join(MATERIAL_KEYS)}")
        targets = layers if parts[0] in ("all", "material") else [parts[0]]
        return tuple(f"layers.{l}.{parts[1]}" for l in targets)
    if parts[0] in _NOT_FREE:
        raise FitError(f"free parameter {name!r}: {parts[0]} keys are shared by the ensemble "
                       "members and cannot be fitted; allowed: layer keys (HY.E_inf_MPa, "
                       "all.E1_MPa), jet.*, effects.N.*")
    return (name,)


def resolve_free(scene: Scene, name: str) -> FreeParam:
    """Map a free-parameter name onto the scene keys it sets.

    Parameters
    ----------
    scene : Scene
        The scene whose values are the start.
    name : str
        `HY.X` (one layer), `all.X` or `material.X` (every layer, one common value), a dotted
        numeric scene key (`jet.width_mm`, `effects.0.E2_MPa`), or several of those joined
        by "+" (tied: one value sets them all, e.g. an equi-biaxial
        `effects.0.sigma_x_kPa+effects.0.sigma_y_kPa` that an on-axis probe cannot split).

    Returns
    -------
    FreeParam
        The name, its keys, the scene's (nonzero, finite) value and the unit.

    Raises
    ------
    FitError
        An unknown key, a key shared by the ensemble members (schedule, lattice, solver,
        ...), a zero or non-numeric value, or layers that differ under `all.X`.
    """
    if "+" in name:
        return _tied(scene, name)
    layers = [l.name for l in scene.layers]
    parts = name.split(".")
    keys = _keys_of(scene, name)
    try:
        vals = [_scene_value(scene, k) for k in keys]
    except (AttributeError, StopIteration, IndexError, KeyError):
        raise FitError(f"free parameter {name!r}: no such scene key; allowed: LAYER.KEY with "
                       f"LAYER in all, {', '.join(layers)} and KEY in {', '.join(MATERIAL_KEYS)}, "
                       "or a numeric scene key such as jet.width_mm") from None
    ok = [isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v != 0
          for v in vals]
    if not all(ok) or len({v > 0 for v in vals}) > 1:
        raise FitError(f"free parameter {name!r}: scene value {vals} is not a nonzero finite "
                       "number of one sign; allowed: nonzero parameters (fitted as "
                       "ln(p / p_start): the sign is kept)")
    if max(vals) - min(vals) > 1e-12 * max(abs(v) for v in vals):
        raise FitError(f"free parameter {name!r}: the layers differ ({dict(zip(keys, vals))}); "
                       "one value cannot replace them; allowed: per-layer names such as "
                       f"{parts[0] if len(parts) > 1 else 'HY'}.{parts[-1]} -> HY.{parts[-1]}")
    return FreeParam(name, keys, float(vals[0]), unit_of(keys[0]))


def overrides_of(params: list[FreeParam], values) -> dict[str, float]:
    """The scene overrides {key: value} that set each parameter's keys to its value.

    Parameters
    ----------
    params : list of FreeParam
        The free parameters.
    values : sequence of float
        One value per parameter, in the unit of its scene keys.

    Returns
    -------
    dict of str to float
        Dotted scene key -> value.
    """
    return {k: float(v) for p, v in zip(params, values) for k in p.keys}


def member_sets(params: list[FreeParam], values, h) -> list[dict[str, float]]:
    """The ensemble members of one forward-difference evaluation.

    Parameters
    ----------
    params : list of FreeParam
        The free parameters.
    values : sequence of float
        Their values at the evaluation point.
    h : float or array of shape (n,)
        The step in ln|p| of each parameter (negative: a backward step).

    Returns
    -------
    list of dict
        The nominal overrides, then one set per parameter with ln|p_j| + h[j].
    """
    h = np.broadcast_to(np.asarray(h, float), (len(params),))
    members = [overrides_of(params, values)]
    for j in range(len(params)):
        v = np.array(values, float)
        v[j] *= math.exp(h[j])
        members.append(overrides_of(params, v))
    return members


def effect_default_bounds(scene: Scene, params: list[FreeParam], start: dict) -> dict:
    """Default bounds of effect parameters, kept inside their `Param` bounds.

    A scene file is checked against those bounds when it loads, so the fitted scene must lie
    within them.

    Parameters
    ----------
    scene : Scene
        The scene whose effects the parameters belong to.
    params : list of FreeParam
        The free parameters (those that are not one effect key are left out).
    start : dict
        {name: start value}.

    Returns
    -------
    dict
        {name: (lower, upper)}: start/100 .. start*100 clipped to the Param's bounds, for the
        effect parameters whose start lies strictly inside them.
    """
    from ..effects import effect_class
    base_dir = Path(scene.source).parent if scene.source else None
    out = {}
    for p in params:
        parts = p.keys[0].split(".")
        if len(p.keys) != 1 or parts[0] != "effects" or len(parts) != 3:
            continue
        par = effect_class(scene.effects[int(parts[1])].kind, base_dir).params.get(parts[2])
        s = start[p.name]
        if par is None or s == 0:
            continue
        a, c = sorted((s / DEFAULT_BOUND_FACTOR, s * DEFAULT_BOUND_FACTOR))
        a, c = max(a, min(par.lower, par.off)), min(c, max(par.upper, par.off))
        if a < s < c:                   # else resolve_bounds says what is wrong with the start
            out[p.name] = (a, c)
    return out


def resolve_bounds(params: list[FreeParam], start: dict,
                   bounds: dict | None) -> tuple[list[float], list[float]]:
    """The lower and upper bound of each parameter.

    Parameters
    ----------
    params : list of FreeParam
        The free parameters.
    start : dict
        {name: start value}.
    bounds : dict, optional
        {name: (lo, hi)}, either side None for open (0 or inf on the start's side of 0);
        default start/100 .. start*100 (a Poisson ratio below 0.5).

    Returns
    -------
    tuple of list of float
        The lower bounds and the upper bounds, in the order of `params`.

    Raises
    ------
    FitError
        A start that does not lie strictly inside its bounds, on its own side of 0.
    """
    lo, hi = [], []
    for p in params:
        b = (bounds or {}).get(p.name)
        s = start[p.name]
        a, c = b if b is not None else sorted((s / DEFAULT_BOUND_FACTOR,
                                                s * DEFAULT_BOUND_FACTOR))
        if b is None and p.keys[0].endswith(".nu"):       # Poisson ratio: 0 <= nu < 0.5
            c = min(c, 0.4999)
        a = (0.0 if s > 0 else -math.inf) if a is None else float(a)
        c = (math.inf if s > 0 else 0.0) if c is None else float(c)
        if not ((0 <= a < s < c) if s > 0 else (a < s < c <= 0)):
            raise FitError(f"bounds of {p.name}: start {s:g} must lie strictly inside "
                           f"({a:g}, {c:g}) on its own side of 0; allowed: 0 <= lower < start "
                           "< upper, or lower < start < upper <= 0 for a negative start")
        lo.append(a)
        hi.append(c)
    return lo, hi


def _expand(scene: Scene, name: str) -> tuple[str, ...]:
    """Scene keys of a short name (`HY.X`, `all.X`, `material.X`); other keys as they are."""
    layers = [l.name for l in scene.layers]
    parts = name.split(".")
    if len(parts) == 2 and parts[0] in ("all", "material"):
        return tuple(f"layers.{l}.{parts[1]}" for l in layers)
    if len(parts) == 2 and parts[0] in layers:
        return (f"layers.{name}",)
    return (name,)


def set_overrides(scene: Scene, overrides: dict) -> dict:
    """A parameter set with short names as scene overrides.

    Parameters
    ----------
    scene : Scene
        The scene whose layers `all.X` expands to.
    overrides : dict
        {name: value} with names such as `HY.E_inf_MPa`, `all.E1_MPa` or full scene keys.

    Returns
    -------
    dict
        {scene key: value}.
    """
    return {k: v for name, v in overrides.items() for k in _expand(scene, name)}

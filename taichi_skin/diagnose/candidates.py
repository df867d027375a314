"""Candidate effects and their fingerprint columns: each effect switched on a little (its
amplitude at the `typical` size and 1/4, 1/16 of it; a time-like shape parameter scanned over
the protocol's time scales). No solves (docs/physics.md section 8)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..effects import Param, effect_class, registry
from .results import DiagnoseError, FailedSolve

LEVELS = (1.0, 0.25, 0.0625)     # "switched on a little": typical size, scaled down
SCAN_LEVEL = 0.25                # amplitude of the shape-scan members
SCAN_POINTS = 5
MIRROR_LEVELS = (1.0, 0.25)      # levels below off of a two-sided ratio (two_sided_ratio)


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


def level_value(p: Param, s: float) -> float:
    """A parameter a fraction s of the way from off to typical (geometric for log params
    whose off value is positive, e.g. a ratio with off = 1).

    Parameters
    ----------
    p : Param
        The effect parameter (reads off, typical, log and its bounds; in its own unit).
    s : float
        The fraction of the way (0: off, 1: typical).

    Returns
    -------
    float
        The parameter's value (its unit).
    """
    if p.log and p.off > 0 and p.typical > 0:
        return p.off * (p.typical / p.off) ** s
    return p.off + s * (p.typical - p.off)


def level_of(p: Param, v: float) -> float:
    """The inverse of level_value: the fraction s of the way from off to typical at v.

    Parameters
    ----------
    p : Param
        The effect parameter (reads off, typical, log and its bounds; in its own unit).
    v : float
        A value of the parameter (its unit).

    Returns
    -------
    float
        The fraction s (inf for a non-positive v of a log parameter).
    """
    if p.log and p.off > 0 and p.typical > 0:
        return math.log(v / p.off) / math.log(p.typical / p.off) if v > 0 else math.inf
    return (v - p.off) / (p.typical - p.off)


def from_coefficient(p: Param, level_value: float, c: float) -> float:
    """Linear estimate: the column at level_value, scaled by c.

    Parameters
    ----------
    p : Param
        The effect parameter (reads off, typical, log and its bounds; in its own unit).
    level_value : float
        The parameter's value at the column's level (its unit).
    c : float
        The column's coefficient in the linear fit.

    Returns
    -------
    float
        The estimated value (its unit): geometric in c for a log parameter with off > 0.
    """
    if p.log and p.off > 0 and level_value > 0:
        return p.off * (level_value / p.off) ** c
    return p.off + c * (level_value - p.off)


def one_sided(p: Param, level_value: float) -> bool:
    """True when the parameter cannot cross its off value (c >= 0).

    Parameters
    ----------
    p : Param
        The effect parameter (reads off, typical, log and its bounds; in its own unit).
    level_value : float
        The parameter's value at the column's level (its unit).

    Returns
    -------
    bool
    """
    if level_value >= p.off:
        return p.lower >= p.off
    return p.upper <= p.off


def two_sided_ratio(p: Param) -> bool:
    """A log parameter whose off value is a positive ratio with room on both sides (the
    volumetric creep's tau_v / tau_d): switched on above or below off, with responses
    that are not mirror images (a fast volumetric relaxation saturates, a slow one does not).

    Parameters
    ----------
    p : Param
        The effect parameter (reads off, typical, log and its bounds; in its own unit).

    Returns
    -------
    bool
    """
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

    Parameters
    ----------
    kinds : list of str, optional
        Effect kinds (built-in names or "file.py:Class"), default every built-in one.
    base_dir : path, optional
        The folder user effect files are relative to.
    durations : list of tuple
        (ramp_s, dwell_s, return_s) per protocol, for the scan of time parameters.
    existing : collection of str
        Kinds already in the scene (left out: one effect of a kind per scene).

    Returns
    -------
    list of Candidate
        Each with its columns: the amplitudes at LEVELS x typical, a ratio with room on both
        sides also below off, each amplitude alone, each shape parameter scanned at
        SCAN_LEVEL; and the column pairs that may be combined.
    """
    effect_class("second_maxwell")                # fills the registry
    # by default the added effects; the base model's own choices (its elastic law) on request
    kinds = list(kinds) if kinds else sorted(k for k, c in registry.items() if not c.base_choice)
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
                vals[a] = level_value(cls.params[a], s)
            vals.update(shape_vals)
            cols.append(Column(cls.name if ":" not in kind else kind, label, vals,
                               tuple(amp_keys), s, dict(shape_vals)))
            return len(cols) - 1

        joint = "+".join(amp)
        for s in LEVELS:
            col(f"{joint} at {s:g} x typical", amp, s, {})
        if len(amp) == 1 and two_sided_ratio(cls.params[amp[0]]):
            for s in MIRROR_LEVELS:       # the other side of off: off * (off / typical)^s
                v = level_value(cls.params[amp[0]], -s)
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




def candidates_for_geometry(cands, scene) -> tuple[list, list]:
    """The candidates that run on the scene's geometry.

    Returns
    -------
    tuple
        (the candidates whose every column, and so every refit, keeps the scene's symmetry;
        a FailedSolve for each one left out: on the ring lattice unequal pre-tension
        columns, a user effect that does not declare itself axisymmetric).
    """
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


def kind_for_scene(kind: str, base_dir) -> str:
    """A user effect "file.py:Class" with an absolute path (members lose the scene's folder).

    Parameters
    ----------
    kind : str
        An effect kind: a catalogue name, or "file.py:Class".
    base_dir : str, Path or None
        The scene's folder, against which a relative file is resolved.

    Returns
    -------
    str
        The kind, with the file made absolute for a user effect.
    """
    if ":" in kind:
        file, cls = kind.rsplit(":", 1)
        path = Path(file)
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        return f"{path.resolve()}:{cls}"
    return kind


def a_little(p: Param, like: float) -> float:
    """The effect switched on a little (the smallest fingerprint level), on the side of off
    where `like` lies (a signed parameter estimated below 0 is started below 0).

    Parameters
    ----------
    p : Param
        The effect parameter (reads off, typical, log and its bounds; in its own unit).
    like : float
        An estimate whose sign says on which side to start.

    Returns
    -------
    float
        The starting value (its unit).
    """
    v = level_value(p, LEVELS[-1])
    return p.off - (v - p.off) if like < 0 <= p.off and not p.log else v


def clip_values(c: Candidate, vals: dict) -> dict:
    """Effect values within their parameters' bounds; a one-sided parameter on the wrong
    side of its off value is set to off.

    Parameters
    ----------
    c : Candidate
        The candidate (its effect class's params: off, typical, lower, upper).
    vals : dict of str to float
        Parameter name -> value (its unit).

    Returns
    -------
    dict of str to float
        The clipped values, same keys.
    """
    out = {}
    for k, v in vals.items():
        p = c.cls.params[k]
        if v == p.off:
            out[k] = float(v)
            continue
        out[k] = float(min(max(v, p.lower), p.upper)) if (v - p.off) * (p.typical - p.off) > 0 \
            or p.lower < p.off else float(p.off)
    return out


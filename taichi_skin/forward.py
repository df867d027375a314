"""The forward model: (scene, members, measurements) -> model curves at the measured times.

    groups = protocol_groups(loop_scene(scene), as_measurements(["a.csv", "b.csv"]))
    runs = solve_members(groups[0].scene, [{}, {"layers.HY.E_inf_MPa": 0.003}])
    u = sample_model(runs[1], groups[0].measurements[0])

The one place where fit, diagnose, the dwell study and the cohort runner run ensembles. It keeps
the process's Simulations (their compiled kernels) keyed by the scene's value and ensemble size,
so that a later solve of the same scene swaps the members in (`Simulation.set_members`) instead
of compiling again. Each measurement runs on its own protocol (`protocol_overrides`);
measurements that share one share an ensemble solve (`protocol_groups`).
"""
from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import compare as cmp
from .measurements import Measurement, read_measurements
from .spikes import screen_spikes
from .scene_schema import Scene

NOISE_FLOOR_REL = 1e-6             # noise-free (synthetic) data: sigma = 1e-6 x peak
CACHE_SIZE = 6                     # Simulations kept per process (each holds its kernels)


@dataclass
class ProtocolGroup:
    """Measurements that share one protocol, hence one ensemble solve of `scene`."""
    scene: Scene
    measurements: list[Measurement]


def scene_key(scene: Scene) -> tuple:
    """A hashable value equal for equal scenes: the dataclass fields, nested, as tuples.

    Parameters
    ----------
    scene : Scene
        The scene to key.

    Returns
    -------
    tuple
        Nested (name, value) tuples of the scene's fields; NaN as "nan", arrays flattened.
    """
    def freeze(x):
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            return (type(x).__name__,) + tuple((f.name, freeze(getattr(x, f.name)))
                                               for f in dataclasses.fields(x))
        if isinstance(x, dict):
            return tuple(sorted((str(k), freeze(v)) for k, v in x.items()))
        if isinstance(x, (list, tuple)):
            return tuple(freeze(v) for v in x)
        if isinstance(x, float) and math.isnan(x):
            return "nan"                        # NaN != NaN would make a key never hit
        if isinstance(x, np.ndarray):
            return tuple(x.ravel().tolist())
        return x
    return freeze(scene)


class SimulationCache:
    """The process's Simulations, most recently used last, at most `size` of them."""

    def __init__(self, size: int = CACHE_SIZE):
        self.size = size
        self._sims: OrderedDict[tuple, object] = OrderedDict()

    def clear(self):
        self._sims.clear()

    def solve(self, base: Scene, members: list[dict], quiet: bool = True, anchor: bool = False):
        """One ensemble solve of `members` on `base` (see solve_members)."""
        from .simulate import Simulation
        members = [dict(m or {}) for m in members]
        key = scene_key(base)
        # a kept Simulation with more members pads them: worth it up to twice the members
        # (the force kernel's cost grows with them; a new Simulation of a compiled shape is cheap)
        hits = [k for k in self._sims if k[0] == key and len(members) <= k[1] <= 2 * len(members)]
        sim = None
        if hits:
            k = min(hits, key=lambda k: k[1])
            sim = self._sims[k]
            self._sims.move_to_end(k)
            if not sim.set_members(members + [members[0]] * (sim.B - len(members))):
                del self._sims[k]                # other effect kinds: a new one replaces it
                sim = None
        if sim is None:
            sim = Simulation(base, members, quiet=quiet)
            self._sims[(key, len(members))] = sim
            while len(self._sims) > self.size:
                self._sims.popitem(last=False)
        sim.quiet, sim.anchor = quiet, anchor
        return sim.run()[: len(members)]


CACHE = SimulationCache()


def solve_members(base: Scene, members: list[dict], quiet: bool = True, anchor: bool = False):
    """One ensemble solve of `members` (override dicts) on `base`.

    Parameters
    ----------
    base : the scene every member starts from (lattice, schedule and protocol shared).
    members : one dict of dotted scene-key overrides per member ({} is the base itself).
    quiet : no progress line.
    anchor : the members are small perturbations of the first: each step starts them from
        its solution (fewer iterations, agreement to the solver tolerance).

    Returns
    -------
    list of RunResult, one per member, in order.
    """
    return CACHE.solve(base, members, quiet, anchor)


def protocol_overrides(m: Measurement, scene: Scene) -> dict:
    """Scene overrides that put the model on the measurement's protocol.

    The return is lengthened when the record goes on after the protocol, so the model covers
    every sample (nothing is extrapolated).

    Parameters
    ----------
    m : Measurement
        The measurement; its protocol (ramp, dwell, return in s; flux in nl/min) and last
        time (s).
    scene : Scene
        The model scene whose schedule is the default.

    Returns
    -------
    dict
        Dotted scene-key overrides ("schedule.ramp_s", "schedule.dwell_s",
        "schedule.return_s", "jet.flux_nl_min"); empty when the scene already fits.
    """
    s = scene.schedule
    ramp, dwell, ret = s.ramp_s, s.dwell_s, s.return_s
    ov = {}
    if m.protocol is not None:
        ramp, dwell, ret = m.protocol.ramp_s, m.protocol.dwell_s, m.protocol.return_s
        ov.update({"schedule.ramp_s": ramp, "schedule.dwell_s": dwell})
        if m.protocol.flux_nl_min is not None:
            ov["jet.flux_nl_min"] = m.protocol.flux_nl_min
    ret = max(ret, float(m.time_s[-1]) - ramp - dwell)
    if ret != s.return_s or m.protocol is not None:
        ov["schedule.return_s"] = float(ret)
    return ov


def protocol_groups(scene: Scene, ms: list[Measurement]) -> list[ProtocolGroup]:
    """The measurements grouped by protocol, each group with the scene on its protocol.

    Parameters
    ----------
    scene : Scene
        The model scene.
    ms : list of Measurement
        The measurements to group.

    Returns
    -------
    list of ProtocolGroup
        One per distinct protocol, in order of first appearance.
    """
    from .scene_overrides import apply_overrides
    out: dict[tuple, ProtocolGroup] = {}
    for m in ms:
        ov = protocol_overrides(m, scene)
        key = tuple(sorted(ov.items()))
        if key not in out:
            out[key] = ProtocolGroup(apply_overrides(scene, ov), [])
        out[key].measurements.append(m)
    return list(out.values())


def sample_model(res, m: Measurement) -> np.ndarray:
    """Model deflection at the measured times, as the laser sees it (measurement effects
    applied: RunResult.observed_m when set); a pre-ramp baseline (t < 0) is at rest.

    Parameters
    ----------
    res : RunResult
        The solve's result.
    m : Measurement
        The measurement whose times (s) are sampled.

    Returns
    -------
    numpy.ndarray
        Model deflection (m) at ``m.time_s``.
    """
    return res.deflection_at(m.time_s)


def measurement_sigma(m: Measurement) -> tuple[np.ndarray, str]:
    """Per-point 1-sigma of a measurement and where it came from: the file's sigma_mm
    column, else the noise estimated from the data (a floor of 1e-6 x peak when noise-free).

    Parameters
    ----------
    m : Measurement
        The measurement (deflection in m, optional sigma_m in m).

    Returns
    -------
    sigma : numpy.ndarray
        1-sigma per point (m), the shape of ``m.time_s``.
    source : str
        Where sigma came from, in words.
    """
    if m.sigma_m is not None:
        return np.asarray(m.sigma_m, float), "sigma_mm column"
    s = cmp.estimate_noise(m.deflection_m)
    floor = NOISE_FLOOR_REL * float(np.max(np.abs(m.deflection_m)))
    if s <= floor:
        return np.full(m.time_s.shape, max(floor, 1e-12)), "noise-free data: floor 1e-6 x peak"
    return np.full(m.time_s.shape, s), "estimated: " + cmp.NOISE_ESTIMATOR


def as_measurements(items, drop_spikes=True) -> list[Measurement]:
    """Measurement objects, CSV paths or folders -> screened Measurements (screen_spikes).

    Parameters
    ----------
    items : Measurement, str, Path, list of them, or None
        Objects, CSV files or folders (a folder stands for its sorted *.csv files).
    drop_spikes : bool
        Drop the spikes found rather than only flag them.

    Returns
    -------
    list of Measurement
        The screened measurements; empty for None.
    """
    if items is None:
        return []
    if isinstance(items, (Measurement, str, Path)):
        items = [items]
    out = []
    for x in items:                       # a folder stands for its *.csv files, sorted
        # objects made in Python are screened for spikes as a file is when it is read
        out += ([screen_spikes(x, drop_spikes)] if isinstance(x, Measurement) else
                read_measurements([x], drop_spikes))
    return out


def loop_scene(scene: Scene, lattice: str | None = None, tolerance: float | None = None) -> Scene:
    """The scene on `lattice` (a preset; None keeps the scene's) with the solver tolerance
    tightened to `tolerance` when it is looser (the fit's and diagnosis's solves).

    Parameters
    ----------
    scene : Scene
        The scene to start from.
    lattice : str or None
        A lattice preset name; None keeps the scene's lattice.
    tolerance : float or None
        The loosest relative solver tolerance allowed; None keeps the scene's.

    Returns
    -------
    Scene
        A new scene with the overrides applied.
    """
    from .scene_overrides import apply_overrides
    ov = {}
    if lattice:
        ov["lattice.preset"] = lattice
    if tolerance is not None and scene.solver.tolerance > tolerance:
        ov["solver.tolerance"] = tolerance
    return apply_overrides(scene, ov)

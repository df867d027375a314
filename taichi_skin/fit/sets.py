"""The paper's procedure: given trial sets ranked by e_rel (Eq. 11), next to the RMSE."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import compare as cmp
from ..forward import as_measurements, loop_scene, protocol_groups, sample_model, solve_members
from ..scene import Scene
from .options import FIT_TOLERANCE
from .params import set_overrides


@dataclass
class SetRow:
    """One trial set run on the measurements (`evaluate_sets`).

    Attributes
    ----------
    name : str
        The set's name.
    e_rel : float
        The paper's relative error (sum u_exp - sum u_num) / sum u_exp over all points
        (NaN where a run failed).
    abs_e_rel : float
        |e_rel|.
    rmse_m : float
        RMSE (m) over all points.
    per_measurement : dict
        {measurement name: {"e_rel": ..., "rmse_m": ...}}.
    status : str
        "ok" or the failed run's status.
    overrides : dict
        The set as given.
    rank_rmse, rank_e_rel : int
        1 for the best.
    """
    name: str
    e_rel: float
    abs_e_rel: float
    rmse_m: float
    per_measurement: dict
    status: str
    overrides: dict
    rank_rmse: int = 0
    rank_e_rel: int = 0


@dataclass
class _Sums:
    """Per set: sums of data and model, squared residual, per-measurement figures."""
    data: float = 0.0
    model: float = 0.0
    sq: float = 0.0
    per: dict = field(default_factory=dict)
    status: str = "ok"


def _accumulate(base: Scene, ms, names, members, sums, quiet) -> int:
    """Run all sets on every protocol; add into sums; the number of points."""
    npts = 0
    for g in protocol_groups(base, ms):
        results = solve_members(g.scene, members, quiet)   # the fit's model (tolerance too)
        for m in g.measurements:
            npts += m.time_s.size
            for n, r in zip(names, results):
                if r.status != "ok":
                    sums[n].status = r.status
                    continue
                u = sample_model(r, m)
                met = cmp.metrics(m.time_s, m.deflection_m, u, m.protocol or g.scene.schedule)
                sums[n].per[m.name] = {"e_rel": met["e_rel"], "rmse_m": met["rmse"]}
                sums[n].data += float(np.sum(m.deflection_m))
                sums[n].model += float(np.sum(u))
                sums[n].sq += float(np.sum((m.deflection_m - u) ** 2))
    return npts


def evaluate_sets(scene: Scene, measurements, sets: dict[str, dict], *,
                  lattice: str | None = None, quiet: bool = True,
                  tolerance: float | None = FIT_TOLERANCE) -> list[SetRow]:
    """Rank given parameter sets on measurements by |e_rel| (the paper's Eq. 11) and by RMSE.

    All sets of one protocol run as one ensemble.

    Parameters
    ----------
    scene : Scene
        The model.
    measurements : Measurement, CSV path or folder, or a list of them
        Each runs on its own protocol.
    sets : dict
        {name: overrides}, short names allowed (`set_overrides`); `paper_sets` gives the
        paper's.
    lattice : str, optional
        Lattice preset; default the scene's.
    quiet : bool
        No solver progress.
    tolerance : float, optional
        DR tolerance (at least this tight).

    Returns
    -------
    list of SetRow
        One per set, sorted by |e_rel|, with both ranks.
    """
    ms = as_measurements(measurements)
    base = loop_scene(scene, lattice, tolerance)
    names = list(sets)
    members = [set_overrides(base, sets[n]) for n in names]
    sums = {n: _Sums() for n in names}
    npts = _accumulate(base, ms, names, members, sums, quiet)
    rows = []
    for n in names:
        s = sums[n]
        ok = s.status == "ok"
        e = (s.data - s.model) / s.data if ok and s.data else math.nan
        rows.append(SetRow(name=n, e_rel=e, abs_e_rel=abs(e),
                           rmse_m=math.sqrt(s.sq / npts) if ok else math.nan,
                           per_measurement=s.per, status=s.status, overrides=sets[n]))
    key_inf = lambda v: v if math.isfinite(v) else math.inf  # noqa: E731
    for i, r in enumerate(sorted(rows, key=lambda r: key_inf(r.rmse_m))):
        r.rank_rmse = i + 1
    rows.sort(key=lambda r: key_inf(r.abs_e_rel))
    for i, r in enumerate(rows):
        r.rank_e_rel = i + 1
    return rows


def format_sets(rows: list[SetRow], reference: dict | None = None) -> str:
    """The evaluate_sets table as text.

    Parameters
    ----------
    rows : list of SetRow
        `evaluate_sets`.
    reference : dict, optional
        {set name: the paper's e_rel} (`paper_relative_errors`), a column.

    Returns
    -------
    str
        One line per set.
    """
    head = f"{'set':<14} {'e_rel':>9} {'rank':>4} {'RMSE um':>9} {'rank':>4}"
    if reference:
        head += f" {'paper e_rel':>11}"
    lines = [head]
    for r in rows:
        line = (f"{r.name:<14} {r.e_rel:+9.4f} {r.rank_e_rel:>4d} "
                f"{r.rmse_m * 1e6:9.3f} {r.rank_rmse:>4d}")
        if reference:
            ref = reference.get(r.name)
            line += f" {ref:11.4f}" if ref is not None else f" {'':>11}"
        lines.append(line + ("" if r.status == "ok" else f"  {r.status}"))
    return "\n".join(lines)

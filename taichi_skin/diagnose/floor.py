"""The numerical error floor: the fitted base re-run with halved time steps, a 10x tighter
solver and the next finer lattice; its change after projecting out the free parameters (what a
re-fit cannot absorb) is the floor (docs/physics.md section 8)."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..forward import measurement_sigma, protocol_groups, sample_model
from ..lattice_presets import FINER_PRESET
from .fingerprints import Fingerprints
from .results import DiagnoseError, FailedSolve
from .rules import FLOOR_FACTOR
from .screening import perp, projector, stack
from .solves import solve_once

FINER = FINER_PRESET          # the floor's lattice: the next finer preset of the geometry


@dataclass
class FloorVariant:
    """One check of the floor: its label and the change of the model at the measured times
    (m); a check that did not run has `failed` (or only its label: nothing to run)."""
    label: str
    max_abs_m: float | None = None        # max |change|
    rms_m: float | None = None            # RMS change
    rms_after_refit_m: float | None = None   # RMS change after projecting out the free
    #                                          parameters (what a re-fit cannot absorb)
    change_m: np.ndarray | None = None
    change_perp_m: np.ndarray | None = None
    wall_s: float | None = None
    failed: FailedSolve | None = None

    @property
    def ran(self) -> bool:
        """The check ran and gave its change."""
        return self.rms_m is not None

    def summary(self) -> dict:
        """The check's figures without its curves (diagnose.json)."""
        out = {"label": self.label}
        if self.ran:
            out.update(max_abs_m=self.max_abs_m, rms_m=self.rms_m,
                       rms_after_refit_m=self.rms_after_refit_m, wall_s=self.wall_s)
        if self.failed is not None:
            out["failed"] = self.failed
        return out


@dataclass
class Floor:
    """The numerical error floor: its checks and the root sum of squares of their changes
    after a re-fit (`floor_m`)."""
    variants: dict = field(default_factory=dict)     # check name -> FloorVariant
    which: list = field(default_factory=list)
    floor_m: float = 0.0
    floor_raw_max_m: float = 0.0                     # the largest raw change of a check


@dataclass(frozen=True)
class FloorShare:
    """How much of the residual the floor's curves explain (`floor_share`)."""
    coef: list                  # per check that ran, within +-FLOOR_FACTOR
    explained: float
    rms_after_m: float


def _variant(sc, v) -> tuple[dict, str] | None:
    """The overrides and label of floor check v on scene sc (None: no finer lattice)."""
    ov = {}
    if v == "steps":
        s = sc.schedule
        if s.adaptive:
            ov["schedule.adaptive_tol"] = s.adaptive_tol / 4
            return ov, f"adaptive_tol {s.adaptive_tol:g} -> {s.adaptive_tol / 4:g}"
        ov.update({"schedule.dt_ramp_s": s.dt_ramp_s / 2, "schedule.dt_dwell_s": s.dt_dwell_s / 2,
                   "schedule.dt_return_s": s.dt_return_s / 2})
        if s.return_growth > 1:
            ov["schedule.return_growth"] = math.sqrt(s.return_growth)
            ov["schedule.dt_return_first_s"] = (s.dt_return_first_s or 10 * s.dt_dwell_s) / 2
        return ov, "fixed steps halved"
    if v == "solver":           # both stopping rules: relative and the absolute floor
        ov["solver.tolerance"] = sc.solver.tolerance / 10
        ov["solver.residual_floor_N"] = sc.solver.residual_floor_N / 10
        return ov, (f"solver tolerance {sc.solver.tolerance:g} -> {sc.solver.tolerance / 10:g}"
                    f", floor {sc.solver.residual_floor_N:g} -> "
                    f"{sc.solver.residual_floor_N / 10:g} N")
    if v == "lattice":
        nxt = FINER.get(sc.lattice.preset)
        if nxt is None:
            return None
        ov["lattice.preset"] = nxt
        return ov, f"lattice {sc.lattice.preset} -> {nxt}"
    raise DiagnoseError(f"error floor variant {v!r}; allowed: steps, solver, lattice")


def error_floor(fp: Fingerprints, which=("steps", "solver", "lattice"), quiet=True) -> Floor:
    """Re-run the fitted base with halved steps, a 10x tighter tolerance, the next finer
    lattice.

    Parameters
    ----------
    fp : Fingerprints
        The fitted base, its Jacobian and the measured times.
    which : tuple of str
        The checks: "steps", "solver", "lattice".
    quiet : bool
        No solver progress lines.

    Returns
    -------
    Floor
        Per check the max and RMS change of the model at the measured times and the RMS
        change after projecting out the free parameters. A check whose run fails is recorded
        (`failed`: a FailedSolve) and left out of the floor, which the others give.
    """
    from ..scene_overrides import apply_overrides
    ms = fp.measurements
    sig = stack([measurement_sigma(m)[0] for m in ms])
    J = np.vstack(fp.jac) if fp.jac else np.zeros((sig.size, 0))
    Q = projector(J / sig[:, None])
    base = stack(fp.base)
    out = Floor(which=list(which))
    for v in which:
        got = _variant(fp.scene, v)
        if got is None:
            out.variants[v] = FloorVariant(f"no finer preset than {fp.scene.lattice.preset}")
            continue
        ov, label = got
        t0 = time.time()
        curves, failed = [], None
        for g in protocol_groups(apply_overrides(fp.scene, ov), ms):
            res = solve_once(g.scene, [{}, {}], quiet)[0]
            if res.status != "ok":
                failed = FailedSolve("floor", label, {}, res.status)
                break
            for m in g.measurements:
                curves.append((m, sample_model(res, m)))
        if failed is not None:
            out.variants[v] = FloorVariant(label, failed=failed)
            continue
        order = {id(m): i for i, m in enumerate(ms)}
        curves.sort(key=lambda x: order[id(x[0])])
        dm = stack([c for _, c in curves]) - base
        dp = perp(Q, dm / sig) * sig
        out.variants[v] = FloorVariant(label, float(np.max(np.abs(dm))),
                                       float(np.sqrt(np.mean(dm ** 2))),
                                       float(np.sqrt(np.mean(dp ** 2))), dm, dp,
                                       time.time() - t0)
    vals = [x.rms_after_refit_m for x in out.variants.values() if x.ran]
    out.floor_m = float(math.sqrt(sum(v * v for v in vals))) if vals else 0.0
    out.floor_raw_max_m = max((x.max_abs_m for x in out.variants.values() if x.ran),
                              default=0.0)
    return out


def floor_share(ana, floor: Floor) -> FloorShare:
    """How much of the residual the numerical floor explains.

    The residual of the linearised base refit against the floor's curves after the same
    refit (one per check), each scaled by a coefficient within +-FLOOR_FACTOR (a finer
    run's change is the leading part of the discretisation error; twice it bounds the rest).

    Parameters
    ----------
    ana : Analysis
        The analysis (`screening.analyse`): its linearised residual and noise.
    floor : Floor
        The floor (`error_floor`).

    Returns
    -------
    FloorShare
        The coefficients, the explained fraction and the RMS left.
    """
    from scipy.optimize import lsq_linear
    r = stack(ana.residual_lin)
    s = stack(ana.sigma)
    cols = [v.change_perp_m for v in floor.variants.values()
            if v.change_perp_m is not None and np.any(v.change_perp_m)]
    if not cols or not np.any(r):
        return FloorShare([], 0.0, float(np.sqrt(np.mean(r ** 2))))
    D = np.column_stack(cols)
    sol = lsq_linear(D / s[:, None], r / s, bounds=(-FLOOR_FACTOR, FLOOR_FACTOR))
    left = r - D @ sol.x
    return FloorShare(sol.x.tolist(),
                      float(1.0 - np.sum((left / s) ** 2) / np.sum((r / s) ** 2)),
                      float(np.sqrt(np.mean(left ** 2))))

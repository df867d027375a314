"""What a run returns: `RunResult`, one per ensemble member, and `RunHistory`, the series the
time loop collects on its way (one entry per accepted step, t = 0 first)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .scene_schema import Scene


@dataclass
class RunResult:
    """One member's run: the probes' series per step, its status and the solver's figures."""
    scene: Scene
    time_s: np.ndarray
    phase: list
    pressure_Pa: np.ndarray
    probe_uz_m: np.ndarray            # (n_steps+1, n_probes), z up: negative under the jet
    probe_szz_Pa: np.ndarray
    iterations: np.ndarray            # DR iterations per step (0 for t = 0)
    residual: np.ndarray
    status: str = "ok"
    wall_s: float = 0.0
    info: dict = field(default_factory=dict)

    observed_m: np.ndarray | None = None   # after measurement-side effects
    interrupted: bool = False              # a KeyboardInterrupt ended the run early

    @property
    def deflection_m(self) -> np.ndarray:
        """Top-centre deflection as the laser sees it, positive into the skin."""
        return -self.probe_uz_m[:, 0] if self.observed_m is None else self.observed_m

    def deflection_at(self, t, curve=None):
        """The deflection (or `curve`, one value per step) at times t: a monotone cubic within
        each phase (curves.resample_model); before the ramp the skin is at rest."""
        from .curves import resample_model
        t = np.atleast_1d(np.asarray(t, float))
        tt, u, ph = self.time_s, self.deflection_m if curve is None else curve, list(self.phase)
        if t.min() < tt[0]:
            tt, u, ph = np.r_[t.min(), tt], np.r_[0.0, u], ["rest"] + ph
        return resample_model(tt, u, t, ph)



class RunHistory:
    """The series of a run for all B members, appended to at every accepted step."""

    def __init__(self, uz0: np.ndarray, szz0: np.ndarray):
        B = uz0.shape[0]
        self.times, self.phases, self.pres = [0.0], ["ramp"], [np.zeros(B)]
        self.uzs, self.szzs = [uz0], [szz0]
        self.its, self.ress = [np.zeros(B, int)], [np.zeros(B)]

    def append(self, t, phase, p_Pa, uz, szz, iterations, residual):
        """One accepted step: time, phase, the members' p0 (B,), probes (B, P), DR figures (B,)."""
        self.times.append(t)
        self.phases.append(phase)
        self.pres.append(p_Pa)
        self.uzs.append(uz)
        self.szzs.append(szz)
        self.its.append(iterations)
        self.ress.append(residual)

    def result(self, b: int, scene: Scene, steps: int, status: str, wall_s: float,
               info: dict, interrupted: bool) -> RunResult:
        """Member b's RunResult, its DR iteration statistics added to a copy of info."""
        its = np.array(self.its)
        info = dict(info, steps=steps, total_dr_iterations=int(its[:, b].sum()),
                    mean_dr_iterations=float(its[1:, b].mean()) if steps else 0.0,
                    max_dr_iterations=int(its[:, b].max()))
        return RunResult(scene, np.array(self.times), list(self.phases),
                         np.array(self.pres)[:, b], np.array(self.uzs)[:, b],
                         np.array(self.szzs)[:, b], its[:, b], np.array(self.ress)[:, b],
                         status, wall_s, info, interrupted=interrupted)

"""The effect interface and registry (see the package docstring)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Param:
    unit: str           # also the suffix of the parameter's key, e.g. "E2_MPa"
    off: float          # the value at which the effect vanishes exactly
    lower: float        # bounds for fitting
    upper: float
    typical: float      # a realistic "switched on a little" size for fingerprints
    log: bool = True    # fit in log space (positive parameters)


class Effect:
    """Base class. Subclasses set `name`, `hook`, `params` and override the hooks they use."""
    name = "effect"
    hook = "stress"              # "stress" | "load" | "material" | "measurement"
    artefact = False             # True: an artefact of the measurement, not skin physics
    axisymmetric = False         # True: runs on the axisymmetric lattice (a user effect says
                                 # so only when its stress, load or output keeps the symmetry)
    params: dict[str, Param] = {}
    __doc__ = "An effect."

    def __init__(self, values: list[dict], sim):
        """values: for each ensemble member, its parameter values (off values if absent)."""
        self.B = len(values)
        self.v = {k: np.array([m.get(k, p.off) for m in values], dtype=float)
                  for k, p in self.params.items()}
        self.sim = sim

    # --- hooks (defaults: do nothing) --------------------------------------------------
    def term(self):
        """Kernel term object (hook "stress"), created before the kernels compile."""
        return None

    def set_step(self, dt):
        """Coefficients of a step of size dt (hook "stress")."""

    def reset(self):
        """Zero the effect's state before a run."""

    def material(self, arrays: dict):
        """Modify per-member per-layer arrays G_inf, K_inf, G1, K1, tau_d, tau_v (B, L)."""

    def load_fraction(self, t, frac, sched):
        """Per-member pressure fraction (B,) at time t from the base fraction frac (B,)."""
        return frac

    def load_factor(self, deflection_m):
        """Per-member factor (B,) on the pressure for the current central deflection."""
        return None

    def observe(self, t, u, sched, b):
        """Deflection (positive into the skin) as the laser would see it, member b."""
        return u

    def axisymmetric_problem(self) -> str | None:
        """Why this effect cannot run on the axisymmetric lattice (None: it can)."""
        if not self.axisymmetric:
            return "does not declare itself axisymmetric (class attribute axisymmetric = True)"
        return None

    def is_off(self, b) -> bool:
        return all(self.v[k][b] == p.off for k, p in self.params.items())


registry: dict[str, type] = {}


def register(cls):
    registry[cls.name] = cls
    return cls


def finite(x):
    return math.isfinite(x)

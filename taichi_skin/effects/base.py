"""The effect interface and registry (see the package docstring)."""
from __future__ import annotations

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


@dataclass
class MaterialArrays:
    """The Zener parameters of every member and cell, SI, each (B, C): what a "material"
    effect may change, in place or by assigning a new array (docs/physics.md section 5).
    The cells are the lattice's (cell c lies in layer cell_layer[c], its centre at depth
    cell_depth_m[c] below the top surface), so a property may vary with depth in a layer."""
    G_inf: np.ndarray
    K_inf: np.ndarray
    G1: np.ndarray
    K1: np.ndarray
    tau_d: np.ndarray
    tau_v: np.ndarray


@dataclass
class EffectContext:
    """What an effect may read of the simulation it is part of.

    n_members, n_cells: the ensemble size B and the lattice's cell count C;
    layer_names: the layers top to bottom; scenes: the members' scenes (tuple of B);
    cell_layer (C,): each cell's layer index; cell_depth_m (C,): its centre's depth below the
    top surface (m), for depth-dependent properties; material: the members' per-cell Zener
    parameters (after the material effects: what a stress term may scale with);
    real: the kernels' float type (a Taichi dtype) for the fields of a stress term."""
    n_members: int
    n_cells: int
    layer_names: tuple
    scenes: tuple
    cell_layer: np.ndarray
    cell_depth_m: np.ndarray
    material: MaterialArrays
    real: object = None


class Effect:
    """Base class. Subclasses set `name`, `hook`, `params` and override the hooks they use."""
    name = "effect"
    hook = "stress"              # "stress" | "load" | "material" | "measurement"
    artefact = False             # True: an artefact of the measurement, not skin physics
    base_choice = False          # True: the base model's own choice (its elastic law), not
                                 # an added effect: a win reads "the elastic law differs"
    axisymmetric = False         # True: runs on the axisymmetric lattice (a user effect says
                                 # so only when its stress, load or output keeps the symmetry)
    params: dict[str, Param] = {}
    __doc__ = "An effect."

    def __init__(self, values: list[dict], ctx: EffectContext | None):
        """values: for each ensemble member, its parameter values (off values if absent);
        ctx: what the effect may read of its simulation (None when only its values are
        checked, e.g. for the axisymmetric lattice)."""
        self.B = len(values)
        self.v = {k: np.array([m.get(k, p.off) for m in values], dtype=float)
                  for k, p in self.params.items()}
        self.ctx = ctx

    # --- hooks (defaults: do nothing) --------------------------------------------------
    def term(self):
        """Kernel term object (hook "stress"), created before the kernels compile: a Taichi
        data-oriented object with a @ti.func stress(b, e, g, lay, H, devH, lnJ, mode)
        returning the extra rotated-Kirchhoff stress of member b, cell e, Gauss point g
        (layer lay; H the Hencky strain, devH its deviator, lnJ = ln J_bar; mode 1 commits
        the term's state); fields sized from self.ctx (per cell: index e)."""
        return None

    def set_step(self, dt):
        """Coefficients of a step of size dt (hook "stress")."""

    def reset(self):
        """Zero the effect's state before a run."""

    def tangent_moduli(self, dt):
        """The effect's share of a step's small-strain tangent, for the preconditioner
        (hook "stress"): extra shear and bulk moduli (dG, dK), each (B, C) in Pa, added to
        the Zener ones where the preconditioner is assembled (docs/physics.md section 6); only
        the finite, stiffening (>= 0) part is used, so that the preconditioner stays SPD.
        None (the default): the term is left to the dynamic relaxation, which stays correct
        but needs more iterations when the term is stiff."""
        return None

    def material(self, m: MaterialArrays):
        """Modify the per-member, per-cell Zener parameters m.G_inf ... m.tau_v (B, C)
        (hook "material"; self.ctx.cell_layer and cell_depth_m say where each cell is)."""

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


def taichi():
    """The taichi module, initialised (the simulation's arch and precision): for a term()."""
    from ..solver.runtime import init
    return init()[0]


def register(cls):
    registry[cls.name] = cls
    return cls

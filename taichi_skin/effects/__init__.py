"""Physical effects the base Zener model lacks (docs/physics.md section 8), as plug-ins.

Each effect is one module: a name, a paragraph of physics with its source, parameters with
units, bounds and the value that switches it off (so the base model is nested in the extended
one), and one hook into the simulation. An effect reads its simulation through `self.ctx`, an
`EffectContext` (members, cells, layers, the members' scenes, per-cell Zener parameters):
- "stress": an extra rotated-Kirchhoff stress term compiled into the force kernel
  (a Taichi object with a @ti.func `stress(...)`, its own state fields, `set_step(dt)`);
- "load": a change to the jet load (its time history, or its dependence on the deflection);
- "material": a change to the per-member, per-cell Zener parameters before the run
  (`MaterialArrays`: a property may vary with depth, `ctx.cell_depth_m`);
- "measurement": a transform of the predicted deflection before it meets the data.
A user effect is one Python file with a class deriving from `Effect`, named in a scene as
`[[effects]] kind = "my_effects.py:Crosslinks"` (path relative to the scene file, under its
folder unless --allow-any-path). The file is Python code and runs with your rights when the
scene loads: use only files you trust.
On the axisymmetric lattice an effect runs only if its class sets `axisymmetric = True` (its
stress keeps the (r, theta, z) frame's symmetry: components [0, 0] = rr, [1, 1] = theta theta,
no rt or theta z shear); `axisymmetric_problem()` may refuse particular values.
"""
from .base import Effect, EffectContext, MaterialArrays, Param, registry  # noqa: F401
from .catalogue import axisymmetric_problems, build_effects, effect_class  # noqa: F401

"""The base model's own choice of elastic law, as nested candidates (docs/physics.md section 8).

The base model's elastic branch is the isochoric Hencky law, rotated Kirchhoff stress
T = 2 G dev H. Measured skin, and other codes, use other strain energies with the same
initial shear modulus G; each effect here moves the elastic branch towards one of them by a
factor (off at 0, the Hencky law exactly). In the rotated frame the isochoric left
Cauchy-Green tensor is b = exp(2 dev H) (R^T b_bar R = J^-2/3 U^2), and an isotropic energy
W(I1, I2) of b gives T = 2 dev[(W_1 + I1 W_2) b - W_2 b^2] (Holzapfel 2000, section 6.2):
- neo_hookean:   W = G/2 (I1 - 3)                 T_NH = G dev b
- mooney_rivlin: W = G/2 (I2 - 3)                 T_MR = G dev(I1 b - b^2)
- demiray:       W = G/(2a) (exp(a (I1 - 3)) - 1)   T_D = G exp(a (I1 - 3)) dev b
The first two replace the law by a fraction (T = 2 G dev H + m (T_law - 2 G dev H)); the third
is the exponential stiffening term of Demiray (1972) on top of the neo-Hookean form, used for
soft tissue, T = 2 G dev H + G (exp(a (I1 - 3)) - 1) dev b. All agree with 2 G dev H to first
order in H: they differ at finite strain only, where the jet's large deflections put the SC
and VE. Only the elastic branch (G_inf) changes; the Maxwell branch stays the base model's.
"""
from __future__ import annotations

import numpy as np

from .base import Effect, Param, register, taichi


def _law_term(effect, kind: str, coefficient: np.ndarray):
    """Kernel term for one law: the extra stress of `kind` scaled by `coefficient` (B,)."""
    ti = taichi()
    ctx = effect.ctx
    B, C, real = ctx.n_members, ctx.n_cells, ctx.real
    G = ctx.material.G_inf.copy()               # (B, C): the elastic branch's G per cell
    law = {"neo_hookean": 0, "mooney_rivlin": 1, "demiray": 2}[kind]

    @ti.func
    def exp_sym(X):
        """exp(X) of a symmetric 3x3: scaling by 2^-5, Taylor to 10th order, 5 squarings
        (machine precision for |X| < 1, about 1e-13 relative at |X| = 8)."""
        Y = X / 32.0
        I = ti.Matrix.identity(real, 3)
        E = I
        for k in ti.static(range(10, 0, -1)):
            E = I + (Y @ E) / k
        for _ in ti.static(range(5)):
            E = E @ E
        return E

    @ti.data_oriented
    class Term:
        def __init__(self):
            self.G = ti.field(real, (B, C))
            self.c = ti.field(real, B)
            self.G.from_numpy(G)
            self.c.from_numpy(np.asarray(coefficient, dtype=float))

        @ti.func
        def stress(self, b, e, g, lay, H, devH, lnJ, mode):
            T = ti.Matrix.zero(real, 3, 3)
            if self.c[b] != 0.0:
                I = ti.Matrix.identity(real, 3)
                Bb = exp_sym(2.0 * devH)                  # isochoric b, rotated frame
                I1 = Bb.trace()
                Gc = self.G[b, e]
                if ti.static(law == 0):
                    T = self.c[b] * Gc * (Bb - (I1 / 3.0) * I - 2.0 * devH)
                elif ti.static(law == 1):
                    S = I1 * Bb - Bb @ Bb
                    T = self.c[b] * Gc * (S - (S.trace() / 3.0) * I - 2.0 * devH)
                else:
                    T = Gc * (ti.exp(self.c[b] * (I1 - 3.0)) - 1.0) * (Bb - (I1 / 3.0) * I)
            return T

    return Term()


@register
class NeoHookeanLaw(Effect):
    """The elastic branch moved from the Hencky law towards the neo-Hookean one by m:
    T = 2 G dev H + m (G dev exp(2 dev H) - 2 G dev H); m = 1 is neo-Hookean, W = G/2 (I1 - 3)
    (the law of felupe's and most FE codes' soft-tissue models). Off: m = 0 (Hencky)."""
    name = "neo_hookean"
    hook = "stress"
    axisymmetric = True
    base_choice = True
    params = {"m": Param("-", 0.0, -1.0, 2.0, 1.0, log=False)}

    def term(self):
        return _law_term(self, self.name, self.v["m"])


@register
class MooneyRivlinLaw(Effect):
    """The elastic branch moved towards the second Mooney-Rivlin term, W = G/2 (I2 - 3), by f:
    T = 2 G dev H + f (G dev(I1 b - b^2) - 2 G dev H), b = exp(2 dev H); with neo_hookean's m
    the two-term Mooney-Rivlin family. Off: f = 0 (Hencky)."""
    name = "mooney_rivlin"
    hook = "stress"
    axisymmetric = True
    base_choice = True
    params = {"f": Param("-", 0.0, -1.0, 2.0, 1.0, log=False)}

    def term(self):
        return _law_term(self, self.name, self.v["f"])


@register
class DemirayLaw(Effect):
    """Exponential (Demiray 1972) stiffening of the elastic branch in the first invariant,
    T = 2 G dev H + G (exp(a (I1 - 3)) - 1) dev b, b = exp(2 dev H), I1 = tr b: the collagen
    network's stiffening written in I1 (strain_stiffening writes it in |dev H|^2). Off: a = 0."""
    name = "demiray"
    hook = "stress"
    axisymmetric = True
    base_choice = True
    params = {"a": Param("-", 0.0, 1e-3, 50.0, 5.0)}

    def term(self):
        return _law_term(self, self.name, self.v["a"])

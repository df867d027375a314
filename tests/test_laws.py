"""The elastic-law candidates (effects/laws.py) against closed forms.

- patch test: on the distorted cube, a homogeneous deformation gives in every cell the
  closed-form Cauchy stress of the neo-Hookean (m = 1), second Mooney-Rivlin (f = 1) and
  Demiray laws, written with numpy from the left Cauchy-Green tensor, independently of the
  kernels' rotated frame; no force on the interior nodes;
- nesting: each law at its off value leaves the kernels' stress and forces those of the
  Hencky law to round-off (1e-13); switched on, each changes the creep curve, on the quarter and on the
  axisymmetric lattice.
"""
from __future__ import annotations

import numpy as np
import pytest

from conftest import CUBE_CELLS, hencky_cauchy

ROOT_SCENE = "scenes/young_in_vivo.toml"
G, K = 900.0, 8700.0
F_GENERAL = np.array([[1.21, 0.17, -0.08], [-0.11, 0.93, 0.26], [0.05, -0.19, 1.12]])
F_SHEAR = np.array([[1.0, 0.45, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([1.3, 0.9, 0.95])
A_DEMIRAY = 2.0


def _bbar(F):
    J = np.linalg.det(F)
    return J ** (-2.0 / 3.0) * F @ F.T, J


def _dev(A):
    return A - np.trace(A) / 3.0 * np.eye(3)


def neo_hookean_cauchy(F):
    b, J = _bbar(F)
    return (G * _dev(b) + K * np.log(J) * np.eye(3)) / J


def mooney_rivlin_cauchy(F):
    b, J = _bbar(F)
    return (G * _dev(np.trace(b) * b - b @ b) + K * np.log(J) * np.eye(3)) / J


def demiray_cauchy(F):
    b, J = _bbar(F)
    extra = G * (np.exp(A_DEMIRAY * (np.trace(b) - 3.0)) - 1.0) * _dev(b) / J
    return hencky_cauchy(F, G, K) + extra


def _voigt(S):
    return np.array([S[0, 0], S[1, 1], S[2, 2], S[1, 2], S[0, 2], S[0, 1]])


def _law_kernels(lattice, kind, value):
    """Kernels of the cube (2 members) with the law's term, elastic branch G, K only."""
    from taichi_skin.effects import EffectContext, MaterialArrays, effect_class
    from taichi_skin.solver.kernels import build_kernels
    from taichi_skin.solver.runtime import init
    ti, real = init("cpu", "f64")
    C = lattice.n_cells
    full = lambda v: np.full((2, C), v)                       # noqa: E731
    mat = MaterialArrays(full(G), full(K), full(0.0), full(0.0), full(1.0), full(1.0))
    ctx = EffectContext(2, C, tuple(lattice.layer_names), (None, None),
                        np.zeros(C, int), np.zeros(C), mat, real)
    cls = effect_class(kind)
    (name,) = cls.params
    eff = cls([{name: value}, {name: value}], ctx)
    k = build_kernels(lattice, 2, len(lattice.layer_names), "cpu", "f64", terms=[eff.term()])
    L = len(lattice.layer_names)
    for p, v in (("G_inf", G), ("K_inf", K), ("a_d", 1.0), ("b_d", 0.0), ("a_v", 1.0),
                 ("b_v", 0.0)):
        k.set_layer_params(p, np.full((2, L), v))
    return k


@pytest.mark.parametrize("kind, value, closed_form", [
    ("neo_hookean", 1.0, neo_hookean_cauchy),
    ("mooney_rivlin", 1.0, mooney_rivlin_cauchy),
    ("demiray", A_DEMIRAY, demiray_cauchy)])
def test_patch_test_of_each_law(taichi_runtime, cube_lattice, kind, value, closed_form):
    k = _law_kernels(cube_lattice, kind, value)
    X = cube_lattice.points
    Fs = (F_GENERAL, F_SHEAR)
    k.reset_state()
    k.u.from_numpy(np.stack([X @ (F - np.eye(3)).T for F in Fs]))
    k.cauchy()
    sig = k.sig.to_numpy()
    k.internal_force()
    f = k.f.to_numpy()
    I, J, L = np.meshgrid(*(np.arange(CUBE_CELLS + 1),) * 3, indexing="ij")
    inner = ((I > 0) & (I < CUBE_CELLS) & (J > 0) & (J < CUBE_CELLS)
             & (L > 0) & (L < CUBE_CELLS)).ravel()
    for b, F in enumerate(Fs):
        ref = _voigt(closed_form(F))
        hencky = _voigt(hencky_cauchy(F, G, K))
        assert np.abs(ref - hencky).max() > 1e-3 * np.abs(ref).max()   # a different law
        assert np.abs(sig[b] - ref[None]).max() <= 1e-10 * np.abs(ref).max()
        assert np.abs(f[b][inner]).max() <= 1e-10 * np.abs(f[b]).max()


@pytest.mark.parametrize("kind", ["neo_hookean", "mooney_rivlin", "demiray"])
def test_off_value_is_the_hencky_law_exactly(taichi_runtime, cube_lattice, cube_kernels, kind):
    """At its off value the law's term adds nothing: stress and forces those of the kernels
    without it to round-off (the nesting the diagnosis relies on; the two kernels are compiled
    apart, so their floating-point operations may be ordered differently)."""
    from taichi_skin.effects import effect_class
    (name, p), = effect_class(kind).params.items()
    k = _law_kernels(cube_lattice, kind, p.off)
    u = np.stack([cube_lattice.points @ (F - np.eye(3)).T for F in (F_GENERAL, F_SHEAR)])
    out = []
    for kern in (k, cube_kernels):
        L = len(cube_lattice.layer_names)
        for q, v in (("G_inf", G), ("K_inf", K), ("a_d", 1.0), ("b_d", 0.0), ("a_v", 1.0),
                     ("b_v", 0.0)):
            kern.set_layer_params(q, np.full((2, L), v))
        kern.reset_state()
        kern.u.from_numpy(u)
        kern.cauchy()
        kern.internal_force()
        out.append((kern.sig.to_numpy(), kern.f.to_numpy()))
    for a, b in zip(out[0], out[1]):            # two compiled kernels: round-off apart only
        assert np.abs(a - b).max() <= 1e-13 * np.abs(b).max()


SHORT = {"schedule.ramp_s": 2.0, "schedule.dwell_s": 1.0, "schedule.return_s": 3.0,
         "schedule.adaptive": False, "schedule.dt_ramp_s": 0.2, "schedule.dt_dwell_s": 0.25,
         "schedule.return_growth": 1.35, "schedule.dt_return_first_s": 0.01}
ON = {"neo_hookean": {"m": 1.0}, "mooney_rivlin": {"f": 1.0}, "demiray": {"a": 5.0}}


@pytest.mark.parametrize("preset", ["tiny", "axi_tiny"])
def test_each_law_changes_the_creep_curve(preset):
    """Switched on, each law runs on the quarter and on the ring lattice and changes the
    deflection history (by more than 0.1 % of its peak: the strains under the jet are large)."""
    import taichi_skin
    from taichi_skin.simulate import Simulation
    scene = taichi_skin.load_scene(ROOT_SCENE, {**SHORT, "lattice.preset": preset})
    res = Simulation(scene, [{}] + [{"effects": [{"kind": k, **v}]} for k, v in ON.items()],
                     quiet=True).run()
    assert all(r.status == "ok" for r in res), [r.status for r in res]
    base = res[0].deflection_m
    for kind, r in zip(ON, res[1:]):
        assert np.abs(r.deflection_m - base).max() >= 1e-3 * np.abs(base).max(), kind

"""Shared fixtures of the solver tests: one Taichi runtime per session (CPU, f64), a small
randomly distorted lattice with its kernel objects, and the young scene on the "tiny" lattice.

Taichi can be initialised once per process and every kernel object of a new lattice (or a new
ensemble size) is compiled again, so the kernel objects here are session-scoped and reused:
each test sets every parameter it relies on and resets the history itself.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
YOUNG = ROOT / "scenes" / "young_in_vivo.toml"

# the short fixed-step schedule of the ensemble and preconditioner tests (8 steps)
SHORT_SCHEDULE = {"schedule.ramp_s": 1.0, "schedule.dwell_s": 0.5, "schedule.return_s": 1.0,
                  "schedule.adaptive": False, "schedule.dt_ramp_s": 0.25,
                  "schedule.dt_dwell_s": 0.25, "schedule.dt_return_s": 0.5}

CUBE_M = 1e-3          # side of the distorted test lattice
CUBE_CELLS = 3         # 3 x 3 x 3 cells: 8 interior nodes


def hencky_cauchy(F, G, K):
    """Closed form of the corotated Hencky law: H = 1/2 ln C, T = 2G dev H + K ln J I,
    sigma = F U^-1 T U^-1 F^T / J (numpy eigh of C = F^T F)."""
    w, V = np.linalg.eigh(F.T @ F)
    H = V @ np.diag(0.5 * np.log(w)) @ V.T
    U_inv = V @ np.diag(w ** -0.5) @ V.T
    lnJ = np.trace(H)
    T = 2.0 * G * (H - lnJ / 3.0 * np.eye(3)) + K * lnJ * np.eye(3)
    return F @ U_inv @ T @ U_inv @ F.T / np.linalg.det(F)


def distorted_cube(n=CUBE_CELLS, side=CUBE_M, amplitude=0.2, seed=1):
    """n^3 cells on [0, side]^3, two layers (cell row k = n-1, the top row, is layer 0), every
    node moved at random by up to `amplitude` of a cell, except along the normal of any
    boundary plane it lies on: the faces stay planar (symmetry planes and the top stay flat),
    the cells become general trilinear hexahedra."""
    from taichi_skin.lattice import Lattice
    x = np.linspace(0.0, side, n + 1)
    cell_layer = np.array([1] * (n - 1) + [0], dtype=np.int64)
    regular = Lattice(x, x.copy(), x.copy(), cell_layer, ["A", "B"])
    P = regular.points.copy()
    d = np.random.default_rng(seed).uniform(-1.0, 1.0, P.shape) * amplitude * side / n
    on_face = np.isclose(P, 0.0, atol=1e-15) | np.isclose(P, side, rtol=0, atol=1e-15)
    d[on_face] = 0.0
    return Lattice(x, x.copy(), x.copy(), cell_layer, ["A", "B"], points_override=P + d)


@pytest.fixture(scope="session")
def taichi_runtime():
    """Taichi initialised once for the whole session: CPU, f64 (idempotent)."""
    from taichi_skin.solver import runtime
    ti, real = runtime.init("cpu", "f64")
    assert runtime.info()["precision"] == "f64"
    return ti


@pytest.fixture(scope="session")
def cube_lattice():
    return distorted_cube()


@pytest.fixture(scope="session")
def cube_kernels(taichi_runtime, cube_lattice):
    """Large-strain kernels of the distorted cube, B = 2 ensemble members, 2 layers."""
    from taichi_skin.solver.kernels import build_kernels
    return build_kernels(cube_lattice, 2, 2, "cpu", "f64", small_strain=False)


@pytest.fixture(scope="session")
def cube_kernels_small(taichi_runtime, cube_lattice):
    """Small-strain kernels of the same cube (B = 2): the linear verification problems."""
    from taichi_skin.solver.kernels import build_kernels
    return build_kernels(cube_lattice, 2, 2, "cpu", "f64", small_strain=True)


@pytest.fixture(scope="session")
def young_tiny():
    """The young in vivo scene on the tiny lattice (4 x 4 x 9 cells)."""
    import taichi_skin
    return taichi_skin.load_scene(YOUNG, {"lattice.preset": "tiny"})

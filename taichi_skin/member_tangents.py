"""The ensemble's tangents and the preconditioners built on them (docs/physics.md section 6):
which members share one preconditioner, their spectral bounds (Lanczos), and which members
share an l_max estimate. `simulate.Simulation` calls these when a step's tangent moved."""
from __future__ import annotations

import math

import numpy as np

from .solver import precondition, stiffness

GROUP_RATIO = 1.5        # members with moduli within this factor share one preconditioner
ALIKE = 0.05             # members within 5 % of their group's first member's moduli are alike


def assembled_tangent(lattice, Ge, Ke, cache: dict, fixed, u=None, sig=None):
    """One member's assembled tangent with the Dirichlet rows fixed.

    Parameters
    ----------
    lattice : Lattice or RingLattice
        The lattice.
    Ge, Ke : ndarray (C,)
        The step's effective shear and bulk moduli per cell (Pa).
    cache : dict
        stiffness's reusable element data (filled on first use).
    fixed : ndarray (n_nodes, 3) of bool
        The fixed dofs.
    u, sig : ndarray, optional
        The member's displacement and Cauchy stress: with both, the tangent at that state
        (initial stress included); else the reference tangent.

    Returns
    -------
    scipy.sparse matrix
        The tangent, fixed rows and columns replaced by the identity.
    """
    if u is None or sig is None:
        K, _ = stiffness.assemble(lattice, Ge, Ke, cache)
    else:
        S = stiffness.second_piola(lattice, u, sig, cache)
        K, _ = stiffness.assemble(lattice, Ge, Ke, cache, u, S)
    return stiffness.apply_dirichlet(K, fixed)


def group_members(Ge: np.ndarray, Ke: np.ndarray) -> tuple[list[int], np.ndarray]:
    """Members whose effective moduli lie within a factor GROUP_RATIO of a group's first
    member share its preconditioner (kappa grows at most by that factor).

    Parameters
    ----------
    Ge, Ke : ndarray (B, C)
        The members' effective moduli per cell.

    Returns
    -------
    reps : list of int
        Each group's first member.
    group_of : ndarray (B,) of int
        Each member's group.
    """
    B = Ge.shape[0]
    reps, group_of = [], np.zeros(B, int)
    for b in range(B):
        g = next((i for i, r in enumerate(reps)
                  if max(np.max(np.abs(np.log(Ge[b] / Ge[r]))),
                         np.max(np.abs(np.log(Ke[b] / Ke[r])))) < math.log(GROUP_RATIO)), None)
        if g is None:
            reps.append(b)
            g = len(reps) - 1
        group_of[b] = g
    return reps, group_of


def alike(Ge: np.ndarray, Ke: np.ndarray, b: int, r: int) -> bool:
    """Whether member b's moduli are within ALIKE of member r's in every cell.

    Parameters
    ----------
    Ge, Ke : ndarray (B, C)
        The members' effective moduli.
    b, r : int
        The two members.

    Returns
    -------
    bool
    """
    return bool(np.max(np.abs(Ge[b] / Ge[r] - 1)) <= ALIKE
                and np.max(np.abs(Ke[b] / Ke[r] - 1)) <= ALIKE)


def member_bounds(tangent, build, rhs, Ge, Ke, reps, group_of, prev):
    """Each group's preconditioner and every member's spectral bounds (l_min, l_max).

    Lanczos Ritz values approach l_min from above. A rebuild of a group whose members share
    the first member's moduli keeps the bounds of the last build (a low l_min only slows the
    momentum; l_max, the stability bound, the caller measures anew on the true tangent).
    Other members run a shorter Lanczos and keep the lower l_min. Both are refined from the
    iterates as the relaxation goes.

    Parameters
    ----------
    tangent : callable
        b -> member b's assembled tangent.
    build : callable
        tangent -> its preconditioner.
    rhs : callable
        b -> the (n_dofs, 1) start vector of member b's Lanczos.
    Ge, Ke : ndarray (B, C)
        The members' effective moduli.
    reps, group_of : list of int, ndarray (B,)
        The groups (group_members).
    prev : tuple or None
        (lo, hi, group_of) of the last build, or None.

    Returns
    -------
    lo, hi : ndarray (B,)
        The bounds.
    precs : list
        One preconditioner per group.
    """
    B = len(group_of)
    lo, hi, precs = np.zeros(B), np.zeros(B), []
    for g, r in enumerate(reps):
        A0 = tangent(r)
        Mg = build(A0)
        precs.append(Mg)
        mem = np.flatnonzero(group_of == g)
        same = [b == r or alike(Ge, Ke, b, r) for b in mem]
        if prev is not None and all(same) and np.array_equal(prev[2][mem], group_of[mem]):
            lo[mem], hi[mem] = prev[0][mem], prev[1][mem]
            continue
        lz = 24 if prev is None else 12
        l0, h0 = precondition.lanczos_extremes(A0, Mg, rhs(r), iters=lz)
        for b, s in zip(mem, same):   # members with other moduli: own estimate
            lo[b], hi[b] = (l0[0], h0[0]) if s else \
                (x[0] for x in precondition.lanczos_extremes(tangent(b), Mg, rhs(r), iters=lz))
            if prev is not None:
                lo[b] = min(lo[b], prev[0][b])
    return lo, hi, precs


def lmax_twins(Ge, Ke, reps, group_of, effects) -> np.ndarray:
    """For each member, the member whose l_max estimate it shares: its group's first when
    their moduli are alike and their effects equal (an anchored ensemble: one estimate
    instead of B), else itself.

    Parameters
    ----------
    Ge, Ke : ndarray (B, C)
        The members' effective moduli.
    reps, group_of : list of int, ndarray (B,)
        The groups (group_members).
    effects : list
        Each member's effect specs (Scene.effects).

    Returns
    -------
    ndarray (B,) of int
    """
    twin = np.arange(len(group_of))
    for b in range(len(group_of)):
        r = reps[group_of[b]]
        if alike(Ge, Ke, b, r) and effects[b] == effects[r]:
            twin[b] = r
    return twin

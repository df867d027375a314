"""The solver's automatic choices ("auto" in [solver]): which DR loop, which multigrid
backend, how many V-cycle sweeps, how often the device loop checks convergence (the timings
behind them: docs/solver.md)."""
from __future__ import annotations

DEVICE_LOOP_DOFS = 40_000      # CPU: the device loop above this many dofs
FEW_SWEEPS_DOFS = 40_000       # one member above this many dofs: 2 V-cycle sweeps


def dr_backend(solver, arch: str, n_dofs: int, device_loop_dofs: int = DEVICE_LOOP_DOFS) -> str:
    """solver.dr_backend; auto: the device-resident loop on a GPU; on the CPU the numpy loop
    up to device_loop_dofs, the device loop above.

    Parameters
    ----------
    solver : Solver
        The scene's solver settings.
    arch : str
        The Taichi arch in use ("cpu", "cuda", ...).
    n_dofs : int
        The lattice's dofs.
    device_loop_dofs : int
        Where the CPU switches to the device loop.

    Returns
    -------
    str
        "host" or "device".
    """
    b = solver.dr_backend
    if b == "auto":
        b = "host" if arch == "cpu" and n_dofs <= device_loop_dofs else "device"
    return b


def mg_backend(solver, arch: str, dr: str) -> str:
    """solver.multigrid_backend; auto: the Taichi V-cycle with the device loop, the host
    (scipy) cycle with the host loop, each the faster beside its loop.

    Parameters
    ----------
    solver : Solver
        The scene's solver settings.
    arch : str
        The Taichi arch in use.
    dr : str
        The DR loop (dr_backend).

    Returns
    -------
    str
        "host" or "taichi".
    """
    b = solver.multigrid_backend
    if b == "auto":
        b = "host" if arch == "cpu" and dr == "host" else "taichi"
    return b


def mg_sweeps(solver, members: int, n_dofs: int, few_sweeps_dofs: int = FEW_SWEEPS_DOFS) -> int:
    """solver.multigrid_sweeps; auto (0): 2 for one member above few_sweeps_dofs (there the
    cycle outweighs one member's force kernel, so more, cheaper iterations pay), else 4.

    Parameters
    ----------
    solver : Solver
        The scene's solver settings.
    members : int
        The ensemble's members.
    n_dofs : int
        The lattice's dofs.
    few_sweeps_dofs : int
        Above this, one member takes 2 sweeps.

    Returns
    -------
    int
    """
    n = solver.multigrid_sweeps
    if n > 0:
        return n
    return 2 if members == 1 and n_dofs > few_sweeps_dofs else 4


def check_every(solver) -> int:
    """Iterations between the device loop's convergence checks (solver.check_every; auto:
    every one on the CPU, where a check costs far less than an iteration, every 4th on a GPU,
    where a read synchronises the device; docs/physics.md section 6).

    Parameters
    ----------
    solver : Solver
        The scene's solver settings.

    Returns
    -------
    int
    """
    k = solver.check_every
    if k > 0:
        return k
    from .solver.runtime import info
    actual = info().get("actual", "")                 # e.g. Arch.x64, Arch.cuda
    gpu = any(g in actual for g in ("cuda", "vulkan", "metal", "opengl", "amdgpu", "dx"))
    return 4 if gpu else 1

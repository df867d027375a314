"""Taichi is initialised once per process; every later request must agree with the first."""
from __future__ import annotations

import contextlib
import io
import os

_STATE: dict = {}

ARCHS = ("cpu", "cuda", "vulkan", "auto")
PRECISIONS = ("f64", "f32")


def init(arch: str = "cpu", precision: str = "f64", threads: int | None = None):
    """Initialise Taichi (first call only). Returns (ti, real dtype).

    Parameters
    ----------
    arch : {"cpu", "cuda", "vulkan", "auto"}
        Taichi backend ("auto": any GPU).
    precision : {"f64", "f32"}
        Default float type of the fields.
    threads : int or None
        CPU threads; None: $TAICHI_SKIN_THREADS, else every core.

    Returns
    -------
    ti : module
        The taichi module.
    real : taichi dtype
        ti.f64 or ti.f32; the first call's when a later one asks for another.
    """
    import taichi as ti
    if arch not in ARCHS:
        raise ValueError(f"solver.arch: unknown arch {arch!r}; allowed: {', '.join(ARCHS)}")
    if precision not in PRECISIONS:
        raise ValueError(f"solver.precision: unknown {precision!r}; allowed: f64, f32")
    if _STATE:
        if (_STATE["arch"], _STATE["precision"]) != (arch, precision):
            # Taichi cannot be re-initialised without destroying every field: keep the first.
            import warnings
            warnings.warn(f"Taichi already initialised with arch={_STATE['arch']} "
                          f"precision={_STATE['precision']}; ignoring arch={arch} "
                          f"precision={precision}", stacklevel=2)
        return ti, _STATE["real"]
    real = ti.f64 if precision == "f64" else ti.f32
    ti_arch = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan, "auto": ti.gpu}[arch]
    kw = dict(arch=ti_arch, default_fp=real, log_level=ti.WARN,
              offline_cache=not os.environ.get("TAICHI_SKIN_NO_OFFLINE_CACHE"))
    if arch == "cpu":
        kw["cpu_max_num_threads"] = threads or int(os.environ.get("TAICHI_SKIN_THREADS", 0)) \
            or os.cpu_count() or 1
    from .. import log
    with contextlib.redirect_stdout(io.StringIO()) if log.quiet() else contextlib.nullcontext():
        ti.init(**kw)                # prints "[Taichi] Starting on arch=..." on stdout
    _STATE.update(arch=arch, precision=precision, real=real,
                  actual=str(ti.lang.impl.current_cfg().arch))
    return ti, real


def info() -> dict:
    return dict(_STATE)


def on_cpu() -> bool:
    """Taichi runs on the CPU (arch "cpu", or "auto" without a GPU)."""
    return _STATE.get("actual") in ("Arch.x64", "Arch.arm64")


def blas_one_thread():
    """Context for a solve on the CPU: numpy's BLAS on one thread. OpenBLAS's workers keep
    spinning after each call (the coarsest level's product, the relaxation's dot products)
    and take the cores from the Taichi kernel that follows: measured on 2 cores (coarse
    lattice, 8 members), the force kernel right after a V-cycle 30-41 ms, against 20-22 ms
    in a loop of its own and 20-22 ms after the V-cycle with one BLAS thread. The solver's
    BLAS calls are small (whole runs got faster). A no-op on a GPU or without threadpoolctl."""
    if not on_cpu():
        return contextlib.nullcontext()
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")

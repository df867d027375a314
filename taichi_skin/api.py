"""The Python doors: run one scene (with its outputs) or an ensemble of parameter sets."""
from __future__ import annotations

import platform
from pathlib import Path

import numpy as np

from .scene import load_scene
from .scene_schema import Scene
from .version import __version__


def _versions():
    import meshio
    import taichi
    return {"taichi_skin": __version__, "taichi": ".".join(map(str, taichi.__version__)),
            "numpy": np.__version__, "meshio": meshio.__version__,
            "python": platform.python_version()}


def _scene(scene, overrides=None):
    if isinstance(scene, Scene):
        from .scene_overrides import apply_overrides
        return apply_overrides(scene, overrides)
    return load_scene(scene, overrides)


def run(scene, overrides: dict | None = None, out: str | Path | None = None, arch=None,
        precision=None, quiet=False, render=True, write=True):
    """Run one scene; write outputs/<name>/ (time series, summary, fields, pictures).

    Parameters
    ----------
    scene : Scene, path, or the name of a shipped scene
    overrides : dict, optional
        Dotted scene keys and values, e.g. {"lattice.preset": "axi_tiny"}.
    out : path, optional
        Output folder (default outputs/<scene name>).
    arch, precision : str, optional
        "cpu" | "cuda" | "vulkan" | "auto"; "f64" | "f32" (default the scene's solver keys).
    quiet : bool
        No progress line.
    render, write : bool
        Draw the pictures; write the records at all (False: the result only).

    Returns
    -------
    RunResult
        Times, phases, the load, the probes' u_z and sigma_zz, DR statistics, status.

    The output folder is claimed (created, locked) before Taichi starts: outdir.OutputError
    or OutputLocked then, RecordWriteError when a write fails during the run."""
    from .outdir import claim_outdir, release_outdir
    scene = _scene(scene, overrides)
    if not write:
        from .simulate import Simulation
        return Simulation(scene, arch=arch, precision=precision, quiet=quiet).run()[0]
    outdir = Path(out) if out else Path(scene.outputs.directory) / scene.name
    lock = claim_outdir(outdir)
    try:
        res = _run_recorded(scene, outdir, arch, precision, quiet)
        if render and "png" in scene.outputs.formats:
            from .render import render_outputs
            render_outputs(outdir)
    except BaseException as exc:
        if (outdir / "timeseries.csv").exists() or (outdir / "summary.json").exists():
            exc.outdir = str(outdir)      # the CLI says where the record is
        raise
    finally:
        release_outdir(lock)
    res.info["outdir"] = str(outdir)
    return res


def _ended(exc: BaseException, rec) -> str:
    """The summary status of a run that raised (a Ctrl-C names the last recorded step)."""
    if isinstance(exc, KeyboardInterrupt):
        s = rec.summary()
        return ("interrupted before the first step" if s["n_steps"] <= 1 else
                f"interrupted at t = {s['end_of_return']['time_s']:.4g} s")
    return f"failed: {exc}" if str(exc) else f"failed: {type(exc).__name__}"


def _run_recorded(scene, outdir, arch, precision, quiet):
    """Simulation and Recorder into a claimed folder; the record is closed however it ends."""
    from .outdir import reserve_summary
    from .records import Recorder, RecordWriteError
    from .simulate import Simulation
    formats = tuple(scene.outputs.formats)
    sim = Simulation(scene, arch=arch, precision=precision, quiet=quiet)
    try:
        if "json" in formats:
            reserve_summary(outdir)
        rec = Recorder(outdir, scene, sim.lattice, formats=formats)
    except OSError as exc:
        raise RecordWriteError(f"{exc.filename or outdir}: writing the record failed "
                               f"({exc.strerror or exc}) before the first step") from exc
    try:
        res = sim.run(recorders=[rec])[0]
    except OSError as exc:            # a full disk, an I/O error: say what and keep the rest
        rec.close({"versions": _versions(), **sim.info}, status=f"failed: {exc}")
        raise RecordWriteError(_write_failure(exc, rec)) from exc
    except BaseException as exc:      # keep everything written so far, say why it stopped
        rec.close({"versions": _versions(), **sim.info}, status=_ended(exc, rec))
        raise
    extra = {"wall_time_s": res.wall_s, "versions": _versions(), **res.info}
    rec.close(extra, status=res.status)
    if rec.write_error:
        raise RecordWriteError(f"{rec.write_error}; the run ended {res.status}")
    return res


def _write_failure(exc: OSError, rec) -> str:
    """One line: which write failed and why, and whether summary.json says so."""
    what = f"{exc.filename}: " if exc.filename else f"{rec.outdir}: "
    summ = rec.write_error or f"{rec.outdir / 'summary.json'} says so"
    return (f"{what}writing the record failed ({exc.strerror or exc}); rows up to the last "
            f"step are kept; {summ}")


def run_ensemble(scene, members: list[dict], arch=None, precision=None, quiet=True):
    """Advance B parameter sets of one lattice together (one ensemble, nothing written).

    Parameters
    ----------
    scene : Scene or path
    members : list of dict
        One dict of dotted scene-key overrides per member; all must share the lattice and
        the schedule.
    arch, precision : str, optional
    quiet : bool

    Returns
    -------
    list of RunResult, one per member.
    """
    from .simulate import Simulation
    scene = _scene(scene)
    return Simulation(scene, members, arch=arch, precision=precision, quiet=quiet).run()

"""The Python doors: run one scene (with its outputs) or an ensemble of parameter sets."""
from __future__ import annotations

import platform
from pathlib import Path

import numpy as np

from .scene import Scene, load_scene


def _versions():
    import meshio
    import taichi
    return {"taichi_skin": "0.1.0", "taichi": ".".join(map(str, taichi.__version__)),
            "numpy": np.__version__, "meshio": meshio.__version__,
            "python": platform.python_version()}


def _scene(scene, overrides=None):
    if isinstance(scene, Scene):
        from .simulate import apply_overrides
        return apply_overrides(scene, overrides)
    return load_scene(scene, overrides)


def run(scene, overrides: dict | None = None, out: str | Path | None = None, arch=None,
        precision=None, quiet=False, render=True, write=True):
    """Run one scene; write outputs/<name>/ (time series, summary, fields, pictures)."""
    from .records import Recorder
    from .simulate import Simulation
    scene = _scene(scene, overrides)
    sim = Simulation(scene, arch=arch, precision=precision, quiet=quiet)
    if not write:
        return sim.run()[0]
    outdir = Path(out) if out else Path(scene.outputs.directory) / scene.name
    formats = tuple(scene.outputs.formats)
    rec = Recorder(outdir, scene, sim.lattice, formats=formats)
    try:
        res = sim.run(recorders=[rec])[0]
    except BaseException as exc:      # keep everything written so far, say why it stopped
        rec.close({"versions": _versions(), **sim.info}, status=f"failed: {exc}")
        raise
    extra = {"wall_time_s": res.wall_s, "versions": _versions(), **res.info}
    rec.close(extra, status=res.status)
    if render and "png" in formats:
        from .render import render_outputs
        render_outputs(outdir)
    res.info["outdir"] = str(outdir)
    return res


def run_ensemble(scene, members: list[dict], arch=None, precision=None, quiet=True):
    """Advance B parameter sets of one lattice together; returns B RunResults."""
    from .simulate import Simulation
    scene = _scene(scene)
    return Simulation(scene, members, arch=arch, precision=precision, quiet=quiet).run()

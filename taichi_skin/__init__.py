"""taichi-skin: contact-free (air-jet) creep tests on in vivo layered human skin.

Python API (the command line uses the same functions):
    scene = taichi_skin.load_scene("scenes/young_in_vivo.toml", {"lattice.preset": "coarse"})
    result = taichi_skin.run(scene)                      # writes outputs/<scene.name>/
    results = taichi_skin.run_ensemble(scene, [{"material.eta_d_MPa_s": 1e-3}, {}])
"""
from .scene import load_scene  # noqa: F401
from .scene_schema import Scene, SceneError  # noqa: F401
from .scene_toml import scene_to_toml  # noqa: F401
from .api import run, run_ensemble  # noqa: F401

from .version import __version__  # noqa: F401

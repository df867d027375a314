"""Scene script: the young subject's in vivo protocol (9.1 s ramp, 1 s dwell, 14 s return).

    python scenes/young_in_vivo.py [--lattice axi_converged]

Same Python API as the command line: load a scene, override keys, run, read the result.
"""
import argparse
from pathlib import Path

import taichi_skin

here = Path(__file__).parent
ap = argparse.ArgumentParser()
ap.add_argument("--lattice", default="axi_converged")
ap.add_argument("--quiet", action="store_true")
args = ap.parse_args()

scene = taichi_skin.load_scene(here / "young_in_vivo.toml", {"lattice.preset": args.lattice})
result = taichi_skin.run(scene, quiet=args.quiet)
d = result.deflection_m * 1e3
print(f"max deflection {d.max():.4f} mm; after the 14 s return {d[-1]:.4f} mm; "
      f"outputs in {result.info['outdir']}")

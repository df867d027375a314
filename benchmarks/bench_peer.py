"""Peer benchmark: taichi-skin against felupe's Newton solve, side by side in one run (not a test).

    python benchmarks/bench_peer.py [--lattice coarse] [--steps 5] [--subjects young elderly]
    python benchmarks/bench_peer.py --geometry axisymmetric [--axi-lattice axi_converged]
    python benchmarks/bench_peer.py --geometry both       # the quarter, then the ring lattice

Same lattice, boundary conditions, dead nodal load (7277 Pa) and material (the relaxed young /
elderly sets, large-strain elastic limit: our Hencky law as a felupe user material with our
mean-dilatation volumetric term), the load in equal increments. Prints per subject the wall
time per quasi-static step of both codes (ours: one member per run, dynamic relaxation to the
default tolerance; felupe: Newton to 1e-9 with its sparse LU), the ratio and the central
deflections. Needs the optional extra `.[peer]` (felupe); without it says so and exits 0.

Axisymmetric side by side (--geometry axisymmetric): a ring lattice preset (RingLattice), ours
with the banded direct preconditioner, felupe's FieldAxisymmetric on the same quads with the
same law, fixed dofs and load (studies/verification.py felupe_solve_ring; Newton to 1e-7, the
round-off floor of the ring lattice's residual is near 1e-8).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--lattice", default="coarse", choices=("tiny", "coarse", "standard"))
    ap.add_argument("--axi-lattice", default="axi_converged",
                    choices=("axi_tiny", "axi_coarse", "axi_converged", "axi_fine"))
    ap.add_argument("--geometry", default="quarter", choices=("quarter", "axisymmetric", "both"))
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--subjects", nargs="+", default=["young", "elderly"],
                    choices=("young", "elderly"))
    ap.add_argument("--json", default=None,
                    help="default outputs/benchmarks/peer.json (peer_axi.json, peer_both.json)")
    args = ap.parse_args()
    if args.json is None:
        tail = {"quarter": "", "axisymmetric": "_axi", "both": "_both"}[args.geometry]
        args.json = str(ROOT / "outputs" / "benchmarks" / f"peer{tail}.json")
    try:
        import felupe
    except ImportError:
        print("felupe is not installed (pip install -e '.[peer]'): peer benchmark skipped")
        return
    sys.path.insert(0, str(ROOT / "studies"))
    import verification as v                    # the study's felupe model of our lattice
    from taichi_skin.solver.runtime import init
    init("cpu", "f64")
    out = {}
    geos = ("quarter", "axisymmetric") if args.geometry == "both" else (args.geometry,)
    for geo in geos:
        lattice = args.lattice if geo == "quarter" else args.axi_lattice
        tol = 1e-9 if geo == "quarter" else v.F_FELUPE_TOL
        print(f"felupe {felupe.__version__}; lattice {lattice} ({geo}); {args.steps} load "
              f"increments; felupe Newton to {tol:g}", flush=True)
        res = out.setdefault(geo, {}) if args.geometry == "both" else out
        for s in args.subjects:
            mem = {s: v.subject_moduli(s, relaxed=True)}
            v.ours_static(lattice, mem, "large", v.P0, args.steps)   # compile, warm the cache
            sim, ours, tim = v.ours_static(lattice, mem, "large", v.P0, args.steps)
            peer = v.felupe_solve(sim.lattice, v.SUBJECTS[s]["E"], v.P0, "hencky",
                                  nsteps=args.steps, tol=tol)
            w_o, w_p = ours[s]["deflection_m"], peer["deflection_m"]
            ratio = peer["s_per_step"] / tim["s_per_step"]
            res[s] = dict(lattice=lattice, geometry=geo, description=sim.lattice.describe(),
                          ours_s_per_step=tim["s_per_step"],
                          ours_mean_dr_iterations=tim["mean_dr_iterations"],
                          felupe_s_per_step=peer["s_per_step"],
                          felupe_newton_iterations=peer["newton_iterations"],
                          speedup=ratio, ours_deflection_mm=w_o * 1e3, felupe_deflection_mm=w_p * 1e3,
                          deflection_rel_diff=abs(w_o - w_p) / abs(w_p))
            print(f"{geo} {s}: taichi-skin {tim['s_per_step']:.3f} s/step ({tim['mean_dr_iterations']:.1f} "
                  f"DR iterations), felupe {peer['s_per_step']:.3f} s/step ({peer['newton_iterations']} "
                  f"Newton iterations): {ratio:.2f}x; deflection {w_o * 1e3:.5f} vs {w_p * 1e3:.5f} mm "
                  f"({res[s]['deflection_rel_diff']:.1e} relative)", flush=True)
            del sim
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

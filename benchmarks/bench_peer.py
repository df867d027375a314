"""Peer benchmark: taichi-skin against felupe's Newton solve, side by side in one run (not a test).

    python benchmarks/bench_peer.py [--lattice coarse] [--steps 5] [--subjects young elderly]

Same lattice, boundary conditions, dead nodal load (7277 Pa) and material (the relaxed young /
elderly sets, large-strain elastic limit: our Hencky law as a felupe user material with our
mean-dilatation volumetric term), the load in equal increments. Prints per subject the wall
time per quasi-static step of both codes (ours: one member per run, dynamic relaxation to the
default tolerance; felupe: Newton to 1e-9 with its sparse LU), the ratio and the central
deflections. Needs the optional extra `.[peer]` (felupe); without it says so and exits 0.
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
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--subjects", nargs="+", default=["young", "elderly"],
                    choices=("young", "elderly"))
    ap.add_argument("--json", default=str(ROOT / "outputs" / "benchmarks" / "peer.json"))
    args = ap.parse_args()
    try:
        import felupe
    except ImportError:
        print("felupe is not installed (pip install -e '.[peer]'): peer benchmark skipped")
        return
    sys.path.insert(0, str(ROOT / "studies"))
    import verification as v                    # the study's felupe model of our lattice
    from taichi_skin.solver.runtime import init
    init("cpu", "f64")
    print(f"felupe {felupe.__version__}; lattice {args.lattice}; {args.steps} load increments")
    out = {}
    for s in args.subjects:
        mem = {s: v.subject_moduli(s, relaxed=True)}
        v.ours_static(args.lattice, mem, "large", v.P0, args.steps)   # compile, warm the cache
        sim, ours, tim = v.ours_static(args.lattice, mem, "large", v.P0, args.steps)
        peer = v.felupe_solve(sim.lattice, v.SUBJECTS[s]["E"], v.P0, "hencky", nsteps=args.steps)
        w_o, w_p = ours[s]["deflection_m"], peer["deflection_m"]
        ratio = peer["s_per_step"] / tim["s_per_step"]
        out[s] = dict(ours_s_per_step=tim["s_per_step"], ours_mean_dr_iterations=tim["mean_dr_iterations"],
                      felupe_s_per_step=peer["s_per_step"], felupe_newton_iterations=peer["newton_iterations"],
                      speedup=ratio, ours_deflection_mm=w_o * 1e3, felupe_deflection_mm=w_p * 1e3,
                      deflection_rel_diff=abs(w_o - w_p) / abs(w_p))
        print(f"{s}: taichi-skin {tim['s_per_step']:.3f} s/step ({tim['mean_dr_iterations']:.1f} DR "
              f"iterations), felupe {peer['s_per_step']:.3f} s/step ({peer['newton_iterations']} Newton "
              f"iterations): {ratio:.2f}x; deflection {w_o * 1e3:.5f} vs {w_p * 1e3:.5f} mm "
              f"({out[s]['deflection_rel_diff']:.1e} relative)", flush=True)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

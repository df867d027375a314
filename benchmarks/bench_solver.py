"""Solver benchmark: prints the figures of the core and fast-solver issues (not a test).

    python benchmarks/bench_solver.py [--lattices axi_converged standard] [--ensemble 8]
        [--compare-line] [--follower]

For each lattice: cells, dofs, kernel compile time (cold: offline cache off, in a fresh process;
cached), seconds per DR iteration, cell-updates per second of the force kernel (at a peak-like
deformed state; also at rest) and its share of this machine's memory bandwidth, the time of one
preconditioner application (measured with a copy in the same run), DR iterations per step
for ramp, dwell and return, and the wall time of the young in vivo protocol (9.1/1/14 s).
On the coarse and axi_converged lattices also an ensemble of identical members (every member
relaxed in full) and a fit's Jacobian ensemble of as many members (anchored: the perturbed
members start each step from the first member's correction, as fit.py runs them). With
--follower, each lattice also runs the protocol with a follower pressure and a pressure ramp
beside the dead load with the same ramp (the follower's share). When a ring lattice and the
standard quarter both ran, their protocol times are printed as a ratio (same process).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "scenes" / "young_in_vivo.toml"


def compile_time(lattice: str, cached: bool) -> float:
    """Kernel build + first force evaluation in a fresh process."""
    code = ("import time, taichi_skin as ts\n"
            "from taichi_skin.simulate import Simulation\n"
            f"s = ts.load_scene({str(SCENE)!r}, {{'lattice.preset': {lattice!r}}})\n"
            "t = time.time(); sim = Simulation(s, quiet=True); print(sim.info['compile_s'])\n")
    env = dict(os.environ)
    if not cached:
        env["TAICHI_SKIN_NO_OFFLINE_CACHE"] = "1"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    try:
        return float(out.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return float("nan")


def bandwidth_GBs() -> float:
    a = np.ones(50_000_000)
    b = np.zeros_like(a)
    np.copyto(b, a)                       # touch the pages first: time copies, not faults
    t = time.time()
    for _ in range(5):
        np.copyto(b, a)
    return 2 * a.nbytes * 5 / (time.time() - t) / 1e9


def peak_like(sim, w_m=1e-3):
    """A deformed state shaped like the peak of the protocol (axis deflection w_m decaying
    over the jet radius and with depth): the Jacobi eigen-solves then do real work."""
    P = sim.lattice.points
    r2 = P[:, 0] ** 2 + P[:, 1] ** 2
    a2 = float(sim.base.jet.a_m) ** 2 * 4.0
    z = P[:, 2] / P[:, 2].max()
    u = np.zeros((sim.B, len(P), 3))
    u[:, :, 2] = -w_m * np.exp(-r2 / a2) * z ** 2
    u[:, :, 0] = 0.2 * w_m * P[:, 0] / np.sqrt(a2) * np.exp(-r2 / a2) * z
    u[:, :, 1] = 0.2 * w_m * P[:, 1] / np.sqrt(a2) * np.exp(-r2 / a2) * z
    return u


def force_kernel(sim, reps=30, deformed=True):
    u = peak_like(sim) if deformed else np.zeros((sim.B, sim.lattice.n_nodes, 3))
    f = np.zeros_like(u)
    sim.k.internal_force_nd(u, f)
    t = time.time()
    for _ in range(reps):
        sim.k.internal_force_nd(u, f)
    dt = (time.time() - t) / reps
    C, N = sim.lattice.n_cells, sim.lattice.n_nodes
    # bytes touched per evaluation: u and f (read/write), X, connectivity, Maxwell history
    # (Q_dev and dev H at 8 points, 9 doubles each), layer id
    nbytes = sim.B * (2 * N * 24 + C * 8 * 2 * 72 + C * 16) + N * 24 + C * 36
    return dt, sim.B * C / dt, nbytes / dt / 1e9


# a fit's Jacobian ensemble: the fitted set and one member per free parameter at ln p + 1e-3
JACOBIAN_FREE = ("HY.E_inf_MPa", "DE.E_inf_MPa", "VE.E_inf_MPa", "HY.E1_MPa", "DE.E1_MPa",
                 "HY.eta_d_MPa_s", "DE.eta_d_MPa_s")


def jacobian_members(scene, n):
    """The members of a fit's forward-difference Jacobian of n - 1 parameters (fit.py)."""
    from taichi_skin import fit
    params = [fit.resolve_free(scene, name) for name in JACOBIAN_FREE[: n - 1]]
    return fit.member_sets(params, [q.value for q in params], fit.FD_STEP)


ENSEMBLE_LATTICES = ("coarse", "axi_converged")


def protocol(lattice, preconditioner="auto", members=1, max_steps=200000, jacobian=False,
             extra=None):
    import taichi_skin as ts
    from taichi_skin.simulate import Simulation
    s = ts.load_scene(SCENE, {"lattice.preset": lattice, "solver.preconditioner": preconditioner,
                              **(extra or {})})
    # identical members relaxed in full, or a fit's Jacobian anchored on the first member
    mem = (jacobian_members(s, members) if jacobian else
           None if members == 1 else [{} for _ in range(members)])
    sim = Simulation(s, mem, quiet=True, anchor=jacobian)
    t = time.time()
    res = sim.run(max_steps=max_steps)[0]
    wall = time.time() - t
    its = res.iterations[1:]
    ph = np.array(res.phase[1:])
    per = {p: (float(its[ph == p].mean()), int(its[ph == p].max()), int((ph == p).sum()))
           for p in ("ramp", "dwell", "return") if (ph == p).any()}
    return sim, res, wall, per


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--lattices", nargs="+", default=["axi_converged", "coarse", "standard"])
    ap.add_argument("--follower", action="store_true",
                    help="also a follower pressure beside a dead one (pressure ramp both)")
    ap.add_argument("--ensemble", type=int, default=8)
    ap.add_argument("--compare-line", action="store_true",
                    help="also the line (z-column) preconditioner, first 5 steps")
    ap.add_argument("--skip-compile", action="store_true")
    ap.add_argument("--json", default=str(ROOT / "outputs" / "benchmarks" / "solver.json"))
    args = ap.parse_args()
    from taichi_skin.solver.runtime import init
    init("cpu", "f64")
    bw = bandwidth_GBs()
    print(f"memory bandwidth (numpy copy): {bw:.1f} GB/s; cores: {os.cpu_count()}")
    report = {"bandwidth_GBs": bw, "lattices": {}}
    for lat in args.lattices:
        r = {}
        if not args.skip_compile:
            r["compile_cold_s"] = compile_time(lat, cached=False)
            r["compile_cached_s"] = compile_time(lat, cached=True)
        sim, res, wall, per = protocol(lat)
        dt, cups, gbs = force_kernel(sim)
        dt0, _, _ = force_kernel(sim, deformed=False)
        R = np.random.default_rng(0).standard_normal((sim.lattice.n_dofs, 1))
        sim.dr.M.apply(R)
        t = time.time()
        for _ in range(10):
            sim.dr.M.apply(R)
        vcycle_ms = (time.time() - t) / 10 * 1e3
        n_it = int(res.iterations.sum())
        r.update(cells=sim.lattice.n_cells, dofs=sim.lattice.n_dofs, steps=res.info["steps"],
                 protocol_wall_s=wall, dr_iterations_total=n_it,
                 seconds_per_dr_iteration=wall / max(n_it, 1),
                 force_kernel_ms=dt * 1e3, force_kernel_at_rest_ms=dt0 * 1e3,
                 cell_updates_per_s=cups, preconditioner_apply_ms=vcycle_ms,
                 preconditioner=getattr(sim.dr.M, "describe", lambda: sim.dr.M.name)(),
                 force_kernel_GBs=gbs, bandwidth_fraction=gbs / bw,
                 iterations_per_phase={k: {"mean": v[0], "max": v[1], "steps": v[2]}
                                       for k, v in per.items()},
                 max_deflection_mm=float(res.deflection_m.max() * 1e3),
                 preconditioner_builds=len(res.info.get("preconditioner_builds", [])))
        print(f"\n== {lat}: {sim.lattice.describe()}")
        for k, v in r.items():
            print(f"  {k}: {v}")
        if args.follower:
            ramp = {"schedule.ramp_shape": "linear_pressure"}
            _, _, wd, _ = protocol(lat, extra=ramp)
            _, rf, wf, _ = protocol(lat, extra={**ramp, "jet.follower": True})
            r["follower"] = {"dead_s": wd, "follower_s": wf, "ratio": wf / wd,
                             "max_deflection_mm": float(rf.deflection_m.max() * 1e3)}
            print(f"  pressure ramp, dead load {wd:.1f} s, follower {wf:.1f} s = "
                  f"{wf / wd:.2f} x")
        if args.ensemble > 1 and lat in ENSEMBLE_LATTICES:
            _, _, wall_b, _ = protocol(lat, members=args.ensemble)
            r["ensemble"] = {"members": args.ensemble, "wall_s": wall_b, "ratio_to_one": wall_b / wall}
            print(f"  ensemble of {args.ensemble}: {wall_b:.1f} s = {wall_b / wall:.2f} x one member")
            if args.ensemble <= len(JACOBIAN_FREE) + 1:
                _, _, wall_j, _ = protocol(lat, members=args.ensemble, jacobian=True)
                r["jacobian_ensemble"] = {"members": args.ensemble, "wall_s": wall_j,
                                          "ratio_to_one": wall_j / wall}
                print(f"  a fit's Jacobian ensemble of {args.ensemble} (anchored, "
                      f"{', '.join(JACOBIAN_FREE[:args.ensemble - 1])} at ln p + 1e-3): "
                      f"{wall_j:.1f} s = {wall_j / wall:.2f} x one member")
        if args.compare_line:
            for pc in ("line", "multigrid"):
                _, resl, wl, perl = protocol(lat, pc, max_steps=5)
                r[f"first5_{pc}"] = {"wall_s": wl, "iterations": resl.iterations[1:].tolist()}
                print(f"  first 5 steps, {pc}: {wl:.1f} s, DR iterations {resl.iterations[1:].tolist()}")
        report["lattices"][lat] = r
    L = report["lattices"]
    for ring in [k for k in L if k.startswith("axi_")]:
        if "standard" in L:
            q, a = L["standard"], L[ring]
            ratio = q["protocol_wall_s"] / a["protocol_wall_s"]
            report.setdefault("ratios", {})[f"standard/{ring}"] = ratio
            print(f"\nyoung in vivo protocol: standard quarter {q['protocol_wall_s']:.1f} s, "
                  f"{ring} {a['protocol_wall_s']:.1f} s: {ratio:.1f} x faster; max deflection "
                  f"{q['max_deflection_mm']:.4f} against {a['max_deflection_mm']:.4f} mm")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2))
    print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()

"""Fit and diagnosis benchmark: prints the figures of the fit and missing-physics issues.

    python benchmarks/bench_fit_diagnose.py [--lattice axi_converged] [--hidden second_maxwell]
                                            [--skip-diagnose] [--jacobian-lattice tiny]
                                            [--base-fit FILE]

Synthetic measurements of the young in vivo protocol (9.1 s ramp, 1 s dwell, 14 s return,
24.1 s), 100 Hz, 0.5 um white noise. Timed:
  1. the fit issue's benchmark: 4 free parameters (HY.E_inf_MPa, DE.E_inf_MPa, all.E1_MPa,
     all.eta_d_MPa_s; --n-free 3 leaves DE.E_inf_MPa out) fitted to the base model's curve
     from a start 30 % off: wall time, model evaluations, time per batched evaluation
     (n + 1 members), RMSE against the noise;
     with --jacobian-lattice the Jacobian comes from that cheaper lattice (one single run on
     --lattice per evaluation, a 5-member ensemble on the cheap one per accepted iterate);
  2. the diagnosis benchmark: a curve with an effect hidden in it (--hidden), the base
     (HY.E_inf_MPa, all.E1_MPa, all.eta_d_MPa_s) fitted, then diagnosed over the 8 built-in
     candidates with fit.py refits of the top 3 (no error floor): wall time, ranking, verdict
     (with --jacobian-lattice the base fit, the fingerprints and the refits take their
     Jacobian from it).
Writes outputs/benchmarks/fit_diagnose.json. Not a test: the figures go in the issue notes.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "scenes" / "young_in_vivo.toml"
FREE = ["HY.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"]
FREE4 = ["HY.E_inf_MPa", "DE.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"]
HIDDEN = {"second_maxwell": {"E2_MPa": 3e-4, "tau2_s": 5.0},
          "valve_lag": {"tau_valve_s": 0.05},
          "incomplete_recovery": {"flow_um_per_s": 3.0}}
START = {"layers.HY.E_inf_MPa": 0.0023, "layers.SC.E1_MPa": 0.0033, "layers.VE.E1_MPa": 0.0033,
         "layers.DE.E1_MPa": 0.0033, "layers.HY.E1_MPa": 0.0033}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--lattice", default="axi_converged")
    ap.add_argument("--hidden", default="second_maxwell", choices=sorted(HIDDEN))
    ap.add_argument("--noise-um", type=float, default=0.5)
    ap.add_argument("--max-iter", type=int, default=12)
    ap.add_argument("--n-free", type=int, default=4, choices=(3, 4),
                    help="free parameters of the fit benchmark (3: DE.E_inf_MPa fixed)")
    ap.add_argument("--skip-diagnose", action="store_true")
    ap.add_argument("--skip-fit", action="store_true")
    ap.add_argument("--jacobian-lattice", help="fit with the Jacobian from this preset")
    ap.add_argument("--base-fit", help="JSON of the hidden-effect curve's fitted base overrides: "
                    "read if it exists (the base fit skipped), else written")
    ap.add_argument("--verbose", action="store_true",
                    help="the diagnosis's stage lines (timed) and every refit evaluation")
    ap.add_argument("--json", default=str(ROOT / "outputs" / "benchmarks" / "fit_diagnose.json"))
    args = ap.parse_args()
    import taichi_skin
    from taichi_skin import diagnose as dg
    from taichi_skin.curves import synth_noise
    from taichi_skin.fit import FitOptions, fit
    from taichi_skin.measurements import Measurement, Protocol
    from taichi_skin.scene_overrides import apply_overrides
    from taichi_skin.simulate import Simulation

    scene = taichi_skin.load_scene(SCENE, {"lattice.preset": args.lattice})
    sch = scene.schedule
    out = {"lattice": args.lattice, "hidden": {args.hidden: HIDDEN[args.hidden]},
           "noise_um": args.noise_um}

    def measurement(effects, name):
        t0 = time.time()
        truth = Simulation(scene, [{"effects": effects}], quiet=True).run()[0]
        t = np.round(np.arange(0.0, sch.total_s + 1e-9, 0.01), 10)
        u = synth_noise(truth.deflection_at(t), t, args.noise_um, 0.0, 1)
        m = Measurement(name, "<synthetic>", t, u,
                        protocol=Protocol(sch.ramp_s, sch.dwell_s, sch.return_s, 20.0))
        print(f"synthetic {name}: {t.size} samples, {time.time() - t0:.0f} s", flush=True)
        return m

    if not args.skip_fit:
        m0 = measurement([], "base")
        truth = {"HY.E_inf_MPa": 0.002, "DE.E_inf_MPa": 0.038, "all.E1_MPa": 2.9e-3,
                 "all.eta_d_MPa_s": 3e-4}
        start = {k: v * f for (k, v), f in zip(truth.items(), (1.3, 0.7, 1.3, 0.7))}
        free = FREE4 if args.n_free == 4 else FREE
        truth = {k: v for k, v in truth.items() if k in free}
        start = {k: v for k, v in start.items() if k in free}
        t0 = time.time()
        fr = fit(scene, [m0], free, start=start,
                 options=FitOptions(max_iter=args.max_iter, quiet=False,
                                    jacobian_lattice=args.jacobian_lattice))
        wall = time.time() - t0
        out["fit"] = dict(free=free, wall_s=wall, evaluations=fr.n_evaluations,
                          jacobian_lattice=args.jacobian_lattice, std_error=fr.std_error,
                          member_runs=fr.n_member_runs, s_per_evaluation=wall / fr.n_evaluations,
                          rmse_um=float(fr.rmse * 1e6), message=fr.message, values=fr.values,
                          truth=truth)
        how = (f"Jacobian from {args.jacobian_lattice}" if args.jacobian_lattice else
               f"{len(free) + 1} members")
        print(f"fit ({len(free)} free, start 30 % off): {wall:.0f} s, {fr.n_evaluations} evaluations "
              f"({wall / fr.n_evaluations:.0f} s each, {how}), {fr.n_member_runs} member runs, "
              f"RMSE {fr.rmse * 1e6:.3f} um (noise {args.noise_um} um); {fr.message}\n  values "
              f"{fr.values}\n  standard errors {fr.std_error}", flush=True)

    if not args.skip_diagnose:
        m = measurement([{"kind": args.hidden, **HIDDEN[args.hidden]}], f"hidden_{args.hidden}")
        t0 = time.time()
        start = apply_overrides(scene, START)
        cached = Path(args.base_fit) if args.base_fit else None
        if cached is not None and cached.exists():
            base_ov = json.loads(cached.read_text())
            print(f"base fit read from {cached}", flush=True)
        else:
            fb = fit(start, [m], FREE,
                     options=FitOptions(max_iter=args.max_iter, quiet=False,
                                        jacobian_lattice=args.jacobian_lattice))
            base_ov = fb.overrides
            out["base_fit"] = dict(wall_s=time.time() - t0, evaluations=fb.n_evaluations,
                                   rmse_um=float(fb.rmse * 1e6))
            print(f"base fit of the hidden-effect curve: {out['base_fit']['wall_s']:.0f} s, "
                  f"RMSE {fb.rmse * 1e6:.3f} um", flush=True)
            if cached is not None:
                cached.parent.mkdir(parents=True, exist_ok=True)
                cached.write_text(json.dumps(base_ov))
        t0 = time.time()
        fitted = apply_overrides(start, base_ov)
        res = dg.diagnose(fitted, [m], FREE, options=dg.DiagnoseOptions(
            confirm_mode="fit", floor=False, max_iter=8, jacobian_lattice=args.jacobian_lattice,
            quiet=not args.verbose), out=ROOT / "outputs" / "benchmarks" / "diagnose")
        out["diagnose"] = dict(wall_s=time.time() - t0, code=res.code, winner=res.winner,
                               verdict=res.verdict, fingerprints_s=res.fingerprints.wall_s,
                               members=res.fingerprints.n_members,
                               confirmations=[(c.kind, c.n_evaluations, c.rmse_m * 1e6,
                                               bool(c.out_of_reach))
                                              for c in res.confirmations],
                               ranking=[(r.kind, r.explained) for r in res.ranking],
                               ladder=[(lab, v * 1e6) for lab, v in res.ladder])
        print(f"diagnose ({len(res.fingerprints.candidates)} candidates, top 3 refitted): "
              f"{out['diagnose']['wall_s']:.0f} s (fingerprints {res.fingerprints.n_members} "
              f"members {res.fingerprints.wall_s:.0f} s); winner {res.winner}\n  refits "
              + ", ".join(f"{k}: {n} evaluations, RMSE {r:.3f} um"
                          + (" (stopped: out of reach of the best)" if oor else "")
                          for k, n, r, oor in out["diagnose"]["confirmations"])
              + f"\n  {res.verdict}", flush=True)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

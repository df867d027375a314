"""Scene script: find a physical effect hidden in synthetic data (docs/effects.md).

    python scenes/missing_physics_demo.py [--hidden second_maxwell] [--lattice tiny]
                                          [--confirm fit|linear] [--floor]

1. synthesise a measurement: the young scene on a short protocol with one effect switched on
   (--hidden, at a realistic size), 100 Hz, 0.5 um laser noise;
2. fit the base Zener model (HY.E_inf_MPa, all.E1_MPa, all.eta_d_MPa_s) with fit.py;
3. diagnose: the residual by phase, the noise-or-structure test, every built-in effect ranked
   by the fraction of the residual it explains, the top 3 refitted;
4. add the winner, refit, diagnose again (diagnose_loop);
5. print the error ladder: base -> base + effect, against the noise (and the numerical floor).
"""
import argparse
from pathlib import Path

import numpy as np

import taichi_skin
from taichi_skin import diagnose as dg
from taichi_skin.curves import synth_noise
from taichi_skin.measurements import Measurement, Protocol
from taichi_skin.scene_overrides import apply_overrides
from taichi_skin.simulate import Simulation

here = Path(__file__).parent
HIDDEN = {"second_maxwell": {"E2_MPa": 3e-4, "tau2_s": 3.0},
          "standoff_jet": {"n": 1.0},
          "valve_lag": {"tau_valve_s": 0.03},
          "incomplete_recovery": {"flow_um_per_s": 3.0},
          "strain_stiffening": {"beta": 6.0},
          "volumetric_creep": {"tau_v_ratio": 6.0},
          "pretension": {"sigma_x_kPa": 4.0, "sigma_y_kPa": 4.0}}
FREE = ["HY.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"]

ap = argparse.ArgumentParser()
ap.add_argument("--hidden", default="second_maxwell", choices=sorted(HIDDEN))
ap.add_argument("--lattice", default="tiny")
ap.add_argument("--ramp", type=float, default=2.0)
ap.add_argument("--dwell", type=float, default=1.0)
ap.add_argument("--ret", type=float, default=3.0, help="return duration (s)")
ap.add_argument("--noise-um", type=float, default=0.5)
ap.add_argument("--confirm", default="fit", choices=("fit", "linear", "auto"))
ap.add_argument("--floor", action="store_true", help="measure the numerical error floor")
ap.add_argument("--rounds", type=int, default=2)
ap.add_argument("--seed", type=int, default=1)
ap.add_argument("--out", default="outputs/missing_physics_demo")
args = ap.parse_args()

scene = taichi_skin.load_scene(here / "young_in_vivo.toml", {
    "lattice.preset": args.lattice, "schedule.ramp_s": args.ramp,
    "schedule.dwell_s": args.dwell, "schedule.return_s": args.ret,
    "schedule.adaptive": False, "schedule.dt_ramp_s": args.ramp / 10,
    "schedule.dt_dwell_s": args.dwell / 4, "schedule.return_growth": 1.35,
    "schedule.dt_return_first_s": 0.01})

# 1. the "measurement": the model with the hidden effect, sampled at 100 Hz, plus noise
truth = Simulation(scene, [{"effects": [{"kind": args.hidden, **HIDDEN[args.hidden]}]}, {}],
                   quiet=True).run()[0]
t = np.round(np.arange(0.0, scene.schedule.total_s + 1e-9, 0.01), 10)
u = synth_noise(truth.deflection_at(t), t, args.noise_um, 0.0,
                args.seed)
data = Measurement(f"hidden_{args.hidden}", "<synthetic>", t, u,
                   protocol=Protocol(args.ramp, args.dwell, args.ret, 20.0))
print(f"hidden: {args.hidden} {HIDDEN[args.hidden]}; {t.size} samples, noise "
      f"{args.noise_um} um")

# 2. start the base model off the truth (as a user would), 3.-4. fit, diagnose, add, refit
start = apply_overrides(scene, {"layers.HY.E_inf_MPa": 0.0023, "layers.SC.E1_MPa": 0.0033,
                                "layers.VE.E1_MPa": 0.0033, "layers.DE.E1_MPa": 0.0033,
                                "layers.HY.E1_MPa": 0.0033})
options = dg.DiagnoseOptions(confirm_mode=args.confirm,
                             floor=("steps", "solver") if args.floor else False)
results = dg.diagnose_loop(start, [data], FREE, rounds=args.rounds, fit_base=True,
                           options=options, out=args.out)
for k, res in enumerate(results):
    print(f"\n{'revision' if res.replaces else f'round {k + 1}'}: {res.verdict}")
    for r in res.ranking:
        print(f"   {r.rank}. {r.kind:20s} explains {r.explained:6.1%}")
    print(f"   report: {res.report}")

# 5. the error ladder
noise = results[0].analysis.noise_m
print("\nerror ladder (RMSE):")
for label, v in results[-1].ladder:
    print(f"   {label:45s} {v * 1e6:8.3f} um")
print(f"   {'noise':45s} {noise * 1e6:8.3f} um")
if results[0].floor:
    print(f"   {'numerical floor':45s} {results[0].floor.floor_m * 1e6:8.3f} um")
print(f"picture: {Path(args.out) / 'ladder.png'}")

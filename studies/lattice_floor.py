"""The numerical floor after refit: what the measurement loop's lattice leaves against the next
finer one once the free parameters absorb what they can.

    python studies/lattice_floor.py [--lattice axi_converged] [--protocols young elderly dwell10]

For each protocol the next finer preset of the same geometry (lattice_presets.FINER_PRESET) computes the
"measured" curve (no noise, 100 Hz); the loop's lattice is then fitted to it (fit.py, the free
parameters HY.E_inf_MPa, all.E1_MPa, all.eta_d_MPa_s, started from the true values). The RMS
misfit after the refit is the floor a diagnosis would read as physics; the parameter shifts are
the lattice's bias on fitted values. Protocols: the young and elderly in vivo protocols, and a
young 10 s dwell with a 60 s return. Writes outputs/lattice_floor/floor.json and prints a
table (the figures of docs/verification.md (f)).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FREE = ["HY.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"]
PROTOCOLS = {"young": ("young_in_vivo", {}),
             "elderly": ("elderly_in_vivo", {}),
             "dwell10": ("young_in_vivo", {"schedule.dwell_s": 10.0, "schedule.return_s": 60.0})}


def floor(lattice: str, name: str) -> dict:
    """Fit `lattice` to the next finer preset's curve of protocol `name`."""
    import taichi_skin
    from taichi_skin.fit import FitOptions, fit, resolve_free
    from taichi_skin.measurements import Measurement, Protocol
    from taichi_skin.lattice_presets import FINER_PRESET
    from taichi_skin.simulate import Simulation
    stem, ov = PROTOCOLS[name]
    finer = FINER_PRESET[lattice]
    path = ROOT / "scenes" / f"{stem}.toml"
    fine = taichi_skin.load_scene(path, {**ov, "lattice.preset": finer})
    t0 = time.time()
    truth = Simulation(fine, quiet=True).run()[0]
    t_truth = time.time() - t0
    s = fine.schedule
    t = np.round(np.arange(0.0, s.total_s + 1e-9, 0.01), 10)
    m = Measurement(name, "<finer lattice>", t, truth.deflection_at(t),
                    protocol=Protocol(s.ramp_s, s.dwell_s, s.return_s, fine.jet.flux_nl_min),
                    sigma_m=np.full(t.size, 0.5e-6))
    scene = taichi_skin.load_scene(path, {**ov, "lattice.preset": lattice})
    true = {n: resolve_free(scene, n).value for n in FREE}
    t0 = time.time()
    fr = fit(scene, [m], FREE, options=FitOptions(max_iter=12, quiet=True, check_lattice=None))
    before = Simulation(scene, quiet=True).run()[0].deflection_at(t) - m.deflection_m
    return dict(protocol=name, lattice=lattice, finer=finer, truth_run_s=t_truth,
                fit_s=time.time() - t0, evaluations=fr.n_evaluations,
                rms_before_um=float(np.sqrt(np.mean(before ** 2)) * 1e6),
                max_before_um=float(np.abs(before).max() * 1e6),
                rms_after_um=float(fr.rmse * 1e6),
                shift_pct={n: 100.0 * (fr.values[n] / true[n] - 1.0) for n in FREE},
                std_error_pct={n: 100.0 * fr.std_error[n] / fr.values[n] for n in FREE})


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--lattice", default="axi_converged")
    ap.add_argument("--protocols", nargs="+", default=list(PROTOCOLS), choices=list(PROTOCOLS))
    ap.add_argument("--json", default=str(ROOT / "outputs" / "lattice_floor" / "floor.json"))
    args = ap.parse_args()
    rows = []
    for name in args.protocols:
        r = floor(args.lattice, name)
        rows.append(r)
        shifts = ", ".join(f"{k} {v:+.2f} % (se {r['std_error_pct'][k]:.2f} %)"
                           for k, v in r["shift_pct"].items())
        print(f"{name}: {r['lattice']} against {r['finer']}: RMS {r['rms_before_um']:.3f} um "
              f"(max {r['max_before_um']:.3f}) before, {r['rms_after_um']:.3f} um after the "
              f"refit ({r['evaluations']} evaluations, {r['fit_s']:.0f} s); {shifts}", flush=True)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(rows, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

"""Write the example cohort's measurements (scenes/cohort/data/*.csv): six synthetic subjects,
three young (around the paper's set 5) and three elderly (around set 111), the in vivo
protocol on the converged ring lattice, 50 Hz, 0.5 um white noise; Y03 and E02 carry a second
Maxwell branch that the base model lacks.

    python scenes/cohort/make_data.py [--lattice axi_converged]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from taichi_skin.forward import solve_members
from taichi_skin.curves import synth_noise
from taichi_skin.measurements import write_measurement
from taichi_skin.scene import load_scene

HERE = Path(__file__).resolve().parent
LAYERS = ("SC", "VE", "DE", "HY")
# subject: (scene, DE.E_inf_MPa, E1_MPa, eta_d_MPa_s, hidden effect or None)
SUBJECTS = {
    "Y01": ("young_in_vivo", 0.038, 2.9e-3, 3.0e-4, None),
    "Y02": ("young_in_vivo", 0.042, 2.6e-3, 3.4e-4, None),
    "Y03": ("young_in_vivo", 0.035, 3.1e-3, 2.8e-4,
            {"kind": "second_maxwell", "E2_MPa": 3e-4, "tau2_s": 5.0}),
    "E01": ("elderly_in_vivo", 0.014, 1.74e-3, 0.020, None),
    "E02": ("elderly_in_vivo", 0.016, 1.60e-3, 0.017,
            {"kind": "second_maxwell", "E2_MPa": 2e-4, "tau2_s": 5.0}),
    "E03": ("elderly_in_vivo", 0.012, 1.90e-3, 0.023, None),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lattice", default="axi_converged")
    args = ap.parse_args(argv)
    out = HERE / "data"
    out.mkdir(exist_ok=True)
    for scene_name in dict.fromkeys(s[0] for s in SUBJECTS.values()):
        scene = load_scene(scene_name, {"lattice.preset": args.lattice,
                                        "solver.tolerance": 1e-8})
        ids = [k for k, v in SUBJECTS.items() if v[0] == scene_name]
        members = []
        for sid in ids:
            _, de, e1, eta, hidden = SUBJECTS[sid]
            ov = {"layers.DE.E_inf_MPa": de}
            ov.update({f"layers.{lay}.E1_MPa": e1 for lay in LAYERS})
            ov.update({f"layers.{lay}.eta_d_MPa_s": eta for lay in LAYERS})
            if hidden:
                ov["effects"] = [hidden]
            members.append(ov)
        s = scene.schedule
        t = np.round(np.arange(0.0, s.total_s + 1e-9, 0.02), 10)
        for k, (sid, run) in enumerate(zip(ids, solve_members(scene, members))):
            u = synth_noise(run.deflection_at(t), t, 0.5, seed=100 + k)
            path = write_measurement(out / f"{sid}.csv", t, u, meta={
                "subject": sid, "site": "forearm, volar", "ramp_s": s.ramp_s,
                "dwell_s": s.dwell_s, "return_s": s.return_s,
                "flux_nl_min": scene.jet.flux_nl_min,
                "notes": f"synthetic ({args.lattice}), 0.5 um noise, seed {100 + k}"})
            print(f"wrote {path}")


if __name__ == "__main__":
    main()

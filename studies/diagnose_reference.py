"""The missing-physics loop on curves we did not make: felupe's axisymmetric reference.

    python studies/diagnose_reference.py [--curves young_dwell_1s elderly_dwell_1s]
                                         [--lattice coarse] [--return-s 60] [--confirm linear]
                                         [--reuse-fit] [--append]

The reference curves of shared/reference/ (also in taichi_skin/data/reference/) solve the
same creep test with another code and, on purpose or by necessity, other physics:
  1. a cylinder of radius 15 mm with a radially fixed rim instead of the quarter box
     (about 1 % on the deflection: a stiffness change the fitted moduli absorb);
  2. a pressure that follows the deformed surface (a follower load; ours is a dead load);
  3. an isochoric Maxwell branch (no volumetric overstress; ours has K1 relaxing with
     tau_v = tau_d);
  4. a compressible neo-Hookean law instead of our Hencky one (the same at small strain).
Each curve is treated as a measurement (its own times without felupe's release
sub-increments, the recorded load applied as a ramp linear in pressure, sigma 0.5 um as for
a laser), truncated to --return-s after the release
(the cost of a run is the return's), the base Zener model is fitted (HY.E_inf_MPa,
all.E1_MPa, all.eta_d_MPa_s) and diagnosed over the 8 built-in candidates, with the
numerical floor of the time steps and the solver. Writes outputs/diagnose_reference/<curve>/
(fit and diagnose reports) and outputs/diagnose_reference/summary.md; docs/effects.md
quotes the summary.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import taichi_skin  # noqa: E402
from taichi_skin import diagnose as dg  # noqa: E402
from taichi_skin.fit import FitOptions, fit, write_fit  # noqa: E402
from taichi_skin.measurements import Measurement, Protocol  # noqa: E402
from taichi_skin.scene_overrides import apply_overrides  # noqa: E402

FREE = ["HY.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"]
SCENES = {"young": ROOT / "scenes" / "young_in_vivo.toml",
          "elderly": ROOT / "scenes" / "elderly_in_vivo.toml"}
OUT = ROOT / "outputs" / "diagnose_reference"
SIGMA_M = 0.5e-6
KNOWN = {"standoff_jet": "the load differs (follower pressure)",
         "volumetric_creep": "isochoric Maxwell branch",
         "strain_stiffening": "neo-Hookean vs Hencky elastic branch"}


def reference_file(name: str) -> Path:
    for d in (ROOT / "taichi_skin" / "data" / "reference", ROOT.parent / "shared" / "reference"):
        p = d / f"felupe_axisym_{name}.csv"
        if p.is_file():
            return p
    raise SystemExit(f"reference curve {name!r} not found (felupe_axisym_{name}.csv)")


def reference_measurement(name: str, return_s: float) -> Measurement:
    # felupe's "unload" rows are the sub-increments of the instantaneous release, all at the
    # release time: a load path, not samples of a time history (a reader would reject the
    # repeated times); left out
    rows = [r for r in csv.DictReader(reference_file(name).open()) if r["phase"] != "unload"]
    dwell = float(name.split("_dwell_")[1].rstrip("s"))
    ramp = 9.1
    t = np.array([0.0] + [float(r["time_s"]) for r in rows])
    if np.any(np.diff(t) <= 0):
        raise SystemExit(f"{reference_file(name)}: times not increasing after the unload rows")
    d = np.array([0.0] + [float(r["deflection_mm"]) for r in rows]) * 1e-3
    keep = t <= ramp + dwell + return_s + 1e-9
    return Measurement(f"felupe_{name}", str(reference_file(name)), t[keep], d[keep],
                       sigma_m=np.full(int(keep.sum()), SIGMA_M),
                       protocol=Protocol(ramp, dwell, return_s, 20.0))


def base_fit(scene, m: Measurement, out: Path, reuse: bool) -> tuple[float, dict, dict, float]:
    """The base fit (RMSE, values, overrides, wall s), or the one written before with --reuse-fit."""
    done = out / "fit" / "fit.json"
    if reuse and done.exists():
        d = json.loads(done.read_text())
        values = {k: p["value"] for k, p in d["parameters"].items()}
        return d["rmse_m"], values, d["overrides"], d["wall_s"]
    t0 = time.time()
    fr = fit(scene, [m], FREE, options=FitOptions(max_iter=12))
    write_fit(fr, out / "fit")
    return fr.rmse, fr.values, fr.overrides, time.time() - t0


def run_curve(name: str, lattice: str, return_s: float, confirm: str, reuse: bool) -> dict:
    subject = name.split("_")[0]
    m = reference_measurement(name, return_s)
    scene = taichi_skin.load_scene(SCENES[subject], {"lattice.preset": lattice,
                                                     "schedule.ramp_shape": "linear_pressure"})
    out = OUT / name
    rmse, values, overrides, t_fit = base_fit(scene, m, out, reuse)
    print(f"[{name}] base fit: RMSE {rmse * 1e6:.2f} um in {t_fit:.0f} s; "
          f"{', '.join(f'{k} {v:.4g}' for k, v in values.items())}", flush=True)
    fitted = apply_overrides(scene, overrides)
    t0 = time.time()
    res = dg.diagnose(fitted, [m], FREE, options=dg.DiagnoseOptions(
        confirm_mode=confirm, floor=("steps", "solver"), max_iter=8), out=out / "diagnose")
    t_dg = time.time() - t0
    print(f"[{name}] diagnose in {t_dg:.0f} s: {res.verdict}", flush=True)
    return dict(curve=name, lattice=lattice, return_s=return_s, points=int(m.time_s.size),
                fit_rmse_um=rmse * 1e6, fit_values=values, fit_wall_s=t_fit,
                code=res.code, winner=res.winner, verdict=res.verdict,
                ranking=[(r.kind, float(r.explained)) for r in res.ranking],
                confirmations=[dict(kind=c.kind, status=c.status, rmse_um=float(c.rmse_m) * 1e6,
                                    delta_bic=float("nan" if c.delta_bic is None
                                                    else c.delta_bic),
                                    values=c.values)
                               for c in res.confirmations],
                floor_um=(res.floor.floor_m if res.floor else float("nan")) * 1e6,
                diagnose_wall_s=t_dg, report=str(res.report))


def summary_md(rows: list[dict]) -> str:
    lines = ["# The diagnosis on felupe's axisymmetric reference curves", "",
             "Written by `python studies/diagnose_reference.py`. Known differences of the "
             "reference from our base model: cylinder vs quarter box, follower pressure, "
             "isochoric Maxwell branch, neo-Hookean vs Hencky.", ""]
    for r in rows:
        lines += [f"## {r['curve']} ({r['lattice']} lattice, {r['points']} points to "
                  f"{r['return_s']:g} s after the release)", "",
                  f"- base fit RMSE {r['fit_rmse_um']:.2f} um (sigma 0.5 um), "
                  + ", ".join(f"{k} = {v:.4g}" for k, v in r["fit_values"].items()),
                  f"- numerical floor (steps, solver): {r['floor_um']:.3f} um",
                  "- ranking: " + ", ".join(f"{k} {e:.1%}" for k, e in r["ranking"]),
                  "- confirmed: " + "; ".join(
                      f"{c['kind']} RMSE {c['rmse_um']:.2f} um, dBIC {c['delta_bic']:+.0f}"
                      for c in r["confirmations"]),
                  f"- verdict: {r['verdict']}",
                  f"- known difference behind the winner: "
                  f"{KNOWN.get(r['winner'], 'none of the four known ones') if r['winner'] else '-'}",
                  ""]
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--curves", nargs="+", default=["young_dwell_1s", "elderly_dwell_1s"])
    ap.add_argument("--lattice", default="coarse")
    ap.add_argument("--return-s", type=float, default=60.0)
    ap.add_argument("--confirm", default="linear", choices=("linear", "fit", "auto"))
    ap.add_argument("--reuse-fit", action="store_true",
                    help="take the base fit from an earlier run's fit/fit.json where there is one")
    ap.add_argument("--append", action="store_true",
                    help="keep the curves already in summary.json, replacing those run again")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    rows = []
    if args.append and (OUT / "summary.json").exists():
        rows = [r for r in json.loads((OUT / "summary.json").read_text())
                if r["curve"] not in args.curves]
    for name in args.curves:
        rows.append(run_curve(name, args.lattice, args.return_s, args.confirm, args.reuse_fit))
        (OUT / "summary.json").write_text(json.dumps(rows, indent=1, default=float))
        (OUT / "summary.md").write_text(summary_md(rows))
    print(f"wrote {OUT / 'summary.md'}")


if __name__ == "__main__":
    main()

"""Command line: taichi-skin run | render | synth | compare.

Errors in scenes or data files end the command with their one-line message (no traceback);
a solve that fails names the step, time, layer and residual, and keeps what it wrote.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def _overrides(args) -> dict:
    ov = {}
    if getattr(args, "lattice", None):
        ov["lattice.preset"] = args.lattice
    if getattr(args, "arch", None):
        ov["solver.arch"] = args.arch
    if getattr(args, "precision", None):
        ov["solver.precision"] = args.precision
    for item in getattr(args, "set", None) or []:
        key, _, val = item.partition("=")
        import tomllib
        try:
            ov[key.strip()] = tomllib.loads(f"v = {val}")["v"]
        except tomllib.TOMLDecodeError:
            ov[key.strip()] = val
    return ov


def cmd_run(args):
    from .api import run
    from .scene import load_scene
    scene = load_scene(args.scene, _overrides(args))
    res = run(scene, out=args.out, quiet=args.quiet)
    d = res.deflection_m
    print(f"{scene.name}: max deflection {d.max() * 1e3:.4f} mm at t = "
          f"{res.time_s[np.argmax(d)]:.3f} s; {res.info['steps']} steps, "
          f"{res.info['mean_dr_iterations']:.0f} DR iterations per step; "
          f"{res.wall_s:.1f} s; outputs in {res.info['outdir']}")
    return 0 if res.status == "ok" else 1


def cmd_render(args):
    from .render import render_outputs
    paths = render_outputs(Path(args.outdir))
    print(f"wrote {len(paths)} pictures in {args.outdir}")
    return 0


def _model_curve(scene, quiet=True):
    from .api import run
    res = run(scene, quiet=quiet, write=False)
    return res.time_s, res.deflection_m


def cmd_synth(args):
    from .measurements import synth_noise, write_measurement
    from .scene import load_scene
    scene = load_scene(args.scene, _overrides(args))
    t_model, u_model = _model_curve(scene, args.quiet)
    s = scene.schedule
    t = np.arange(0.0, s.total_s + 1e-9, 1.0 / args.rate_hz)
    u = np.interp(t, t_model, u_model)
    u = synth_noise(u, t, args.noise_um, args.drift_um_per_s, args.seed)
    meta = {"subject": scene.name, "ramp_s": s.ramp_s, "dwell_s": s.dwell_s,
            "return_s": s.return_s, "flux_nl_min": scene.jet.flux_nl_min,
            "notes": f"synthetic: {args.noise_um} um noise, seed {args.seed}"}
    path = write_measurement(args.o, t, u, meta=meta)
    print(f"wrote {len(t)} samples to {path}")
    return 0


def cmd_compare(args):
    from . import compare as cmp
    from .measurements import read_measurements, resample_model
    from .scene import load_scene
    base_ov = _overrides(args)
    out_root = Path(args.out) if args.out else None
    worst = 0
    for m in read_measurements(args.data):
        ov = dict(base_ov)
        if m.protocol is not None:       # the measurement's own protocol drives the model
            ov.update({"schedule.ramp_s": m.protocol.ramp_s, "schedule.dwell_s": m.protocol.dwell_s,
                       "schedule.return_s": m.protocol.return_s,
                       "jet.flux_nl_min": m.protocol.flux_nl_min})
        scene = load_scene(args.scene, ov)
        t_model, u_model = _model_curve(scene, args.quiet)
        u = resample_model(t_model, u_model, m.time_s)
        proto = m.protocol or scene.schedule
        met = cmp.metrics(m.time_s, m.deflection_m, u, proto, m.sigma_m)
        st = cmp.structure_test(m.deflection_m - u, m.time_s, cmp.phase_of(m.time_s, proto))
        outdir = (out_root or Path(scene.outputs.directory) / scene.name) / "compare" / m.name
        cmp.plot_compare(outdir, m.time_s, m.deflection_m, u, proto, f"{scene.name} vs {m.name}",
                         m.sigma_m)
        cmp.write_metrics(outdir, met, st)
        print(f"{m.name}: RMSE {met['rmse'] * 1e6:.2f} um, max |error| "
              f"{met['max_abs_error'] * 1e6:.2f} um, e_rel {met['e_rel']:+.4f}; "
              f"{st['verdict']} -> {outdir}")
        worst = max(worst, 0 if st["verdict"].startswith("consistent") else 2)
    return 0


def build_parser():
    p = argparse.ArgumentParser(prog="taichi-skin", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)

    def common(q):
        q.add_argument("scene", help="scene TOML file")
        q.add_argument("--lattice", choices=("tiny", "coarse", "standard", "fine"))
        q.add_argument("--arch", choices=("cpu", "cuda", "vulkan", "auto"))
        q.add_argument("--precision", choices=("f64", "f32"))
        q.add_argument("--set", action="append", metavar="KEY=VALUE",
                       help="override a scene key, e.g. --set schedule.dwell_s=2.0")
        q.add_argument("--quiet", action="store_true", help="no progress line")

    q = sub.add_parser("run", help="run a scene and write outputs/<scene>/")
    common(q)
    q.add_argument("--out", help="output folder (default outputs/<scene name>)")
    q.set_defaults(func=cmd_run)
    q = sub.add_parser("render", help="redraw the pictures of a finished run")
    q.add_argument("outdir")
    q.set_defaults(func=cmd_render)
    q = sub.add_parser("synth", help="measurement-like data from a scene")
    common(q)
    q.add_argument("--noise-um", type=float, default=0.5)
    q.add_argument("--drift-um-per-s", type=float, default=0.0)
    q.add_argument("--rate-hz", type=float, default=100.0)
    q.add_argument("--seed", type=int, default=1)
    q.add_argument("-o", required=True, help="CSV file to write")
    q.set_defaults(func=cmd_synth)
    q = sub.add_parser("compare", help="run the model on each measurement's protocol")
    common(q)
    q.add_argument("data", nargs="+", help="measurement CSV files or folders")
    q.add_argument("--out")
    q.set_defaults(func=cmd_compare)
    return p


def main(argv=None):
    from .measurements import MeasurementError
    from .scene import SceneError
    from .solver.relax import ConvergenceError
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (SceneError, MeasurementError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ConvergenceError as exc:
        print(f"solver stopped: {exc} (results so far are on disk)", file=sys.stderr)
        return 3
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: results so far are on disk", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

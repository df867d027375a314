"""Command line: taichi-skin run | render | synth | compare | fit | diagnose | cohort | study.

Errors in scenes or data files end the command with their one-line message (no traceback);
a solve that fails names the step, time, layer and residual, and keeps what it wrote.
"""
from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np

from . import log
from .cli_parser import build_parser

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

# exit statuses (docs/troubleshooting.md)
EXIT_OK = 0
EXIT_NOT_OK = 1          # it ran, but the result is not good: a failed member, a compare
                         # verdict other than consistent, pictures left out
EXIT_INPUT = 2           # a scene, data or record file (or an option) that cannot be used
EXIT_SOLVER = 3          # the solver stopped (the record so far is kept)
EXIT_OUTPUT = 4          # the output folder cannot be written (a file, under a file, read-only)
EXIT_LOCKED = 5          # another run holds the output folder
EXIT_WRITE = 6           # a write failed during the run (a full disk)
EXIT_INTERRUPTED = 130   # Ctrl-C (SIGINT)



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
        try:
            ov[key.strip()] = tomllib.loads(f"v = {val}")["v"]
        except tomllib.TOMLDecodeError:
            ov[key.strip()] = val
    return ov


def _load(args, overrides):
    """The scene of the command line (a file, or the name of a shipped scene)."""
    from .scene import load_scene
    return load_scene(args.scene, overrides,
                      allow_any_path=getattr(args, "allow_any_path", False))


def _loop_scene(args, overrides=None):
    """The scene of a command as its file and options say (the shipped scenes' lattice is
    the converged ring lattice); when an effect breaks the symmetry and no --lattice was
    given, the standard quarter instead, with a note."""
    from .effects import axisymmetric_problems
    ov = _overrides(args) if overrides is None else overrides
    scene = _load(args, ov)
    if getattr(args, "lattice", None) or scene.geometry != "axisymmetric":
        return scene
    why = axisymmetric_problems([scene])
    if not why:
        return scene
    print(f"note: {why[0]}: running on the 3-D quarter (lattice standard)", file=sys.stderr)
    return _load(args, {**ov, "lattice.preset": "standard"})


def cmd_run(args):
    """taichi-skin run: one scene's simulation and its records (taichi_skin.api.run).

    Parameters
    ----------
    args : argparse.Namespace
        The parsed options: scene, overrides, lattice, out, quiet.

    Returns
    -------
    int
        EXIT_OK, EXIT_NOT_OK (the run did not end "ok") or EXIT_INTERRUPTED.
    """
    from .api import run
    scene = _loop_scene(args)
    res = run(scene, out=args.out, quiet=args.quiet)
    if res.status != "ok":     # not the success line: say how it ended and where the record is
        said = " (summary.json says so)" if "json" in scene.outputs.formats else ""
        print(f"{scene.name}: {res.status}; {res.info['steps']} steps recorded in "
              f"{res.info['outdir']}{said}", file=sys.stderr)
        return EXIT_INTERRUPTED if res.status.startswith("interrupted") else EXIT_NOT_OK
    d = res.deflection_m
    print(f"{scene.name}: max deflection {d.max() * 1e3:.4f} mm at t = "
          f"{res.time_s[np.argmax(d)]:.3f} s; {res.info['steps']} steps, "
          f"{res.info['mean_dr_iterations']:.0f} DR iterations per step; "
          f"{res.wall_s:.1f} s; outputs in {res.info['outdir']}")
    return EXIT_OK


def cmd_render(args):
    """taichi-skin render: the pictures of a run's record folder (taichi_skin.render).

    Parameters
    ----------
    args : argparse.Namespace
        The parsed options: outdir (the record folder).

    Returns
    -------
    int
        EXIT_OK, or EXIT_NOT_OK when some pictures were left out.
    """
    from .render import render_outputs
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        paths = render_outputs(Path(args.outdir))
    left = False
    for w in caught:
        text = str(w.message)
        if text.startswith("render: "):
            left = left or "left out" in text or "failed" in text
            text = text[len("render: "):]
        print(f"warning: {text}", file=sys.stderr)
    if left:
        print(f"{args.outdir}: {len(paths)} pictures written, others left out (the warnings "
              "above say which and why)", file=sys.stderr)
        return EXIT_NOT_OK
    print(f"wrote {len(paths)} pictures in {args.outdir}")
    return EXIT_OK


def _writable(folder: Path):
    """An output folder that can be written (it is created), said before any model runs."""
    from .outdir import claim_outdir, release_outdir
    release_outdir(claim_outdir(folder))


def _writable_file(path: Path):
    """A file to write in an existing folder, said before any model runs."""
    from .outdir import OutputError
    if path.is_dir() or not path.parent.is_dir():
        problem = "is a folder" if path.is_dir() else f"its folder {path.parent} does not exist"
        raise OutputError(f"{path}: -o: {problem}; allowed: a file path in an existing folder")


def _model_run(scene, quiet=True):
    from .api import run
    return run(scene, quiet=quiet, write=False)


def cmd_synth(args):
    """taichi-skin synth: a synthetic measurement CSV of a scene's model plus noise and drift.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed options: scene and overrides, o (the CSV), rate_hz, noise_um, noise_corr,
        drift_um_per_s, seed, quiet.

    Returns
    -------
    int
        0, or 2 for a bad --noise-corr.
    """
    from .curves import check_noise_corr, synth_noise
    from .measurements import write_measurement
    try:                                  # before the model run, not after it
        check_noise_corr(args.noise_corr, "--noise-corr")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    scene = _loop_scene(args)
    _writable_file(Path(args.o))
    res = _model_run(scene, args.quiet)
    s = scene.schedule
    t = np.arange(0.0, s.total_s + 1e-9, 1.0 / args.rate_hz)
    u = res.deflection_at(t)
    u = synth_noise(u, t, args.noise_um, args.drift_um_per_s, args.seed, corr=args.noise_corr)
    meta = {"subject": scene.name, "ramp_s": s.ramp_s, "dwell_s": s.dwell_s,
            "return_s": s.return_s, "flux_nl_min": scene.jet.flux_nl_min,
            "notes": f"synthetic: {args.noise_um} um noise"
                     + (f" (AR(1), lag-1 {args.noise_corr:g})" if args.noise_corr else "")
                     + f", seed {args.seed}"}
    path = write_measurement(args.o, t, u, meta=meta)
    print(f"wrote {len(t)} samples to {path}")
    return 0


def _read_data(args, paths=None, say=True):
    """The measurements named on the command line, screened for isolated spikes (left out
    unless --keep-spikes; a line for each record that has any)."""
    from .measurements import read_measurements
    from .spikes import spikes_words
    ms = read_measurements(args.data if paths is None else paths,
                           drop_spikes=not args.keep_spikes)
    for m in ms:
        words = spikes_words(m)
        if words and say:
            print(words)
    return ms


def cmd_compare(args):
    """taichi-skin compare: the model against each measurement (metrics, structure test, plots).

    Parameters
    ----------
    args : argparse.Namespace
        The parsed options: scene and overrides, data, keep_spikes, out, exit_zero, quiet.

    Returns
    -------
    int
        EXIT_OK, or EXIT_NOT_OK when a residual is systematic (unless --exit-zero).
    """
    from . import compare as cmp
    base_ov = _overrides(args)
    out_root = Path(args.out) if args.out else None
    data = _read_data(args)             # data and scenes first: a bad one leaves no folder
    scenes = [_loop_scene(args, _record_overrides(m, base_ov)) for m in data]
    for scene, m in zip(scenes, data):
        _check_covered(scene, m)
    if out_root:
        _writable(out_root)
    worst = 0
    for m, scene in zip(data, scenes):
        u = _model_run(scene, args.quiet).deflection_at(m.time_s)
        proto = m.protocol or scene.schedule
        met = cmp.metrics(m.time_s, m.deflection_m, u, proto, m.sigma_m)
        st = cmp.structure_test(m.deflection_m - u, m.time_s, cmp.phase_of(m.time_s, proto))
        outdir = (out_root or Path(scene.outputs.directory) / scene.name) / "compare" / m.name
        cmp.plot_compare(outdir, m.time_s, m.deflection_m, u, proto, f"{scene.name} vs {m.name}",
                         m.sigma_m, m.spikes)
        if m.spikes is not None:
            met["spikes"] = {k: np.asarray(m.spikes[k]).tolist() for k in (
                "time_s", "deflection_m", "threshold_m", "dropped", "note")}
        cmp.write_metrics(outdir, met, st)
        print(f"{m.name}: RMSE {met['rmse'] * 1e6:.2f} um, max |error| "
              f"{met['max_abs_error'] * 1e6:.2f} um, e_rel {met['e_rel']:+.4f}; "
              f"{st['verdict']} -> {outdir}")
        worst = max(worst, EXIT_OK if st["verdict"].startswith("consistent") else EXIT_NOT_OK)
    return EXIT_OK if args.exit_zero else worst


def _record_overrides(m, base_ov: dict) -> dict:
    """The measurement's own protocol drives the model, over the whole record: a record that
    goes on after its protocol (a warning when it is read) extends the model's return."""
    ov = dict(base_ov)
    p = m.protocol
    if p is not None:
        ov.update({"schedule.ramp_s": p.ramp_s, "schedule.dwell_s": p.dwell_s,
                   "schedule.return_s": max(p.return_s, float(m.time_s[-1]) - p.ramp_s - p.dwell_s),
                   "jet.flux_nl_min": p.flux_nl_min})
    return ov


def _check_covered(scene, m):
    """A record without a protocol must end within the scene's schedule (said before the run)."""
    from .measurements import MeasurementError
    total, end = scene.schedule.total_s, float(m.time_s[-1])
    if end > total * (1 + 1e-9):
        raise MeasurementError(
            f"{m.path}: column 'time_s': the record ends at {end:g} s, after the scene's "
            f"schedule ({total:g} s, ramp + dwell + return of {scene.source or scene.name}); "
            "allowed: a record within the schedule, ramp_s, dwell_s and return_s in the "
            "file's metadata, or --set schedule.return_s=...")


def cmd_fit(args):
    """Weighted least squares of --free parameters on the measurements (taichi_skin.fit).

    Parameters
    ----------
    args : argparse.Namespace
        The parsed options: scene and overrides, data, the --free parameters and the fit's
        options.

    Returns
    -------
    int
        0 on a fit, 2 for a fit that cannot be set up.
    """
    from .fit import FitError, FitOptions, fit
    ov = _overrides(args)
    scene = _loop_scene(args, ov)

    def pair(item, what):
        key, sep, val = item.partition("=")
        if not sep:
            raise FitError(f"{what} {item!r}: expected NAME=VALUE")
        return key.strip(), val.strip()

    try:
        free = [n.strip() for n in args.free.split(",") if n.strip()]
        start = {}
        for item in args.start or []:
            k, v = pair(item, "--start")
            try:
                start[k] = float(v)
            except ValueError:
                raise FitError(f"--start {item!r}: {v!r} is not a number") from None
        bounds = {}
        for item in args.bound or []:
            k, v = pair(item, "--bound")
            lo, sep, hi = v.partition(":")
            if not sep:
                raise FitError(f"--bound {item!r}: expected NAME=LO:HI (either side may be empty)")
            try:
                bounds[k] = tuple(float(x) if x.strip() else None for x in (lo, hi))
            except ValueError:
                raise FitError(f"--bound {item!r}: not numbers") from None
        out = Path(args.out) if args.out else Path(scene.outputs.directory) / f"{scene.name}_fit"
        holdout = _read_data(args, args.holdout, say=False) if args.holdout else None
        data = _read_data(args)
        _writable(out)
        options = FitOptions(max_iter=args.max_iter, quiet=args.quiet,
                             check_lattice=_check_lattice(args.check_lattice, scene),
                             jacobian_lattice=args.jacobian_lattice)
        res = fit(scene, data, free, start=start or None, bounds=bounds or None,
                  holdout=holdout, out=out, options=options)
    except FitError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(res.table())
    for e in res.per_measurement:
        m = e.metrics
        print(f"{e.name}: RMSE {m['rmse'] * 1e6:.3f} um (noise {m['noise'] * 1e6:.3f} um), "
              f"e_rel {m['e_rel']:+.4f}; {e.structure['verdict']}")
    for e in res.holdout:
        print(f"holdout {e.name}: RMSE {e.metrics['rmse'] * 1e6:.3f} um, "
              f"e_rel {e.metrics['e_rel']:+.4f}; {e.structure['verdict']}")
    if res.check:
        for r in res.check.rows:
            print(f"check on the {res.check.lattice} lattice, {r.name}: RMSE "
                  f"{r.rmse_m * 1e6:.3f} um (fit lattice {r.rmse_fit_lattice_m * 1e6:.3f} "
                  f"um), max deflection {r.max_deflection_change:+.2%}")
    for w in res.warnings:
        print(f"warning: {w}")
    print(f"verdict: {res.verdict}; reduced chi2 {res.reduced_chi2:.3g}; {res.n_evaluations} "
          f"model evaluations ({res.n_member_runs} parameter sets) in {res.wall_s:.1f} s; "
          f"outputs in {out}")
    return 0


def _check_lattice(choice: str, scene) -> str | None:
    """--check-lattice: "finer" is the next preset above the scene's, of its geometry (none
    above fine and axi_fine)."""
    from .lattice_presets import FINER_PRESET
    if choice == "none":
        return None
    if choice == "finer":
        return FINER_PRESET.get(scene.lattice.preset)
    return choice


def cmd_diagnose(args):
    """Which effect is missing from a fitted scene (taichi_skin.diagnose).

    Parameters
    ----------
    args : argparse.Namespace
        The parsed options: scene and overrides, data and the diagnosis's options.

    Returns
    -------
    int
        0 on a diagnosis, 2 for one that cannot be set up.
    """
    from .diagnose import DiagnoseError, DiagnoseOptions, diagnose, diagnose_loop
    from .fit import FitError
    from .scene_overrides import apply_overrides
    scene = _loop_scene(args)
    try:
        free = [n.strip() for item in args.free for n in item.split(",") if n.strip()]
        added = []
        for spec in args.add_effect or []:
            kind, params = spec[0], {}
            for item in spec[1:]:
                k, sep, v = item.partition("=")
                if not sep:
                    raise DiagnoseError(f"--add-effect {kind}: {item!r}: expected PARAM=VALUE")
                try:
                    params[k.strip()] = float(v)
                except ValueError:
                    raise DiagnoseError(f"--add-effect {kind}: {item!r}: not a number") from None
            added.append({"kind": kind, **params})
        if added:
            source = scene.source
            scene = apply_overrides(scene, {"effects": [{"kind": e.kind, **e.params}
                                                        for e in scene.effects] + added})
            scene.source = source
        cands = [c.strip() for c in args.candidates.split(",")] if args.candidates else None
        floor = False if args.no_floor else True
        out = Path(args.out) if args.out else None
        data = _read_data(args)
        if out:
            _writable(out)
        opts = DiagnoseOptions(candidates=cands, top=args.top, confirm_mode=args.confirm,
                               floor=floor, max_iter=args.max_iter, quiet=args.quiet,
                               jacobian_lattice=args.jacobian_lattice)
        if args.rounds > 1:
            results = diagnose_loop(scene, data, free, rounds=args.rounds, fit_base=False,
                                    options=opts, out=out)
        else:
            results = [diagnose(scene, data, free, options=opts, out=out)]
    except (DiagnoseError, FitError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for k, res in enumerate(results):
        head = ("revision: " if res.replaces else f"round {k + 1}: ") if len(results) > 1 \
            else ""
        ranking = ", ".join(f"{r.kind} {r.explained:.0%}" for r in res.ranking[:4])
        print(f"{head}{res.verdict}")
        print(f"{head}ranking (explained fraction): {ranking}; report {res.report}")
    if len(results) > 1:
        print("error ladder: " + " -> ".join(f"{lab} {v * 1e6:.2f} um"
                                             for lab, v in results[-1].ladder))
    return 0


def cmd_cohort(args):
    """A cohort manifest's rows on the Dask engine (taichi_skin.cohort).

    Parameters
    ----------
    args : argparse.Namespace
        The parsed options: manifest, out, workers, scheduler, redo, quiet.

    Returns
    -------
    int
        EXIT_OK when every row is ok, EXIT_NOT_OK when some failed, EXIT_INPUT for a bad
        manifest.
    """
    from .cohort import CohortOptions, ManifestError, run_cohort
    try:
        res = run_cohort(args.manifest, CohortOptions(
            out=args.out, workers=args.workers, scheduler=args.scheduler, redo=args.redo,
            quiet=args.quiet))
    except ManifestError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    for r in res.records:
        if r is not None and r.status != "ok":
            print(f"{r.row_id}: failed: {r.message}", file=sys.stderr)
    print(f"cohort: {len(res.records) - len(res.failed)} rows ok, {len(res.failed)} failed "
          f"({len(res.ran)} run, {len(res.skipped)} done before); {res.table}"
          + (f", {res.report}" if res.report else ""))
    return EXIT_OK if res.ok else EXIT_NOT_OK


def cmd_study(args):
    """taichi-skin study: the paper's dwell-time study (taichi_skin.study.run_dwell_study).

    Parameters
    ----------
    args : argparse.Namespace
        The parsed options: lattice, out, no_variants, dwells, variant_dwells, fresh, quiet.

    Returns
    -------
    int
        0.
    """
    from .study import DWELLS, run_dwell_study
    res = run_dwell_study(lattice=args.lattice, out=args.out, do_variants=not args.no_variants,
                          dwells=args.dwells or DWELLS, variant_dwells=args.variant_dwells,
                          fresh=args.fresh, quiet=args.quiet)
    print(f"dwell study ({args.lattice}): report {args.out}/report.md, {res['wall_s']:.0f} s")
    return 0


COMMANDS = {"run": cmd_run, "render": cmd_render, "synth": cmd_synth, "compare": cmd_compare,
            "fit": cmd_fit, "diagnose": cmd_diagnose, "cohort": cmd_cohort, "study": cmd_study}


def main(argv=None):
    """The taichi-skin command line: parse, set up logging, run the command.

    Parameters
    ----------
    argv : list of str or None
        The arguments; None: sys.argv[1:].

    Returns
    -------
    int
        The exit status: the command's, or EXIT_INPUT, EXIT_LOCKED, EXIT_OUTPUT, EXIT_WRITE,
        EXIT_SOLVER or EXIT_INTERRUPTED for the errors the command raised.
    """
    from .measurements import MeasurementError
    from .outdir import OutputError, OutputLocked
    from .record_readers import RecordError
    from .records import RecordWriteError
    from .scene_schema import SceneError
    from .solver.relax import ConvergenceError
    args = build_parser().parse_args(argv)
    log.configure(verbose=getattr(args, "verbose", False), quiet=getattr(args, "quiet", False))
    shown = warnings.formatwarning
    warnings.formatwarning = _one_line_warning
    try:
        return COMMANDS[args.cmd](args)
    except (SceneError, MeasurementError, RecordError, FileNotFoundError) as exc:
        return _say(f"error: {exc}", EXIT_INPUT)
    except OutputLocked as exc:
        return _say(f"error: {exc}", EXIT_LOCKED)
    except OutputError as exc:
        return _say(f"error: {exc}", EXIT_OUTPUT)
    except RecordWriteError as exc:
        return _say(f"error: {exc}", EXIT_WRITE)
    except OSError as exc:            # a write of compare, fit or diagnose (a full disk)
        where = f"{exc.filename}: " if exc.filename else ""
        return _say(f"error: {where}{exc.strerror or exc}", EXIT_WRITE)
    except ConvergenceError as exc:
        where = getattr(exc, "outdir", None)
        kept = f"; the record so far is in {where}" if where else ""
        return _say(f"solver stopped: {exc}{kept}", EXIT_SOLVER)
    except KeyboardInterrupt as exc:
        where = getattr(exc, "outdir", None)
        kept = f"; the record so far is in {where}" if where else \
            "; nothing was written" if args.cmd == "run" else ""
        return _say(f"interrupted{kept}", EXIT_INTERRUPTED)
    finally:
        warnings.formatwarning = shown


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    """Warnings as `warning: <message>`, one line, without the source line under it."""
    return "warning: " + " ".join(str(message).split()) + "\n"


def _say(line: str, status: int) -> int:
    print(line, file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())

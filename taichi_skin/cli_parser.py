"""The command line's arguments: one sub-command per task (README.md, "Commands"); the
commands themselves are cli.py's."""
from __future__ import annotations

import argparse

from .lattice_presets import LATTICE_PRESETS, LOOP_LATTICE

DESCRIPTION = ("Contact-free (air-jet) creep tests on layered in vivo skin: run | render | synth | "
               "compare | fit | diagnose | cohort | study")
LATTICES = tuple(LATTICE_PRESETS)
LATTICE_HELP = ("lattice preset (default: the scene's; the shipped scenes use "
                "axi_converged); the quarter: tiny, coarse, standard, fine; axisymmetric: "
                "axi_tiny, axi_coarse, axi_converged, axi_fine")


def _common(q):
    """The scene, its lattice, arch, precision, overrides and verbosity."""
    q.add_argument("scene", help="scene TOML file, or the name of a shipped scene")
    _any_path(q)
    q.add_argument("--lattice", choices=LATTICES, help=LATTICE_HELP)
    q.add_argument("--arch", choices=("cpu", "cuda", "vulkan", "auto"))
    q.add_argument("--precision", choices=("f64", "f32"))
    q.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scene key, e.g. --set schedule.dwell_s=2.0")
    q.add_argument("--quiet", action="store_true",
                   help="no progress line, only warnings and errors (no Taichi banner)")
    _verbose(q)

def _verbose(q):
    """--verbose: the debug messages too."""
    q.add_argument("--verbose", action="store_true",
                   help="also the debug messages (solver traces with TAICHI_SKIN_DEBUG=1)")

def _any_path(q):
    """--allow-any-path: files outside the scene's folder."""
    q.add_argument("--allow-any-path", action="store_true",
                   help="let `extends` and user effect files (Python code that runs) lie "
                        "outside the scene's folder and the shipped scenes")

def _keep_spikes(q):
    """--keep-spikes: the data's isolated spikes kept."""
    q.add_argument("--keep-spikes", action="store_true",
                   help="keep the isolated laser spikes in the data (default: left out "
                        "and listed; spikes.find_spikes)")

def _add_run(sub):
    """The `run` sub-command's arguments."""
    q = sub.add_parser("run", help="run a scene and write outputs/<scene>/")
    _common(q)
    q.add_argument("--out", help="output folder (default outputs/<scene name>)")

def _add_render(sub):
    """The `render` sub-command's arguments."""
    q = sub.add_parser("render", help="redraw the pictures of a finished run")
    q.add_argument("outdir")

def _add_synth(sub):
    """The `synth` sub-command's arguments."""
    q = sub.add_parser("synth", help="measurement-like data from a scene")
    _common(q)
    q.add_argument("--noise-um", type=float, default=0.5)
    q.add_argument("--drift-um-per-s", type=float, default=0.0)
    q.add_argument("--noise-corr", type=float, default=0.0,
                   help="lag-1 correlation of AR(1) noise (a sensor that filters; 0: white)")
    q.add_argument("--rate-hz", type=float, default=100.0)
    q.add_argument("--seed", type=int, default=1)
    q.add_argument("-o", required=True, help="CSV file to write")

def _add_compare(sub):
    """The `compare` sub-command's arguments."""
    q = sub.add_parser("compare", help="run the model on each measurement's protocol")
    _common(q)
    q.add_argument("data", nargs="+", help="measurement CSV files or folders")
    _keep_spikes(q)
    q.add_argument("--out")
    q.add_argument("--exit-zero", action="store_true",
                   help="exit 0 whatever the verdict (default: 1 when a verdict is not "
                        "consistent with noise)")

def _add_fit(sub):
    """The `fit` sub-command's arguments."""
    q = sub.add_parser("fit", help="fit parameters to measurements (weighted least squares)")
    q.add_argument("scene", help="scene TOML file, or the name of a shipped scene")
    _any_path(q)
    q.add_argument("data", nargs="+", help="measurement CSV files or folders, fitted jointly")
    q.add_argument("--free", required=True, metavar="NAMES",
                   help="comma-separated: HY.E_inf_MPa,all.E1_MPa,all.eta_d_MPa_s,jet.width_mm")
    q.add_argument("--start", action="append", metavar="NAME=VALUE",
                   help="start value of a free parameter (default: the scene's value)")
    q.add_argument("--bound", action="append", metavar="NAME=LO:HI",
                   help="bounds of a free parameter (default start/100 .. start*100)")
    q.add_argument("--holdout", action="append", metavar="DATA",
                   help="measurement predicted with the fitted values, not fitted")
    q.add_argument("--lattice", choices=LATTICES, help=LATTICE_HELP)
    q.add_argument("--arch", choices=("cpu", "cuda", "vulkan", "auto"))
    q.add_argument("--precision", choices=("f64", "f32"))
    q.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scene key, e.g. --set solver.preconditioner=line")
    q.add_argument("--max-iter", type=int, default=20, help="most model evaluations (20)")
    q.add_argument("--check-lattice", default="finer",
                   choices=("finer", "none", *LATTICES),
                   help="rerun the fitted set once on a finer lattice (default: the next "
                        "finer than the fit's, of its geometry: axi_converged -> axi_fine, "
                        "coarse -> standard, ...; none to skip)")
    q.add_argument("--jacobian-lattice", choices=LATTICES,
                   help="compute the Jacobian on this cheaper lattice, secant-corrected "
                        "(residual and fitted curve stay on --lattice): fewer member runs")
    _keep_spikes(q)
    q.add_argument("--out", help="output folder (default outputs/<scene>_fit)")
    q.add_argument("--quiet", action="store_true", help="no line per model evaluation")
    _verbose(q)

def _add_diagnose(sub):
    """The `diagnose` sub-command's arguments."""
    q = sub.add_parser("diagnose", help="which physical effect is missing from a fitted scene")
    _common(q)
    q.add_argument("data", nargs="+", help="measurement CSV files or folders")
    q.add_argument("--free", required=True, nargs="+", metavar="NAME",
                   help="the fitted parameters (space- or comma-separated), e.g. "
                        "HY.E_inf_MPa all.E1_MPa all.eta_d_MPa_s")
    q.add_argument("--candidates", metavar="KINDS",
                   help="comma-separated effect kinds (default: every built-in one); "
                        "a user effect as file.py:Class")
    q.add_argument("--add-effect", action="append", nargs="+", metavar="KIND [PARAM=VALUE]",
                   help="switch an effect on in the fitted scene first, e.g. --add-effect "
                        "second_maxwell E2_MPa=1e-4 tau2_s=50 (free it as effects.N.E2_MPa)")
    q.add_argument("--confirm", choices=("auto", "fit", "linear", "none"), default="fit",
                   help="refit the top candidates with fit.py (default), evaluate them at "
                        "the linear estimate (one solve), auto (linear, refits when no "
                        "linear estimate reaches the noise), or not at all")
    q.add_argument("--top", type=int, default=3, help="candidates confirmed (3)")
    q.add_argument("--rounds", type=int, default=1,
                   help="add the winner, refit and diagnose again, up to N rounds")
    q.add_argument("--max-iter", type=int, default=12, help="model evaluations per refit (12)")
    q.add_argument("--jacobian-lattice", choices=LATTICES,
                   help="the fingerprints (effect columns, free-parameter Jacobian) and "
                        "the refits' Jacobian (secant-corrected, as in fit) on this cheaper "
                        "lattice; the residual and every refitted curve stay on --lattice")
    q.add_argument("--no-floor", action="store_true",
                   help="skip the numerical error floor (finer steps, tolerance, lattice)")
    _keep_spikes(q)
    q.add_argument("--out", help="report folder (default outputs/<scene>/diagnose)")

def _add_cohort(sub):
    """The `cohort` sub-command's arguments."""
    q = sub.add_parser("cohort", help="compare, fit and diagnose a cohort's rows (Dask)")
    q.add_argument("manifest", help="cohort manifest (TOML, or CSV; docs/cohort.md)")
    q.add_argument("--workers", type=int, metavar="N",
                   help="worker processes of the embedded cluster (default: one per core)")
    q.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on an existing Dask cluster, e.g. tcp://host:8786")
    q.add_argument("--out", help="output folder (default outputs/cohort_<name>)")
    q.add_argument("--redo", action="store_true", help="run the rows that are done too")
    q.add_argument("--quiet", action="store_true", help="no progress lines")
    _verbose(q)

def _add_study(sub):
    """The `study` sub-command's arguments."""
    q = sub.add_parser("study", help="the paper's dwell-time study (report with figures)")
    q.add_argument("which", choices=("dwell",))
    q.add_argument("--lattice", choices=LATTICES, default=LOOP_LATTICE,
                   help=f"{LOOP_LATTICE} (default), or a quarter lattice (coarse, standard)")
    q.add_argument("--out", default="outputs/dwell_study")
    q.add_argument("--dwells", type=float, nargs="+", help="subset of 0.1 0.5 1 2 100")
    q.add_argument("--variant-dwells", type=float, nargs="+",
                   help="dwells at which the open modelling choices are tried (default: all)")
    q.add_argument("--no-variants", action="store_true", help="skip the open choices")
    q.add_argument("--fresh", action="store_true", help="redo runs already on disk")
    q.add_argument("--quiet", action="store_true", help="no progress lines")
    _verbose(q)

def build_parser():
    """The argument parser: one sub-command per task (docs in README.md, "Commands")."""
    from .version import __version__
    p = argparse.ArgumentParser(prog="taichi-skin", description=DESCRIPTION)
    p.add_argument("--version", action="version", version=f"taichi-skin {__version__}")
    sub = p.add_subparsers(dest="cmd", required=True)
    for add in (_add_run, _add_render, _add_synth, _add_compare, _add_fit, _add_diagnose,
                _add_cohort, _add_study):
        add(sub)
    return p

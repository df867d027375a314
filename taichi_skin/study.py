"""The paper's dwell-time study (seed paper section 3.2, Tables 1-2, Figs. 3, 7, 10-12).

    run_dwell_study(lattice="axi_converged", out="outputs/dwell_study")

Runs the ten numerical creep tests (young set 5, elderly set 111; dwells 0.1, 0.5, 1, 2, 100 s;
9.1 s ramp; 3600 s free return, adaptive steps) and the two in vivo protocols, each with its own
records under ``<out>/runs/<scene>/``, then the modelling choices the paper leaves open, and
writes ``<out>/report.md`` with its figures. Completed runs are reused (``fresh=True`` redoes
them): their summary.json holds the scene and lattice they were run with.

The open choices (docs/study.md):
- ``one_E_inf``: one E_inf (Table 1's, from Eq. 4) in every layer, instead of per-layer E_i;
- ``linear_pressure``: the ramp linear in pressure instead of linear in flux (p ~ Q^2);
- ``sigma_width``: exp(-r^2 / (2 s^2)) with s = 1 mm instead of exp(-(r/a)^2), a = 1 mm;
- ``width scan``: a = 0.9 and 1.1 mm, from which the a that matches the young 1.038 mm;
- ``eta_v_inf``: no volumetric relaxation (tau_v infinite) instead of tau_v = tau_d.
Each is run alone for the dwells ``variant_dwells`` (ramp + dwell + a 1 s return: the maximum
deflection is reached at the end of the dwell). The calibration then fixes the open choices on
the young subject alone (the width interpolated to its 1.038 mm) and predicts the elderly
subject's five deflections and Table 2 ratio with full runs (``calibrate``).
"""
from __future__ import annotations

import json
import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from . import jsonio
from .outdir import SUMMARY
from .record_readers import read_summary
from .paper import targets
from .lattice_presets import LOOP_LATTICE
from .scene import load_scene
from .scene_schema import SceneError
from .study_plan import (DWELLS, IN_VIVO, PAPER_YOUNG_MM, SUBJECTS, VARIANT_RETURN_S,  # noqa: F401
                         WIDTHS_MM, dwell_tag, paper_key, scene_name, scenes_dir, variants)


# ============================================================================ running
class StudyProgress:
    """The overall line: which run of how many, elapsed and the estimate left."""

    def __init__(self, total: int, quiet: bool):
        self.total, self.quiet, self.done, self.t0 = total, quiet, 0, time.time()
        self.solved, self.solve_s, self._t = 0, 0.0, 0.0

    def start(self, what: str):
        self._t = time.time()
        if self.quiet:
            return
        el = time.time() - self.t0
        left = ("" if self.solved == 0 else
                f", about {self.solve_s / self.solved * (self.total - self.done):.0f} s left")
        sys.stderr.write(f"[dwell study] run {self.done + 1}/{self.total}: {what} "
                         f"({el:.0f} s elapsed{left})\n")
        sys.stderr.flush()

    def finish(self):
        self.done += 1
        dt = time.time() - self._t
        if dt > 1.0:                          # a run reused from disk takes no time
            self.solved += 1
            self.solve_s += dt


def _reusable(outdir: Path, scene) -> dict | None:
    """The summary of a finished run of exactly this scene, else None."""
    try:
        s = read_summary(outdir)
    except (OSError, ValueError):
        return None
    if s.get("status") != "ok" or s.get("study_scene") != _scene_key(scene):
        return None
    return s


def _scene_key(scene) -> str:
    from .scene_toml import scene_to_toml
    return scene_to_toml(scene)


def _scene(name: str, lattice: str, overrides: dict):
    """A study scene; `material.X` overrides mean X in every layer (scene_overrides.apply_overrides)."""
    from .scene_overrides import apply_overrides
    return apply_overrides(load_scene(scenes_dir() / f"{name}.toml", {"lattice.preset": lattice}),
                           overrides)


def full_run(name: str, overrides: dict, lattice: str, outdir: Path, fresh: bool, quiet: bool):
    """One scene with every record and picture; reused when already done.

    Parameters
    ----------
    name : str
        Scene name in the study's scenes folder (scene_name).
    overrides : dict
        Dotted scene-key overrides; ``material.X`` means X in every layer.
    lattice : str
        Lattice preset.
    outdir : Path
        The run's folder (replaced when the run is redone).
    fresh : bool
        Redo the run even when a matching one is on disk.
    quiet : bool
        No progress lines.

    Returns
    -------
    dict
        The run's summary.json, with study_scene and wall_time_s (s) added.

    Raises
    ------
    RuntimeError
        When the run does not end with status "ok".
    """
    from .api import run
    scene = _scene(name, lattice, overrides)
    if not fresh and (s := _reusable(outdir, scene)) is not None:
        return s
    if outdir.exists():
        shutil.rmtree(outdir)
    res = run(scene, out=outdir, quiet=quiet)
    summary = read_summary(outdir)
    summary["study_scene"] = _scene_key(scene)
    summary["wall_time_s"] = res.wall_s
    jsonio.write(outdir / SUMMARY, summary, indent=1)
    if res.status != "ok":
        raise RuntimeError(f"{name}: {res.status}")
    return summary


def variant_run(subject: str, dwell: float, name: str, overrides: dict, lattice: str,
                cache: Path, fresh: bool, quiet: bool) -> dict:
    """Max deflection (mm) of one open choice: ramp + dwell + a short return, its own solve
    (own preconditioner and time steps: a far softer variant must not hold the others back).

    Parameters
    ----------
    subject : str
        "young" or "elderly".
    dwell : float
        Dwell time (s).
    name : str
        The open choice's name (a key of study_plan.variants).
    overrides : dict
        Its dotted scene-key overrides.
    lattice : str
        Lattice preset.
    cache : Path
        Folder of the cached results, one JSON per variant.
    fresh : bool
        Redo the solve even when a cached result of the same request exists.
    quiet : bool
        No progress lines.

    Returns
    -------
    dict
        request (overrides and lattice), wall_s (s), status and max_deflection_mm (mm; None
        unless status is "ok").
    """
    from .simulate import Simulation
    key = f"{subject}_{dwell_tag(dwell)}_{name}_{lattice}"
    path = cache / f"{key}.json"
    want = json.loads(jsonio.dumps({"overrides": overrides, "lattice": lattice}))
    if not fresh and path.is_file():
        old = json.loads(path.read_text(encoding="utf-8"))
        if old.get("request") == want:
            return old
    scene = _scene(scene_name(subject, dwell), lattice,
                   {"schedule.return_s": VARIANT_RETURN_S, **overrides})
    scene.name = key
    from .solver.relax import ConvergenceError
    t0 = time.time()
    try:
        r = Simulation(scene, quiet=quiet).run()[0]
        status, w = r.status, float(np.max(-r.probe_uz_m[:, 0]) * 1e3)
    except ConvergenceError as exc:        # a variant that fails is a result, not the end
        status, w = f"failed: {exc}", None
    out = {"request": want, "wall_s": time.time() - t0, "status": status,
           "max_deflection_mm": w if status == "ok" else None}
    cache.mkdir(parents=True, exist_ok=True)
    jsonio.write(path, out, indent=1)
    return out


def best_width(defl_by_a: dict[float, float], target_mm: float) -> float | None:
    """The a (mm) at which the max deflection meets the target: linear interpolation in
    (ln a, ln w) through the scanned widths, None when the target is not bracketed.

    Parameters
    ----------
    defl_by_a : dict of float to float
        Max deflection (mm) per jet width a (mm).
    target_mm : float
        The deflection to meet (mm).

    Returns
    -------
    float or None
        The width a (mm), or None when no pair of scanned widths brackets the target.
    """
    a = np.array(sorted(defl_by_a))
    w = np.array([defl_by_a[x] for x in a])
    la, lw, lt = np.log(a), np.log(w), math.log(target_mm)
    for i in range(len(a) - 1):
        if (lw[i] - lt) * (lw[i + 1] - lt) <= 0 and lw[i + 1] != lw[i]:
            return float(math.exp(la[i] + (lt - lw[i]) * (la[i + 1] - la[i]) / (lw[i + 1] - lw[i])))
    return None


def scan_widths(res: dict, dwell: float) -> tuple:
    """The width on the side of a = 1 mm where the young deflection meets 1.038 mm (the young
    base at this dwell says which), so that one extra width brackets it.

    Parameters
    ----------
    res : dict
        The study's results so far (its "runs" with the base runs' max_deflection_mm).
    dwell : float
        Dwell time (s).

    Returns
    -------
    tuple of float
        The widths (mm) to scan: both WIDTHS_MM when the young base is not done yet, else the
        one on the side of the target.
    """
    base = res["runs"].get(scene_name("young", dwell), {}).get("max_deflection_mm")
    if base is None:
        return WIDTHS_MM
    return (WIDTHS_MM[1],) if base < PAPER_YOUNG_MM else (WIDTHS_MM[0],)


def calibration_dwells(dwells, variant_dwells):
    """The elderly prediction: every dwell of the study (its five deflections; 1 s and 100 s
    also give the Table 2 ratio).

    Parameters
    ----------
    dwells : sequence of float
        The study's dwells (s).
    variant_dwells : sequence of float
        The dwells of the open choices (s); not used.

    Returns
    -------
    list of float
        The dwells (s) of the elderly prediction, sorted.
    """
    return sorted(dwells)


def run_dwell_study(lattice: str = LOOP_LATTICE, out: str | Path = "outputs/dwell_study",
                    dwells=DWELLS, variant_dwells=None, do_variants: bool = True,
                    fresh: bool = False, quiet: bool = False) -> dict:
    """The whole study; returns the numbers of the report (also in study.json).

    Parameters
    ----------
    lattice : str
        Lattice preset of every run.
    out : str or Path
        Output folder (runs/, variants/, report.md, study.json).
    dwells : sequence of float
        Dwells to run (s), a non-empty subset of DWELLS.
    variant_dwells : sequence of float or None
        Dwells of the open choices (s), a subset of `dwells`; None: all of `dwells`.
    do_variants : bool
        Run the open choices and the calibration.
    fresh : bool
        Redo runs found on disk.
    quiet : bool
        No progress lines.

    Returns
    -------
    dict
        lattice, dwells, runs (summaries by scene name), variants, targets, calibration (with
        the variants) and wall_s (s).

    Raises
    ------
    SceneError
        When `dwells` or `variant_dwells` is empty or not allowed.
    """
    out = Path(out)
    runs = out / "runs"
    tg = targets()
    dwells = tuple(float(d) for d in dwells)
    variant_dwells = tuple(float(d) for d in (dwells if variant_dwells is None else variant_dwells))
    for key, ds in (("dwells", dwells), ("variant_dwells", variant_dwells)):
        bad = [d for d in ds if d not in DWELLS or (key == "variant_dwells" and d not in dwells)]
        if bad or not ds:
            raise SceneError(f"dwell study: {key}: {bad or 'none'} not allowed; allowed: a "
                             f"non-empty subset of {', '.join(f'{d:g}' for d in DWELLS)} s"
                             + (" that is also in dwells" if key == "variant_dwells" else ""))
    n_var = 2 * len(variant_dwells) * len(variants("young", tg, (1.1,))) if do_variants else 0
    n_cal = len(calibration_dwells(dwells, variant_dwells)) if do_variants else 0
    prog = StudyProgress(2 * len(dwells) + 2 + n_var + n_cal, quiet)
    t0 = time.time()
    res: dict = {"lattice": lattice, "dwells": list(dwells), "runs": {}, "variants": {},
                 "targets": tg}
    # 1. the ten creep tests and the two in vivo protocols
    for subject in SUBJECTS:
        for dwell in (*dwells, None):
            name = scene_name(subject, dwell)
            prog.start(name)
            res["runs"][name] = full_run(name, {}, lattice, runs / name, fresh, quiet)
            prog.finish()
    # 2. the open modelling choices (young first: the calibration needs it)
    if do_variants:
        for subject in SUBJECTS:
            res["variants"][subject] = {}
            for dwell in variant_dwells:
                row = {"base": res["runs"][scene_name(subject, dwell)]["max_deflection_mm"]}
                status = {}
                for name, ov in variants(subject, tg, scan_widths(res, dwell)).items():
                    prog.start(f"{subject} dwell {dwell:g} s: {name}")
                    v = variant_run(subject, dwell, name, ov, lattice, out / "variants", fresh,
                                    quiet)
                    prog.finish()
                    row[name] = v["max_deflection_mm"]
                    status[name] = v["status"]
                row["status"] = status
                res["variants"][subject][dwell_tag(dwell)] = row
        res["calibration"] = calibrate(res, tg)
        for dwell in calibration_dwells(dwells, variant_dwells):
            name = scene_name("elderly", dwell)
            prog.start(f"{name} with the young-calibrated width")
            res["runs"][name + "_calibrated"] = full_run(
                name, res["calibration"]["overrides"], lattice, runs / (name + "_calibrated"),
                fresh, quiet)
            prog.finish()
    res["wall_s"] = time.time() - t0
    from .study_report import write_report
    write_report(res, out)
    return res


def calibrate(res: dict, tg: dict) -> dict:
    """Fix the open choices on the young subject only. Its data are one number, 1.038 mm at
    every dwell, which the continuous width matches exactly for any discrete choice: so the
    width a is interpolated to it (over the scanned widths, averaged over the dwells) and the
    discrete choices stay at the documented reading (per-layer E_i of Table 1, the flux ramp
    of the mass-flow controller, tau_v = tau_d); their effect is reported beside.

    Parameters
    ----------
    res : dict
        The study's results with res["variants"]["young"] (rows of max deflections in mm per
        dwell tag).
    tg : dict
        The paper's targets (paper.targets()).

    Returns
    -------
    dict
        overrides (jet.width_mm and its convention; empty when no width matches), width_mm
        (mm or None), widths_per_dwell_mm and note.
    """
    target = tg["results"]["max_deflection_mm"]["young"]
    rows = res["variants"]["young"]
    widths = {}
    for tag, row in rows.items():
        dwell = float(tag[:-1].replace("_", "."))
        scan = {1.0: row["base"], **{w: row[f"a_{w:g}mm"] for w in WIDTHS_MM
                                     if row.get(f"a_{w:g}mm") is not None}}
        a = best_width(scan, target[paper_key(dwell)])
        if a is not None:
            widths[tag] = a
    if not widths:
        return {"overrides": {}, "width_mm": None, "widths_per_dwell_mm": {},
                "note": f"1.038 mm is not reached for a in {sorted([1.0, *WIDTHS_MM])} mm: "
                        "no width calibration, the elderly prediction is the base model"}
    a_best = float(np.mean(list(widths.values())))
    return {"overrides": {"jet.width_mm": round(a_best, 4), "jet.width_convention": "a"},
            "width_mm": a_best, "widths_per_dwell_mm": widths, "note": ""}

"""`diagnose`: the stages in order (fingerprints, screening, floor, confirmation, verdict,
report), each written to disk as it ends."""
from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..forward import as_measurements
from ..spikes import spikes_words
from ..scene import Scene, load_scene
from .confirm import confirm
from .fingerprints import Fingerprints, fingerprints
from .floor import Floor, error_floor
from .options import DiagnoseOptions, say
from .report import write_report
from .results import Analysis, Confirmation
from .rules import screened_out
from .screening import analyse
from .verdict import failures, verdict


@dataclass
class DiagnoseResult:
    """What a diagnosis found: the verdict and every stage's result."""
    verdict: str                          # the verdict in words
    code: str                             # the verdict's code (report.PARTIAL_CODES: none)
    winner: str | None
    analysis: Analysis                    # screening.analyse
    confirmations: list                   # confirm.confirm's entries
    floor: Floor | None
    fingerprints: Fingerprints
    report: Path | None
    ladder: list                          # (label, RMSE m)
    wall_s: float
    scene_with_winner: Scene | None = None
    free_with_winner: list | None = None
    complete: bool | None = None          # missing_physics: does the winner's refit reach the noise
    replaces: str | None = None           # a stepwise revision: the round-1 effect it replaces
    failed: list = field(default_factory=list)   # FailedSolve of every solve that failed

    @property
    def ranking(self) -> list:
        """The candidates ranked by explained fraction (the analysis's ranking)."""
        return self.analysis.ranking


def diagnose(scene_fitted, measurements, free: list[str], *,
             options: DiagnoseOptions | None = None, out=None, fp: Fingerprints | None = None,
             ladder=None) -> DiagnoseResult:
    """Diagnose the misfit of a fitted base model (docs/physics.md section 8).

    The steps: (i) where the fitted base model fails (the residual's structure test after a
    linearised re-fit of the free parameters); (ii) the fingerprints and the ranking of the
    candidates by the fraction of the residual they explain; (iii) the confirmation of the
    top candidates; (iv) the verdict; (v) the numerical error floor.

    Parameters
    ----------
    scene_fitted : Scene or path
        The fitted base model (its parameters are the fit's).
    measurements : Measurement, CSV path or folder, or a list of them
    free : list of str
        The fitted parameter names (`fit.resolve_free`), refitted with every candidate.
    options : DiagnoseOptions, optional
        Candidates, how many are confirmed and how, the floor, lattices, refit budget.
    out : path, optional
        Folder of report.md and diagnose.json (default outputs/<scene>/diagnose).
    fp : Fingerprints, optional
        Fingerprints to reuse (same scene, free parameters and measurement times).
    ladder : list, optional
        The error ladder so far (diagnose_loop's rounds).

    Returns
    -------
    DiagnoseResult
        The verdict code and words, the ranking, confirmations, the error floor, the ladder.
        What it has computed is on disk as it goes (report.md and diagnose.json in `out`,
        from the ranking on, again after the floor and each confirmation): a diagnosis that
        is interrupted (KeyboardInterrupt) or fails leaves a partial report that says so,
        then the exception goes on.
    """
    opts = options or DiagnoseOptions()
    t0 = time.time()
    scene = scene_fitted if isinstance(scene_fitted, Scene) else load_scene(scene_fitted)
    if opts.lattice:
        from ..scene_overrides import apply_overrides
        scene = apply_overrides(scene, {"lattice.preset": opts.lattice})
    ms = as_measurements(measurements)
    outdir = Path(out) if out else Path(scene.outputs.directory) / scene.name / "diagnose"
    if fp is None:
        say(opts.quiet, f"diagnose: fingerprints of {scene.name} (one ensemble solve per "
            "protocol)")
        # the scene is on opts.lattice already
        fp = fingerprints(scene, ms, free, options=dataclasses.replace(opts, lattice=None))
        say(opts.quiet, f"diagnose: {fp.n_members} members in {fp.wall_s:.0f} s")
    ana = analyse(fp, ms, opts.top)
    say(opts.quiet, "diagnose: ranking " + ", ".join(f"{r.kind} {r.explained:.0%}"
                                                     for r in ana.ranking[:4]))
    lad = list(ladder) if ladder else [(model_label(fp.scene), ana.rmse_actual_m)]
    part = _Partial(fp, ana, lad, outdir, t0, "the error floor" if opts.floor else
                    "the confirmation")
    part.write()
    try:
        res = _steps(part, ms, opts)
    except BaseException as exc:
        try:
            part.stop(exc)
        except Exception as err:       # the original exception matters more than this one
            say(False, f"diagnose: the partial report could not be written: {err}")
        raise
    res.wall_s = time.time() - t0
    res.report = write_report(res, outdir)
    return res


def model_label(scene: Scene) -> str:
    """The ladder's name of a model: "base" and its effects.

    Parameters
    ----------
    scene : Scene
        The model.

    Returns
    -------
    str
    """
    return "base" + "".join(f" + {e.kind}" for e in scene.effects)


class _Partial:
    """What a running diagnosis has computed, written as a partial report at each stage."""

    def __init__(self, fp, ana, ladder, outdir, t0, stage):
        self.fp, self.ana, self.ladder, self.outdir, self.t0 = fp, ana, ladder, outdir, t0
        self.stage, self.floor, self.confirmations = stage, None, []

    def result(self, code, text) -> DiagnoseResult:
        """A DiagnoseResult of what is there, with code and text in place of a verdict."""
        return DiagnoseResult(text, code, None, self.ana, list(self.confirmations), self.floor,
                              self.fp, None, self.ladder, time.time() - self.t0,
                              failed=failures(self.ana, self.confirmations, self.floor))

    def write(self):
        """report.md and diagnose.json of a diagnosis still running (no pictures)."""
        done = len(self.confirmations)
        text = (f"Partial report, the diagnosis is running: {self.stage} next"
                + (f" ({done} confirmation(s) done)" if done else "") + ".")
        write_report(self.result("in_progress", text), self.outdir, pictures=False)

    def stop(self, exc: BaseException):
        """The partial report of a diagnosis that an exception ended, saying which."""
        why = ("interrupted (KeyboardInterrupt)" if isinstance(exc, KeyboardInterrupt) else
               f"failed ({type(exc).__name__}: {' '.join(str(exc).split())})")
        code = "interrupted" if isinstance(exc, KeyboardInterrupt) else "failed"
        done = len(self.confirmations)
        text = (f"Partial report: the diagnosis was {why} during {self.stage}; no verdict. "
                "What the diagnosis had computed is below: the ranking"
                + (", the error floor" if self.floor is not None else "")
                + (f", {done} confirmation(s)" if done else "") + ".")
        write_report(self.result(code, text), self.outdir, pictures=False)


def _steps(part: _Partial, ms, opts: DiagnoseOptions) -> DiagnoseResult:
    """diagnose's steps after the ranking (iii-v), each written to `part` as it ends."""
    fp, ana = part.fp, part.ana
    fl = None
    if opts.floor:
        which = ("steps", "solver", "lattice") if opts.floor is True else tuple(opts.floor)
        say(opts.quiet, f"diagnose: numerical error floor ({', '.join(which)})")
        fl = part.floor = error_floor(fp, which, opts.quiet)
        part.stage = "the confirmation"
        part.write()
    confs = None
    pre = verdict(ana, None, fl)           # would the linear analysis name an effect?
    if opts.confirm_mode not in (None, "none") and (
            pre.code == "missing_physics" or screened_out(pre.code, ana)):
        say(opts.quiet, f"diagnose: confirming the top candidates ({opts.confirm_mode})")

        def ended(entries):
            part.confirmations = list(entries)
            part.write()
        # the scene is on opts.lattice already: the refits keep it
        copts = dataclasses.replace(opts, lattice=None,
                                    top=max(opts.top, min(3, len(fp.candidates))))
        confs = confirm(fp, ana, copts, on_entry=ended)
        part.confirmations = list(confs)
        say(opts.quiet, "diagnose: " + "; ".join(
            f"{c.kind} ({c.mode}) " + (f"RMSE {c.rmse_m * 1e6:.3g} um" if c.ok else c.status)
            for c in confs))
    part.stage = "the verdict"
    v = verdict(ana, confs, fl)
    text = v.text
    spikes = [w for w in map(spikes_words, ms) if w]
    if spikes:                     # what the data lost (or kept) before the analysis
        text += " Data screening: " + "; ".join(spikes) + "."
    lad = list(part.ladder)
    winner_conf = None
    if v.code == "missing_physics" and confs:
        winner_conf = next((c for c in confs if c.kind == v.winner and c.ok), None)
        if winner_conf is not None:
            lad.append((f"{model_label(fp.scene)} + {v.winner}", winner_conf.rmse_m))
    res = DiagnoseResult(text, v.code, v.winner, ana, confs or [], fl, fp, None, lad, 0.0,
                         complete=v.complete, failed=failures(ana, confs, fl))
    if winner_conf is not None:
        res.scene_with_winner, res.free_with_winner = scene_with(fp, winner_conf)
    return res


def scene_with(fp: Fingerprints, conf: Confirmation) -> tuple[Scene, list]:
    """The scene with the confirmed effect added at its refitted (or linear) values.

    Returns
    -------
    tuple
        (the scene, the free names extended by the effect's).
    """
    from ..scene_overrides import apply_overrides
    if conf.mode == "fit":
        sc = copy.deepcopy(conf.fit.scene)
        sc.name = fp.scene.name
        return sc, list(conf.free)
    sc = apply_overrides(fp.scene, dict(conf.scene_overrides))
    i = len(fp.scene.effects)
    names = conf.fit_free if conf.fit_free is not None else conf.free_added
    return sc, list(fp.free) + [f"effects.{i}.{k}" for k in names]

"""`diagnose_loop`: diagnose, add the winning effect, refit, diagnose again; and the stepwise
revision of round 1's choice when the pair falls short of the noise."""
from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

from ..fit import FitError
from ..forward import as_measurements
from ..scene import Scene, load_scene
from ..solver.relax import ConvergenceError
from .options import DiagnoseOptions, say
from .pipeline import DiagnoseResult, diagnose
from .refit import fit_with
from .report import write_ladder, write_report
from .rules import pair_short, revision_replaces


def diagnose_loop(scene, measurements, free: list[str], *, rounds=2, fit_base=True,
                  options: DiagnoseOptions | None = None, out=None) -> list[DiagnoseResult]:
    """Diagnose, add the winning effect, refit, diagnose again (up to `rounds`).

    Parameters
    ----------
    scene : Scene or path
        The model (fitted unless fit_base).
    measurements : Measurement, path, or a list of them
    free : list of str
        The free parameter names.
    rounds : int
        At most this many diagnoses; stops when no effect is needed or none explains the rest.
    fit_base : bool
        Fit the free parameters first (else the scene is taken as fitted).
    options : DiagnoseOptions, optional
        As diagnose's; the floor only in round 1 (default options: no floor); every fit's
        Jacobian from options.jacobian_lattice.
    out : path, optional
        Reports in out/round<k>/ (and out/revision/), the ladder in out/ladder.png.

    Returns
    -------
    list of DiagnoseResult
        One per round; a stepwise revision that replaces round 1's effect is appended
        (`revise_first`).
    """
    from ..scene_overrides import apply_overrides
    opts = options or DiagnoseOptions(floor=False)
    sc = scene if isinstance(scene, Scene) else load_scene(scene)
    if opts.lattice:
        sc = apply_overrides(sc, {"lattice.preset": opts.lattice})
    ms = as_measurements(measurements)
    free = list(free)
    ladder = []
    if fit_base:
        fr = fit_with(sc, ms, free, max_iter=opts.max_iter, quiet=opts.quiet,
                      jacobian_lattice=opts.jacobian_lattice)
        if fr.iterations:
            ladder.append(("start", fr.iterations[0].rmse_m))
        ladder.append(("base fitted", fr.rmse))
        sc = apply_overrides(sc, fr.overrides)
    results = []
    root = Path(out) if out else Path(sc.outputs.directory) / sc.name / "diagnose"
    later = dataclasses.replace(opts, lattice=None, floor=False)
    for k in range(rounds):
        res = diagnose(sc, ms, free, options=dataclasses.replace(later, floor=opts.floor)
                       if k == 0 else later, out=root / f"round{k + 1}",
                       ladder=ladder or None)
        results.append(res)
        ladder = res.ladder
        if res.code != "missing_physics" or res.scene_with_winner is None:
            break
        sc, free = res.scene_with_winner, res.free_with_winner
    if pair_short(results):
        rev = revise_first(results, ms, root / "revision", later, run=diagnose)
        if rev is not None:
            rev.report = write_report(rev, root / "revision")
            results.append(rev)
            ladder = rev.ladder
    write_ladder(root / "ladder.png", ladder, results[-1].analysis.noise_m,
                 results[-1].floor)
    return results


def without_effect(scene: Scene, free: list, i: int) -> tuple[Scene, list]:
    """The scene without its effect i, the free names re-indexed (effects.j.q with j > i
    -> effects.(j-1).q, effect i's own dropped; tied names "a+b" alike).

    Parameters
    ----------
    scene : Scene
        The scene (not changed).
    free : list of str
        The free parameter names.
    i : int
        Index of the effect to drop.

    Returns
    -------
    scene : Scene
        A copy without effect i.
    free : list of str
        The re-indexed names.
    """
    sc = copy.deepcopy(scene)
    del sc.effects[i]

    def rename(name):
        keys = []
        for k in name.split("+"):
            if k.startswith("effects."):
                _, j, q = k.split(".", 2)
                if int(j) == i:
                    return None
                k = f"effects.{int(j) - (int(j) > i)}.{q}"
            keys.append(k)
        return "+".join(keys)
    return sc, [n for n in map(rename, free) if n]


def revise_first(results, ms, out, options: DiagnoseOptions, run=diagnose):
    """Stepwise selection's backward step.

    Round 1 chose its effect while round 2's was missing from the model, so its ranking saw
    both misfits at once. Round 1's effect is dropped, the model with round 2's alone
    refitted and diagnosed again (`run`, called as diagnose is, into `out`).

    Parameters
    ----------
    results : list of DiagnoseResult
        The two rounds.
    ms : list of Measurement
    out : path
        The revision's report folder.
    options : DiagnoseOptions
        The later rounds' options (no floor).
    run : callable
        The diagnosis (default `diagnose`).

    Returns
    -------
    DiagnoseResult or None
        A different winner whose pair ends below the first pair's RMSE
        (`rules.revision_replaces`), marked `replaces` and its verdict prefixed; else None.
        Its report is the caller's to write.
    """
    from ..scene_overrides import apply_overrides
    first, second = results
    sc, free = without_effect(second.scene_with_winner, second.free_with_winner, 0)
    say(options.quiet, f"diagnose: {first.winner} + {second.winner} leave the data "
        f"unexplained; {first.winner} was chosen before {second.winner} was in the model: "
        f"{second.winner} alone refitted and diagnosed again")
    try:
        fr = fit_with(sc, ms, free, max_iter=options.max_iter, quiet=options.quiet,
                      jacobian_lattice=options.jacobian_lattice)
    except (FitError, ValueError, ConvergenceError) as exc:
        say(options.quiet, f"diagnose: revision not possible: {exc}")
        return None
    sc = apply_overrides(sc, fr.overrides)
    lad = list(second.ladder) + [(f"base + {second.winner}", fr.rmse)]
    res = run(sc, ms, free, options=options, out=out, ladder=lad)
    if not revision_replaces(first, second, res):
        say(options.quiet, f"diagnose: revision kept {first.winner} ({res.code}, "
            f"{res.winner or '-'})")
        return None
    before, after = second.ladder[-1][1], res.ladder[-1][1]
    res.replaces = first.winner
    res.verdict = (f"Stepwise revision: with {second.winner} in the model, {res.winner} "
                   f"replaces {first.winner} (chosen in round 1 while {second.winner} was "
                   f"missing); the pair's RMSE {before * 1e6:.3g} um -> {after * 1e6:.3g} um. "
                   + res.verdict)
    return res

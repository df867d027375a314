"""Blind trials of the missing-physics diagnosis: random effects, sizes, noise levels, pairs.

    python studies/blind_trials.py [--trials 40] [--pairs 4] [--unknown 0] [--seed 1]
                                   [--lattice tiny] [--noise-um 0.2 2.0] [--size 0.2 5.0]
                                   [--noise-corr 0 0] [--spikes 0 0]

The tests hide each effect once, at one size and one noise level. This study asks how the
diagnosis does on data it was not tuned on: each trial hides one built-in effect (or none:
a control) at a random size (its test size times a log-uniform factor in --size, random
sign where the effect has one, a random time constant for the second Maxwell branch, unequal
pre-tension along x and y), adds white noise of a random level (log-uniform in --noise-um;
--noise-corr LO HI: AR(1) noise instead, its lag-1 correlation uniform in LO..HI, a sensor
that filters internally; --spikes LO HI: that many isolated laser spikes of 15-60x the
noise on top, which the screening must leave out) that the diagnosis is NOT told (it
estimates the noise from the data), and diagnoses it blind over all eight candidates (linearised confirmation of the top
3). Pairs hide two
effects and run two rounds (diagnose_loop).

Scoring ("the noise": the larger of the estimated and the drawn one, since the white-noise
estimate undercounts correlated noise). A hidden effect that the re-fitted base cannot
absorb (linearised base RMSE >= 2x the noise) must be found: the winner, or named inseparable from the winner, with a refit at
<= 1.3x the noise ("found"; "found, strict" when it is the winner itself). One the base
absorbs (or nearly) may be found or get "no effect needed"; naming another effect is a
"false claim" at any size ("named, refit above the noise": the right one named, its refit
short of the noise). A control must give "no effect needed". A pair is "found, strict" when both are named and
the ladder ends at the noise, "found one, the other absorbed" when one is named and the
ladder still ends at the noise.

Causes outside the catalogue (--unknown N): the pulse or breathing seen by the laser, a
sensor gain error, a trigger delay, a zero offset, a jet wider or narrower than the scene's,
a follower pressure. No candidate models them, so "no effect needed" (absorbed) and
"unexplained" are right; a named effect whose refit reaches the noise is a "look-alike"
(the data cannot tell them apart); one whose refit does not is right only when the verdict
says it explains the misfit in part ("named, said partial"), else a false claim.

Base: the young subject on the short protocol of the tests (2 s ramp, 1 s dwell, 3 s
return, 100 Hz), free HY.E_inf_MPa, all.E1_MPa, all.eta_d_MPa_s, linearised at the true base
parameters (the diagnosis re-fits them linearly). One ensemble solve carries the fingerprints
and every trial's truth; one more confirms all single trials. Writes
outputs/blind_trials/trials.csv and summary.md.
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import taichi_skin  # noqa: E402
from taichi_skin import diagnose as dg  # noqa: E402
from taichi_skin.curves import synth_noise  # noqa: E402
from taichi_skin.measurements import Measurement, Protocol  # noqa: E402

OUT = ROOT / "outputs" / "blind_trials"
YOUNG = ROOT / "scenes" / "young_in_vivo.toml"
RAMP, DWELL, RETURN = 2.0, 1.0, 3.0
SHORT = {"schedule.ramp_s": RAMP, "schedule.dwell_s": DWELL, "schedule.return_s": RETURN,
         "schedule.adaptive": False, "schedule.dt_ramp_s": 0.2, "schedule.dt_dwell_s": 0.25,
         "schedule.return_growth": 1.35, "schedule.dt_return_first_s": 0.01}
FREE = ["HY.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"]
T = np.round(np.arange(0.0, RAMP + DWELL + RETURN + 1e-9, 0.01), 10)
KINDS = ("second_maxwell", "strain_stiffening", "pretension", "volumetric_creep",
         "standoff_jet", "valve_lag", "incomplete_recovery", "sensor_drift")
MUST_FIND = 2.0          # linearised base RMSE / noise above which the effect must be found


def hidden_effect(kind: str, rng) -> dict:
    """One effect at a random size around the test's realistic one (5x a 0.5 um noise)."""
    f = lambda: 10.0 ** rng.uniform(*np.log10(SIZE))  # noqa: E731
    sign = lambda: float(rng.choice([-1.0, 1.0]))     # noqa: E731
    if kind == "second_maxwell":
        return {"E2_MPa": 3e-4 * f(), "tau2_s": 10.0 ** rng.uniform(math.log10(0.3), 1.5)}
    if kind == "strain_stiffening":
        return {"beta": 6.0 * f()}
    if kind == "pretension":
        return {"sigma_x_kPa": 4.0 * f(), "sigma_y_kPa": 4.0 * f()}
    if kind == "volumetric_creep":       # tau_v longer or shorter than tau_d
        return {"tau_v_ratio": float(np.clip(6.0 ** (sign() * f()), 0.02, 500.0))}
    if kind == "standoff_jet":
        return {"n": 1.0 * f()}
    if kind == "valve_lag":
        return {"tau_valve_s": 0.03 * f()}
    if kind == "incomplete_recovery":
        return {"flow_um_per_s": 3.0 * f()}
    if kind == "sensor_drift":
        return {"drift_um_per_s": 0.8 * sign() * f()}
    raise KeyError(kind)


# Causes outside the catalogue: the diagnosis has no candidate for them. Measurement-side
# ones transform the solved curve; scene-side ones are solved as ensemble members.
UNKNOWN = ("pulse", "breathing", "sensor_gain", "trigger_delay", "zero_offset", "jet_width",
           "follower_load")


def hidden_unknown(kind: str, rng) -> dict:
    """One out-of-catalogue cause at a random size (same factor range as the effects)."""
    f = 10.0 ** rng.uniform(*np.log10(SIZE))
    sign = float(rng.choice([-1.0, 1.0]))
    if kind == "pulse":                 # the pulse seen by the laser
        return {"amp_um": 0.6 * f, "f_hz": rng.uniform(0.8, 1.8),
                "phase": rng.uniform(0, 2 * math.pi)}
    if kind == "breathing":
        return {"amp_um": 1.5 * f, "f_hz": rng.uniform(0.15, 0.4),
                "phase": rng.uniform(0, 2 * math.pi)}
    if kind == "sensor_gain":           # a mis-calibrated laser sensor
        return {"gain": float(np.clip(1.0 + sign * 0.03 * f, 0.7, 1.4))}
    if kind == "trigger_delay":         # the record starts late against the valve command
        return {"delay_s": 0.01 * f}
    if kind == "zero_offset":           # the sensor zeroed on a moving or tilted surface
        return {"offset_um": sign * 0.8 * f}
    if kind == "jet_width":             # the real jet is wider or narrower than the scene's
        return {"jet.width_mm": float(np.clip(1.0 + sign * 0.1 * f, 0.6, 1.8))}
    if kind == "follower_load":         # the pressure follows the surface normal
        return {"jet.follower": True}
    raise KeyError(kind)


def apply_unknown(u, unk: dict):
    """The measurement-side causes on a solved curve u(T) (the scene-side ones are in u)."""
    k, p = unk["kind"], unk
    if k in ("pulse", "breathing"):
        return u + p["amp_um"] * 1e-6 * np.sin(2 * np.pi * p["f_hz"] * T + p["phase"])
    if k == "sensor_gain":
        return u * p["gain"]
    if k == "trigger_delay":
        return np.interp(T - p["delay_s"], T, u, left=0.0)
    if k == "zero_offset":
        return u + p["offset_um"] * 1e-6
    return u


def draw_trials(n: int, n_pairs: int, rng, n_unknown: int = 0) -> list[dict]:
    trials = []
    for i in range(n):
        kind = "none" if i % 9 == 8 else KINDS[rng.integers(len(KINDS))]
        effects = [] if kind == "none" else [{"kind": kind, **hidden_effect(kind, rng)}]
        trials.append(dict(id=i, kinds=[kind] if effects else [], effects=effects))
    for j in range(n_pairs):
        a, b = rng.choice(len(KINDS), 2, replace=False)
        ks = [KINDS[a], KINDS[b]]
        trials.append(dict(id=n + j, kinds=ks,
                           effects=[{"kind": k, **hidden_effect(k, rng)} for k in ks]))
    for j in range(n_unknown):
        kind = UNKNOWN[j % len(UNKNOWN)] if n_unknown >= len(UNKNOWN) else \
            UNKNOWN[rng.integers(len(UNKNOWN))]
        unk = {"kind": kind, **hidden_unknown(kind, rng)}
        trials.append(dict(id=n + n_pairs + j, kinds=[f"unknown:{kind}"], effects=[],
                           unknown=unk,
                           overrides={k: v for k, v in unk.items() if k.startswith("jet.")}))
    for t in trials:
        t["noise_um"] = float(10.0 ** rng.uniform(*np.log10(NOISE_UM)))
        t["seed"] = int(rng.integers(1 << 30))
        # AR(1) noise only when asked for: white-noise draws of a seed stay as they were
        t["noise_corr"] = float(rng.uniform(*NOISE_CORR)) if NOISE_CORR[1] > 0 else 0.0
        t["spikes"] = draw_spikes(t) if SPIKES[1] > 0 else []
    return trials


def draw_spikes(trial) -> list:
    """Isolated laser spikes (speckle, a hair): a count uniform in --spikes, each 1-3 samples
    of +-15..40x the trial's noise, at least 10 samples apart, anywhere in the record. Drawn
    from the trial's own seed, so the other draws of a seed stay as they were."""
    rng = np.random.default_rng(trial["seed"] + 7)
    n = int(rng.integers(SPIKES[0], SPIKES[1] + 1))
    at = []
    while len(at) < n:
        i = int(rng.integers(5, len(T) - 8))
        if all(abs(i - j) >= 10 for j in at):
            at.append(i)
    return [(i, int(rng.integers(1, 4)),
             float(rng.choice([-1.0, 1.0]) * rng.uniform(15.0, 60.0) * trial["noise_um"] * 1e-6))
            for i in sorted(at)]


def spiked(u, trial):
    out = u.copy()
    for i, n, a in trial.get("spikes", []):
        out[i:i + n] += a
    return out


def measurement(u, trial) -> Measurement:
    return Measurement(f"trial_{trial['id']}", "<synthetic>", T.copy(),
                       spiked(synth_noise(u, T, trial["noise_um"], 0.0, trial["seed"],
                                          corr=trial.get("noise_corr", 0.0)), trial),
                       protocol=Protocol(RAMP, DWELL, RETURN, 20.0))


def spike_score(m, trial) -> str:
    """'found/injected' spike samples left out by the screening, and '+k' samples wrongly
    taken for spikes (none is right on a clean record)."""
    from taichi_skin.spikes import screen_spikes
    flagged = {round(float(t), 6) for t in screen_spikes(m, drop=False).spikes["time_s"]}
    true = {round(float(T[i + k]), 6) for i, n, _ in trial.get("spikes", []) for k in range(n)}
    extra = len(flagged - true)
    return f"{len(flagged & true)}/{len(true)}" + (f"+{extra}" if extra else "")


def score_single(trial, ana, v, confs) -> dict:
    noise = ana.noise_m
    rel = ana.rmse_lin_m / max(noise, trial["noise_um"] * 1e-6)
    hidden = trial["kinds"][0] if trial["kinds"] else None
    named = [v.winner] + list(v.alternatives) if v.code == "missing_physics" else []
    win = next((c for c in confs if c.kind == hidden and c.ok), None)
    # against the noise as drawn too: the white-noise estimate undercounts correlated noise
    reached = win is not None and win.rmse_m <= dg.NOISE_REACHED * max(
        noise, trial["noise_um"] * 1e-6)
    if hidden is None:
        outcome = "ok" if v.code == "no_effect_needed" else "false claim"
    elif hidden in named and reached:
        outcome = "found, strict" if v.winner == hidden else "found"
    elif hidden in named:
        outcome = "named, refit above the noise"
    elif named:
        outcome = "false claim"
    elif rel >= MUST_FIND:
        outcome = "missed"
    else:
        outcome = "ok (absorbed)" if v.code == "no_effect_needed" else "weak"
    return dict(rel=rel, code=v.code, winner=v.winner or "-",
                alternatives="+".join(v.alternatives) or "-", outcome=outcome,
                refit_over_noise=(win.rmse_m / noise) if win else float("nan"),
                top=ana.ranking[0].kind, noise_est_um=noise * 1e6)


def score_unknown(trial, ana, v, confs) -> dict:
    """A cause outside the catalogue: "no effect needed" (absorbed) and "unexplained" are
    right; a named effect whose refit reaches the noise is a look-alike (the data cannot
    tell); one whose refit does not is acceptable only when the verdict says it explains
    the misfit in part (complete False), else a false claim."""
    noise = ana.noise_m
    win = next((c for c in confs if c.kind == v.winner and c.ok), None)
    if v.code == "no_effect_needed":
        outcome = "ok (absorbed)"
    elif v.code == "unexplained":
        outcome = "ok (unexplained)"
    elif win is not None and win.rmse_m <= dg.NOISE_REACHED * max(
            noise, trial["noise_um"] * 1e-6):
        outcome = "look-alike"
    elif v.complete is False:
        outcome = "named, said partial"
    else:
        outcome = "false claim"
    per = [p for p in (v.periodic or []) if p]
    if not per and "periodic part at" in v.text:
        per = [True]
    return dict(rel=ana.rmse_lin_m / max(noise, trial["noise_um"] * 1e-6), code=v.code,
                winner=v.winner or "-",
                alternatives="+".join(v.alternatives) or "-",
                outcome=outcome + (", periodic found" if per else ""),
                refit_over_noise=(win.rmse_m / noise) if win else float("nan"),
                top=ana.ranking[0].kind, noise_est_um=noise * 1e6)


def score_pair(trial, res) -> dict:
    """Two effects hidden: both named with the ladder at the noise, or one named and the
    ladder at the noise (the other absorbed by the fit), or a false claim, or missed."""
    gone = {r.replaces for r in res if getattr(r, "replaces", None)}   # stepwise revision
    found = [r.winner for r in res if r.code == "missing_physics" and r.winner not in gone]
    last = res[-1].ladder[-1][1] if res[-1].ladder else float("nan")
    noise = res[0].analysis.noise_m
    at_noise = last <= dg.NOISE_REACHED * max(noise, trial["noise_um"] * 1e-6)
    outcome = ("found, strict" if set(trial["kinds"]) <= set(found) and at_noise else
               "false claim" if set(found) - set(trial["kinds"]) else
               "found one, the other absorbed" if found and at_noise else "missed")
    return dict(rel=res[0].analysis.rmse_lin_m / max(noise, trial["noise_um"] * 1e-6),
                code=res[-1].code,
                winner="+".join(found) or "-", alternatives="-", outcome=outcome,
                refit_over_noise=last / noise, top=res[0].analysis.ranking[0].kind,
                noise_est_um=noise * 1e6)


def run_pair(scene, trial, u, tmp: Path) -> dict:
    return score_pair(trial, dg.diagnose_loop(
        scene, [measurement(u, trial)], FREE, rounds=2, fit_base=False,
        options=dg.DiagnoseOptions(confirm_mode="linear", floor=False),
        out=tmp / f"pair_{trial['id']}"))


def run_full(scene, trial, u, confirm_mode: str, tmp: Path, quiet=True) -> dict:
    """The user's pipeline: fit the base (fit.fit), then diagnose (one round, or two for a
    pair) with the confirmation mode of the CLI."""
    from taichi_skin.fit import FitOptions, fit
    from taichi_skin.scene_overrides import apply_overrides
    m = measurement(u, trial)
    spikes = spike_score(m, trial)
    fr = fit(scene, [m], FREE, options=FitOptions(max_iter=12))
    fitted = apply_overrides(scene, fr.overrides)
    opts = dg.DiagnoseOptions(confirm_mode=confirm_mode, floor=False, quiet=quiet)
    if len(trial["kinds"]) > 1:
        return dict(score_pair(trial, dg.diagnose_loop(
            fitted, [m], FREE, rounds=2, fit_base=False, options=opts,
            out=tmp / f"trial_{trial['id']}")), spikes=spikes)
    res = dg.diagnose(fitted, [m], FREE, options=opts, out=tmp / f"trial_{trial['id']}")
    score = score_unknown if trial.get("unknown") else score_single
    return dict(score(trial, res.analysis, dg.verdict(res.analysis, res.confirmations),
                      res.confirmations), spikes=spikes)


def summary(rows, wall_s) -> str:
    unknown = [r for r in rows if r["kinds"].startswith("unknown:")]
    single = [r for r in rows if len(r["kinds"].split("+")) == 1 and r not in unknown]
    pairs = [r for r in rows if "+" in r["kinds"]]
    def count(rs, pred): return sum(1 for r in rs if pred(r))  # noqa: E704
    must = [r for r in single if r["kinds"] != "none" and r["rel"] >= MUST_FIND]
    lines = ["# Blind trials of the diagnosis", "",
             f"Written by `python studies/blind_trials.py` ({len(rows)} trials, {wall_s:.0f} s).",
             "",
             f"- must-find singles (linearised base RMSE >= {MUST_FIND:g}x noise): "
             f"{count(must, lambda r: r['outcome'].startswith('found'))}/{len(must)} found "
             f"({count(must, lambda r: r['outcome'] == 'found, strict')} as the winner)",
             f"- smaller singles: {count(single, lambda r: r['kinds'] != 'none' and r['rel'] < MUST_FIND)}"
             f" ({count(single, lambda r: r['kinds'] != 'none' and r['rel'] < MUST_FIND and r['outcome'].startswith('found'))} found)",
             f"- controls: {count(single, lambda r: r['kinds'] == 'none' and r['outcome'] == 'ok')}"
             f"/{count(single, lambda r: r['kinds'] == 'none')} 'no effect needed'",
             f"- pairs: {count(pairs, lambda r: r['outcome'] == 'found, strict')}/{len(pairs)} "
             "both found in two rounds",
             f"- causes outside the catalogue: {len(unknown)}: "
             + ", ".join(f"{count(unknown, lambda r, o=o: r['outcome'].startswith(o))} {o}"
                         for o in ("ok (absorbed)", "ok (unexplained)", "look-alike",
                                   "named, said partial", "false claim"))
             + f"; periodic part found in {count(unknown, lambda r: 'periodic' in r['outcome'])}"
             f" of {count(unknown, lambda r: r['kinds'] in ('unknown:pulse', 'unknown:breathing'))}"
             " pulse/breathing trials",
             f"- false claims (another effect named): {count(rows, lambda r: r['outcome'].startswith('false claim'))}",
             "", "| id | hidden | parameters | noise um (est) | effect/noise | base/noise | verdict | winner "
             "(alternatives) | refit/noise | outcome |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        corr = f", lag-1 {r['noise_corr']:.2f}" if r.get("noise_corr") else ""
        corr += f", spikes {r['spikes']}" if r.get("spikes", "0/0") != "0/0" else ""
        lines.append(f"| {r['id']} | {r['kinds']} | {r['params']} | {r['noise_um']:.2f} "
                     f"({r['noise_est_um']:.2f}{corr}) | {r['raw_over_noise']:.1f} | {r['rel']:.1f} | {r['code']} | "
                     f"{r['winner']} ({r['alternatives']}) | {r['refit_over_noise']:.2f} | "
                     f"{r['outcome']} |")
    return "\n".join(lines) + "\n"


def write(rows, wall_s):
    OUT.mkdir(parents=True, exist_ok=True)
    with (OUT / "trials.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (OUT / "summary.md").write_text(summary(rows, wall_s))


def main():
    global SIZE, NOISE_UM, NOISE_CORR, SPIKES, OUT
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=40, help="single-effect trials and controls")
    ap.add_argument("--pairs", type=int, default=4, help="trials with two effects hidden")
    ap.add_argument("--unknown", type=int, default=0,
                    help="trials with a cause outside the catalogue (pulse, breathing, sensor "
                         "gain, trigger delay, zero offset, jet width, follower load)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--lattice", default="tiny")
    ap.add_argument("--pipeline", default="linear", choices=("linear", "full"),
                    help="linear: diagnosed at the true base, all trials on shared solves "
                         "(cheap); full: each trial fitted (fit.fit) and diagnosed like the CLI")
    ap.add_argument("--confirm", default="auto", choices=("auto", "fit", "linear"),
                    help="confirmation mode of the full pipeline")
    ap.add_argument("--noise-um", type=float, nargs=2, default=(0.2, 2.0))
    ap.add_argument("--noise-corr", type=float, nargs=2, default=(0.0, 0.0),
                    help="range of the noise's lag-1 correlation (AR(1), uniform; 0 0: white)")
    ap.add_argument("--spikes", type=int, nargs=2, default=(0, 0),
                    help="range of the number of isolated laser spikes per trial (uniform; "
                         "each 1-3 samples of 15-60x the noise; 0 0: none)")
    ap.add_argument("--size", type=float, nargs=2, default=(0.2, 5.0),
                    help="range of the factor on the tests' effect sizes (log-uniform)")
    ap.add_argument("--only", type=int, nargs="+", help="run these trial ids of the draw")
    ap.add_argument("--verbose", action="store_true",
                    help="the full pipeline's diagnosis stages and refits as they run")
    ap.add_argument("--out", type=Path, default=OUT, help=f"folder (default {OUT})")
    args = ap.parse_args()
    for key, n in (("--trials", args.trials), ("--pairs", args.pairs),
                   ("--unknown", args.unknown)):
        if n < 0:
            ap.error(f"{key} {n}: allowed a count >= 0")
    if args.trials + args.pairs + args.unknown == 0:
        ap.error("--trials, --pairs and --unknown are all 0: nothing to run (the last "
                 "summary is kept)")
    for key, (lo, hi) in (("--noise-um", args.noise_um), ("--size", args.size)):
        if not 0 < lo <= hi:
            ap.error(f"{key} {lo:g} {hi:g}: allowed two values 0 < low <= high")
    if not 0 <= args.noise_corr[0] <= args.noise_corr[1] < 1:
        ap.error(f"--noise-corr {args.noise_corr[0]:g} {args.noise_corr[1]:g}: allowed two "
                 "values 0 <= low <= high < 1")
    SIZE, NOISE_UM, OUT = tuple(args.size), tuple(args.noise_um), args.out
    NOISE_CORR = tuple(args.noise_corr)
    if not 0 <= args.spikes[0] <= args.spikes[1] <= 40:
        ap.error(f"--spikes {args.spikes[0]} {args.spikes[1]}: allowed two counts "
                 "0 <= low <= high <= 40")
    SPIKES = tuple(args.spikes)
    t0 = time.time()
    rng = np.random.default_rng(args.seed)
    trials = draw_trials(args.trials, args.pairs, rng, args.unknown)
    if args.only:
        trials = [t for t in trials if t["id"] in args.only]
        if not trials:
            ap.error(f"--only {args.only}: no such trial; allowed ids "
                     f"0..{args.trials + args.pairs + args.unknown - 1}")
    scene = taichi_skin.load_scene(YOUNG, {**SHORT, "lattice.preset": args.lattice})
    template = Measurement("template", "<template>", T.copy(), np.zeros_like(T),
                           protocol=Protocol(RAMP, DWELL, RETURN, 20.0))
    print(f"solving the base, its fingerprints and {len(trials)} truths ...", flush=True)
    fp = dg.fingerprints(scene, [template], FREE,
                         extra_members=[{"effects": t["effects"], **t.get("overrides", {})}
                                        for t in trials])
    truths = [apply_unknown(r.deflection_at(T), t["unknown"])
              if t.get("unknown") else r.deflection_at(T)
              for t, r in zip(trials, fp.extra[0])]
    bad = [t["id"] for t, r in zip(trials, fp.extra[0]) if r.status != "ok"]
    if bad:
        print(f"trials {bad}: the truth did not solve; left out", flush=True)
    singles = [i for i, t in enumerate(trials) if len(t["effects"]) <= 1
               and t["id"] not in bad and args.pipeline == "linear"]
    anas = {i: dg.analyse(fp, [measurement(truths[i], trials[i])]) for i in singles}
    if singles:
        print(f"confirming {len(singles)} single trials ({time.time() - t0:.0f} s so far)",
              flush=True)
    linear = dg.DiagnoseOptions(confirm_mode="linear")
    confs = dict(zip(singles, dg.confirm(fp, [anas[i] for i in singles], linear))) \
        if singles else {}
    rows = []
    for i, t in enumerate(trials):
        if t["id"] in bad:
            continue
        if i in anas:
            score = score_unknown if t.get("unknown") else score_single
            s = score(t, anas[i], dg.verdict(anas[i], confs[i]), confs[i])
        elif args.pipeline == "full":
            s = run_full(scene, t, truths[i], args.confirm, OUT / "full", not args.verbose)
        else:
            print(f"pair trial {t['id']}: {'+'.join(t['kinds'])} ...", flush=True)
            s = run_pair(scene, t, truths[i], OUT / "pairs")
        raw = float(np.sqrt(np.mean((truths[i] - fp.base[0]) ** 2)))   # the effect's own size
        shown = t["effects"] + ([t["unknown"]] if t.get("unknown") else [])
        rows.append(dict(id=t["id"], kinds="+".join(t["kinds"]) or "none",
                         params="; ".join(", ".join(f"{k}={v:.3g}" for k, v in e.items()
                                                    if k != "kind") for e in shown) or "-",
                         noise_um=t["noise_um"], noise_corr=t["noise_corr"],
                         raw_over_noise=raw / (t["noise_um"] * 1e-6),
                         **s))
        print(f"  {rows[-1]['id']:3d} {rows[-1]['kinds']:36s} base/noise {s['rel']:6.1f} "
              f"{s['code']:17s} {s['winner']:20s} {s['outcome']}", flush=True)
        write(rows, time.time() - t0)          # after every trial: a long run keeps its part
    print((OUT / "summary.md").read_text().split("\n| id")[0])
    print(f"wrote {OUT / 'summary.md'}")


if __name__ == "__main__":
    main()

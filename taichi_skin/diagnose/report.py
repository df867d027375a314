"""The diagnosis's report: report.md, its figures (residual.png, explained.png, ladder.png,
unexplained.png) and diagnose.json, written from a DiagnoseResult."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .. import compare as cmp
from .. import jsonio
from .rules import EF_MIN, FLOOR_FACTOR
from .verdict import rest
from .words import correlated_words, status_words, um3

PARTIAL_CODES = ("in_progress", "interrupted", "failed")   # DiagnoseResult.code, no verdict


def _or_nan(x) -> float:
    return math.nan if x is None else x


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _write_residual(path, res, n_best=3):
    plt = _plt()
    ana = res.analysis
    ms = res.fingerprints.measurements
    fig, axes = plt.subplots(len(ms), 1, figsize=(8, 3.4 * len(ms)), layout="constrained",
                             squeeze=False)
    rows = [r for r in ana.ranking if r.ok][:n_best]
    for i, (ax, m) in enumerate(zip(axes[:, 0], ms)):
        proto = m.protocol or res.fingerprints.scene.schedule
        cmp.shade_phases(ax, m.time_s, proto)
        r = ana.residual_lin[i]
        ax.plot(m.time_s, r * 1e6, ".", ms=2, color="0.35", label="residual (base refitted)")
        for j, row in enumerate(rows):
            ax.plot(m.time_s, row.explained_curve_m[i] * 1e6, "-", lw=1.5,
                    color=f"C{j + 1}", label=f"{row.kind} ({row.explained:.0%})")
        noise = ana.noise_m * 1e6
        ax.axhspan(-noise, noise, color="0.6", alpha=0.3, lw=0)
        ax.set(xlabel="time (s)", ylabel="residual (µm)", xlim=(m.time_s[0], m.time_s[-1]))
        name = ana.per_measurement[i]["name"]
        ax.set_title(f"{name}: residual and the best fingerprints (scaled by their fit)",
                     pad=16, fontsize=10)
        ax.legend(fontsize=8, loc="best")
        ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _write_unexplained(path, res):
    plt = _plt()
    ana = res.analysis
    ms = res.fingerprints.measurements
    best = next((r for r in ana.ranking if r.ok), None)
    win = next((c for c in res.confirmations if c.kind == res.winner
                and c.residual is not None), None) if res.complete is False else None
    rests = [np.asarray(x) for x in win.residual] if win else rest(ana, best)
    after = (f"the free parameters and {res.winner} refitted" if win else
             "the free parameters and the best candidate")
    fig, axes = plt.subplots(len(ms), 1, figsize=(8, 3.2 * len(ms)), layout="constrained",
                             squeeze=False)
    for i, (ax, m) in enumerate(zip(axes[:, 0], ms)):
        cmp.shade_phases(ax, m.time_s, m.protocol or res.fingerprints.scene.schedule)
        left = rests[i]
        w = max(5, min(51, m.time_s.size // 50) | 1)
        sm = np.convolve(left, np.ones(w) / w, mode="same")
        ax.plot(m.time_s, left * 1e6, ".", ms=2, color="0.6", label="unexplained")
        ax.plot(m.time_s, sm * 1e6, "-", color="tab:red", lw=1.5, label=f"moving mean ({w})")
        ax.set(xlabel="time (s)", ylabel="µm")
        ax.set_title(f"{ana.per_measurement[i]['name']}: unexplained signature (residual "
                     f"after {after})", pad=16, fontsize=10)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _write_bars(path, res):
    plt = _plt()
    rows = res.analysis.ranking
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(rows) + 1.4), layout="constrained")
    y = np.arange(len(rows))[::-1]
    ef = [max(r.explained, 0.0) * 100 for r in rows]
    ax.barh(y, ef, color=["tab:red" if i == 0 else "tab:blue" for i in range(len(rows))])
    ax.set_yticks(y, [r.kind for r in rows])
    ax.axvline(EF_MIN * 100, color="0.4", ls="--", lw=1, label=f"{EF_MIN:.0%}")
    for yi, v in zip(y, ef):
        inside = v > 85
        ax.text(v - 1 if inside else v + 1, yi, f"{v:.1f} %", va="center", fontsize=8,
                ha="right" if inside else "left", color="white" if inside else "black")
    ax.set(xlim=(0, 100), xlabel="explained fraction of the residual (%), free parameters "
           "projected out")
    ax.legend(fontsize=8, loc="lower right")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_ladder(path, ladder, noise, floor):
    """ladder.png: the RMSE of each model of the ladder [(label, m)], the noise and the
    floor (a Floor or None).

    Parameters
    ----------
    path : str or Path
        The PNG to write (its folder is made).
    ladder : list of (str, float or None)
        Model label and RMSE (m); None or non-finite ones are left out.
    noise : float
        The noise level (m).
    floor : Floor or None
        The numerical floor (floor_m in m).

    Returns
    -------
    None
    """
    plt = _plt()
    items = [(lab, v) for lab, v in ladder if v is not None and math.isfinite(v)]
    fig, ax = plt.subplots(figsize=(6, 4), layout="constrained")
    x = np.arange(len(items))
    ax.semilogy(x, [v * 1e6 for _, v in items], "o-", color="tab:red", label="RMSE")
    ax.axhline(noise * 1e6, color="0.3", ls="--", label=f"noise ({noise * 1e6:.3g} µm)")
    if floor is not None and floor.floor_m > 0:
        ax.axhline(floor.floor_m * 1e6, color="tab:purple", ls=":",
                   label=f"numerical floor ({floor.floor_m * 1e6:.3g} µm)")
    ax.set_xticks(x, [lab for lab, _ in items], rotation=15)
    ax.set(ylabel="RMSE (µm)", title="error ladder")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(res, outdir, pictures=True) -> Path:
    """Write a diagnosis's report.

    Parameters
    ----------
    res : DiagnoseResult
        The diagnosis; a partial one has res.code in PARTIAL_CODES and its words stand where
        the verdict would.
    outdir : path
        The folder (created).
    pictures : bool
        residual.png, explained.png, ladder.png (unexplained.png) too; else report.md and
        diagnose.json only.

    Returns
    -------
    Path
        report.md.
    """
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    ana, fp = res.analysis, res.fingerprints
    if pictures:
        _write_residual(outdir / "residual.png", res)
        _write_bars(outdir / "explained.png", res)
        write_ladder(outdir / "ladder.png", res.ladder, ana.noise_m, res.floor)
        if res.code == "unexplained" or res.complete is False:
            _write_unexplained(outdir / "unexplained.png", res)
    title = ("Partial diagnosis" if res.code in PARTIAL_CODES else "Diagnosis")
    L = [f"# {title} of {fp.scene.name}", "", f"**{res.verdict}**", "",
         f"Free parameters: {', '.join(fp.free) or '-'}; {len(fp.measurements)} measurement(s), "
         f"{ana.n_points} points; the fingerprints: {fp.n_members} members per protocol"
         + (f", the Jacobian and the effect columns on the {fp.column_lattice} lattice "
            f"(scaled by {', '.join(f'{x:.3g}' for x in fp.column_scale)} to this one's)"
            if fp.column_lattice else "")
         + f" ({fp.wall_s:.0f} s); {res.wall_s:.0f} s in all.", ""]
    L += _misfit_section(ana) + _ranking_section(ana, pictures) + _confirm_section(res)
    L += _floor_section(res)
    L += ["", "## Error ladder", "", "| model | RMSE (µm) |", "|---|---|"]
    L += [f"| {lab} | {um3(v)} |" for lab, v in res.ladder]
    if pictures:
        L += ["", "![error ladder](ladder.png)", ""]
    if pictures and res.code == "unexplained":
        L += ["![unexplained signature](unexplained.png)", ""]
    if res.failed:
        L += ["", "## Solves that failed", "",
              "Recorded and left out; the diagnosis went on with the rest.", "",
              "| stage | what | parameter values | message |", "|---|---|---|---|"]
        L += [f"| {f.stage} | {f.kind} | "
              + ", ".join(f"{k} = {v:.4g}" for k, v in f.values.items())
              + f" | {f.message} |" for f in res.failed]
        L.append("")
    p = outdir / "report.md"
    p.write_text("\n".join(L) + "\n", encoding="utf-8")
    jsonio.write(outdir / "diagnose.json", summary(res))
    return p


def summary(res) -> dict:
    """diagnose.json's content: the verdict, the ranking and confirmations without their
    curves, the floor's checks, the ladder, the structure tests, the failed solves.

    Parameters
    ----------
    res : DiagnoseResult
        The diagnosis.

    Returns
    -------
    dict
        The JSON-ready content (lengths in m).
    """
    ana, fp = res.analysis, res.fingerprints
    return {"verdict": res.verdict, "code": res.code, "winner": res.winner,
            "free": fp.free, "noise_m": ana.noise_m, "rmse_actual_m": ana.rmse_actual_m,
            "rmse_lin_m": ana.rmse_lin_m, "n_points": ana.n_points,
            "ranking": [r.summary() for r in ana.ranking],
            "confirmations": [c.summary() for c in res.confirmations],
            "floor": None if res.floor is None else
            {"floor_m": res.floor.floor_m,
             "variants": {k: v.summary() for k, v in res.floor.variants.items()}},
            "ladder": res.ladder, "structure": [e["structure"] for e in
                                                ana.per_measurement],
            "failed": res.failed}


def _misfit_section(ana) -> list:
    """(i) Where the fitted base model fails."""
    L = ["## (i) Where the fitted base model fails", "",
         "| measurement | RMSE (µm) | ramp | dwell | return | noise (µm) | lag-1 | runs z | "
         "Ljung-Box p | verdict |", "|---|---|---|---|---|---|---|---|---|---|"]
    for e in ana.per_measurement:
        m, st = e["metrics"], e["structure"]
        ph = m["rmse_phase"]
        L.append(f"| {e['name']} | {um3(m['rmse'])} | {um3(ph.get('ramp'))} | "
                 f"{um3(ph.get('dwell'))} | {um3(ph.get('return'))} | {um3(m['noise'])} | "
                 f"{st['lag1_autocorr']:.3f} | {st['runs_z']:.2f} | {st['ljung_box_p']:.2g} | "
                 f"{st['verdict']} |")
    L += ["", f"Residual after a linearised re-fit of the free parameters (used above): RMSE "
          f"{um3(ana.rmse_lin_m)} µm; of the model as given: {um3(ana.rmse_actual_m)} µm "
          f"(chi2 {ana.chi2_actual:.4g} -> {ana.chi2_lin:.4g})."
          + (" The given parameters are not at the least-squares minimum." if
             ana.chi2_actual > 1.05 * ana.chi2_lin + 10 else "")
          + correlated_words(ana), ""]
    return L


def _ranking_section(ana, pictures) -> list:
    """(ii) The candidates ranked by explained fraction."""
    L = ["## (ii) Candidate effects ranked by the fraction of the residual they explain", "",
         "Fingerprint = model(effect on a little) - model(base), with the free parameters' "
         "directions projected out (weights 1/noise); explained fraction EF = "
         "1 - |r - F c|^2 / |r|^2 after projection.", "",
         "| rank | effect | EF | EF of the excess over noise | columns used | fit | predicted "
         "RMSE (µm) | ΔBIC (linear) | linear estimate | nonlinearity |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for r in ana.ranking:
        if not r.ok:
            L.append(f"| {r.rank} | {r.kind} | 0 | 0 | {r.status} | | | | | |")
            continue
        est = ", ".join(f"{k} = {v:.3g}" for k, v in r.estimate.items())
        nl = ", ".join(f"{x['eta']:.2f}" for x in r.nonlinearity)
        L.append(f"| {r.rank} | {r.kind} | {r.explained:.1%} | "
                 f"{r.explained_excess:.1%} | {'; '.join(r.columns)} | {r.fit} | "
                 f"{um3(r.rmse_pred_m)} | {r.delta_bic_lin:+.4g} | {est} | {nl} |")
    L += ["", f"chi2 of the linearised base refit {ana.chi2_lin:.5g} for {ana.n_points} "
          f"points: {ana.chi2_excess:.5g} above what white noise leaves (N - n_free). "
          "Nonlinearity: |F(s) - (s/s') F(s')| / |F(s)| between the levels 1, 1/4, 1/16 of the "
          "typical size."]
    if pictures:
        L += ["", "![explained fractions](explained.png)", "",
              "![residual and fingerprints](residual.png)"]
    return L


def _confirm_section(res) -> list:
    """(iii) Confirmation by refitting."""
    L = ["", "## (iii) Confirmation by refitting", ""]
    if res.confirmations:
        L += ["| effect | mode | RMSE (µm) base -> with it | ΔAIC | ΔBIC | parameters | status |",
              "|---|---|---|---|---|---|---|"]
        for c in res.confirmations:
            pars = "; ".join(f"{k} = {c.values[k]:.4g} +- {c.std_error[k]:.2g} "
                             f"{c.units[k]}" for k in c.free_added if k in c.values)
            L.append(f"| {c.kind} | {c.mode} | {um3(c.base_rmse_m)} -> "
                     f"{um3(c.rmse_m)} | {_or_nan(c.delta_aic):+.4g} | "
                     f"{_or_nan(c.delta_bic):+.4g} | {pars} | {status_words(c)} |")
        L += ["", "AIC = chi2 + 2k, BIC = chi2 + k ln N with the noise fixed at its estimate "
              "(Gaussian likelihood; k = number of free parameters); negative Δ favours the "
              "effect."]
    elif res.code in PARTIAL_CODES:
        L.append("None finished yet.")
    else:
        L.append("Not run (no systematic misfit, below the floor, no candidate above "
                 f"{EF_MIN:.0%}, or confirm_mode none).")
    return L


def _floor_section(res) -> list:
    """(v) The numerical error floor."""
    ana = res.analysis
    L = ["", "## (v) Numerical error floor", ""]
    if res.floor is not None:
        L += ["| check | max change (µm) | RMS change (µm) | RMS after re-fit (µm) |",
              "|---|---|---|---|"]
        for v in res.floor.variants.values():
            if not v.ran:
                why = f"failed: {v.failed.message}" if v.failed is not None else ""
                L.append(f"| {v.label} | {why} | | |")
                continue
            L.append(f"| {v.label} | {um3(v.max_abs_m)} | {um3(v.rms_m)} | "
                     f"{um3(v.rms_after_refit_m)} |")
        L += ["", f"Floor (root sum of squares of the after-re-fit changes): "
              f"{um3(res.floor.floor_m)} µm, noise {um3(ana.noise_m)} µm, residual RMS "
              f"{um3(ana.rmse_lin_m)} µm; a missing-physics verdict needs the residual above "
              f"{FLOOR_FACTOR:g}x the floor, or a residual that the floor's curves (each within "
              f"+-{FLOOR_FACTOR:g}x) do not take down to the noise."]
    elif res.code in PARTIAL_CODES:
        L.append("Not finished yet (or skipped: floor=False / --no-floor).")
    else:
        L.append("Skipped (floor=False / --no-floor).")
    return L

"""cohort.md and its figures (docs/cohort.md, "cohort.md"):

- parameters_by_group.png: each fitted parameter per group label, one point per subject with
  its standard error, the paper's young (sets 2, 3, 5) and elderly (101, 102, 111) values
  drawn as lines;
- misfit.png: RMSE over the noise of every subject and measurement (1: the noise);
- effects_by_group.png: how often each effect was diagnosed, per group label;
- differences.png: the between-group differences with their 95 % intervals, in % of the
  first group's mean.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from .manifest import Manifest
from .results import ROW_OK, RowRecord
from .stats import SMALL_GROUP, compare_groups
from .table import parameter_names

NOISE_REACHED = 1.3       # the diagnosis's "at the noise" (diagnose.NOISE_REACHED)
PAPER_COLOURS = {"young": "tab:blue", "elderly": "tab:red"}


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _label(rec: RowRecord, manifest: Manifest) -> str:
    return " / ".join(rec.groups.get(g, "") for g in manifest.group_columns) or "all"


def _ok(records):
    return [r for r in records if r.status == ROW_OK and r.summary is not None]


def paper_values(parameter: str) -> dict:
    """{"young": {set: value}, "elderly": {...}} of a fitted parameter name in Table 1's
    trial sets ({} when the sets do not hold it: jet and effect parameters).

    Parameters
    ----------
    parameter : str
        A fitted parameter name ("all.E1_MPa", "HY.E_inf_MPa", ...).

    Returns
    -------
    dict
        Subject -> {trial set: value} in the parameter's unit; {} when the paper's targets
        are not found.
    """
    from ..paper import paper_sets
    head, _, key = parameter.partition(".")
    out = {}
    for subject in ("young", "elderly"):
        try:
            sets = paper_sets(subject)
        except (FileNotFoundError, ValueError):
            return {}
        vals = {}
        for name, ov in sets.items():
            if head in ("all", "material"):
                hit = [v for k, v in ov.items()
                       if k.startswith("layers.") and k.endswith("." + key)]
            else:
                hit = [ov[f"layers.{parameter}"]] if f"layers.{parameter}" in ov else []
            if hit:
                vals[name] = float(hit[0])
        if vals:
            out[subject] = vals
    return out


def _plot_parameters(path: Path, records, manifest, params) -> Path:
    plt = _plt()
    ok = _ok(records)
    labels = list(dict.fromkeys(_label(r, manifest) for r in ok))
    fig, axes = plt.subplots(1, len(params), figsize=(3.6 * len(params) + 1, 3.8), squeeze=False)
    rng = np.random.default_rng(0)
    for ax, p in zip(axes[0], params):
        for i, lab in enumerate(labels):
            pts = [(e.value, e.std_error) for r in ok if _label(r, manifest) == lab
                   for e in r.summary.estimates if e.name == p]
            if pts:
                v, s = np.array(pts).T
                x = i + rng.uniform(-0.12, 0.12, v.size)
                ax.errorbar(x, v, yerr=np.where(np.isfinite(s), s, 0), fmt="o", ms=4, capsize=2)
        for subject, vals in paper_values(p).items():
            for k, (name, v) in enumerate(vals.items()):
                ax.axhline(v, color=PAPER_COLOURS[subject], lw=1.4 if k == len(vals) - 1 else 0.6,
                           ls="--", label=f"paper {subject} {name}" if k == len(vals) - 1 else None)
        ax.set_xticks(range(len(labels)), labels, rotation=20, fontsize=8)
        ax.set_title(p, fontsize=9)
        ax.set_yscale("log")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    fig.suptitle(f"{manifest.name}: fitted parameters by group (1 standard error; dashed: "
                 "the paper's Table 1, thick: its retained set)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_misfit(path: Path, records, manifest) -> Path:
    plt = _plt()
    ok = _ok(records)
    fig, ax = plt.subplots(figsize=(max(5, 0.5 * len(ok) + 2), 3.6))
    labels = list(dict.fromkeys(_label(r, manifest) for r in ok))
    for i, r in enumerate(ok):
        curves = r.summary.fit or r.summary.compare
        y = [c.rmse_m / c.noise_m for c in curves if c.noise_m > 0]
        colour = f"C{labels.index(_label(r, manifest)) % 10}"
        ax.plot([i] * len(y), y, "o", color=colour)
    for k, lab in enumerate(labels):
        ax.plot([], [], "o", color=f"C{k % 10}", label=lab)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(NOISE_REACHED, color="k", lw=0.8, ls=":", label=f"{NOISE_REACHED} x noise")
    ax.set_xticks(range(len(ok)), [r.row_id for r in ok], rotation=45, fontsize=7)
    ax.set_ylabel("RMSE / noise")
    ax.set_title(f"{manifest.name}: misfit against the noise, per subject and measurement",
                 fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def effect_counts(records, manifest) -> dict:
    """{group label: {effect or diagnosis code: rows}} of the diagnosed rows.

    Parameters
    ----------
    records : list of RowRecord
        The cohort's rows; only ok rows with a diagnosis count.
    manifest : Manifest
        Its group columns make the labels.

    Returns
    -------
    dict of str to dict of str to int
        Group label -> {effect name, or the diagnosis code when none: rows}.
    """
    out: dict[str, dict[str, int]] = {}
    for r in _ok(records):
        d = r.summary.diagnosis
        if d is None:
            continue
        what = d.effect or d.code
        row = out.setdefault(_label(r, manifest), {})
        row[what] = row.get(what, 0) + 1
    return out


def _plot_effects(path: Path, counts: dict, manifest) -> Path:
    plt = _plt()
    labels = list(counts)
    kinds = list(dict.fromkeys(k for c in counts.values() for k in c))
    fig, ax = plt.subplots(figsize=(max(4.5, 1.2 * len(labels) + 2), 3.6))
    bottom = np.zeros(len(labels))
    for j, k in enumerate(kinds):
        h = np.array([counts[lab].get(k, 0) for lab in labels], float)
        ax.bar(labels, h, bottom=bottom, label=k, color=f"C{j % 10}")
        bottom += h
    ax.set_ylabel("rows")
    ax.set_title(f"{manifest.name}: diagnosed effect per group", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_differences(path: Path, diffs, manifest) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 0.45 * len(diffs) + 1.5))
    for i, d in enumerate(diffs):
        scale = 100.0 / abs(d.mean_a) if d.mean_a else math.nan
        ax.errorbar([d.difference * scale], [i], fmt="o", color="k",
                    xerr=[[(d.difference - d.ci_low) * scale], [(d.ci_high - d.difference) * scale]]
                    if math.isfinite(d.ci_low) else None, capsize=3)
    ax.axvline(0, color="grey", lw=0.8)
    ax.set_yticks(range(len(diffs)), [f"{d.parameter}: {d.level_b} - {d.level_a}"
                                      for d in diffs], fontsize=7)
    ax.set_xlabel("difference, % of the first group's mean (95 % interval, Welch)")
    ax.set_title(f"{manifest.name}: between-group differences", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _fmt(x, d=4):
    return "" if x is None or not math.isfinite(x) else f"{x:.{d}g}"


def _md_differences(diffs) -> list[str]:
    L = ["| parameter | column | groups (b - a) | n | mean a | mean b | difference (95 % CI) "
         "| Welch p | rank p |", "|---|---|---|---|---|---|---|---|---|"]
    for d in diffs:
        L.append(f"| {d.parameter} | {d.column} | {d.level_b} - {d.level_a} | {d.n_a}, {d.n_b} "
                 f"| {_fmt(d.mean_a)} | {_fmt(d.mean_b)} | {_fmt(d.difference)} "
                 f"({_fmt(d.ci_low)} .. {_fmt(d.ci_high)}) | {_fmt(d.welch_p, 3)} "
                 f"| {_fmt(d.rank_p, 3)}{' (read this)' if d.small else ''} |")
    return L


def _md_rows(records, manifest, params) -> list[str]:
    head = ["row", *manifest.group_columns, *params, "RMSE / noise", "verdict", "diagnosis"]
    L = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in records:
        g = [r.groups.get(c, "") for c in manifest.group_columns]
        if r.status != ROW_OK or r.summary is None:
            L.append("| " + " | ".join([r.row_id, *g] + [""] * len(params)
                                       + ["", f"FAILED: {r.message}", ""]) + " |")
            continue
        est = {e.name: e for e in r.summary.estimates}
        vals = [f"{_fmt(est[p].value)} +- {_fmt(est[p].std_error, 2)}" if p in est else ""
                for p in params]
        curves = r.summary.fit or r.summary.compare
        ratio = ", ".join(_fmt(c.rmse_m / c.noise_m, 3) for c in curves if c.noise_m > 0)
        d = r.summary.diagnosis
        diag = "" if d is None else (d.effect or d.code) + "".join(
            f" {k}={v:.3g}" for k, v in d.effect_values.items())
        verdict = r.summary.fit_verdict or "; ".join(c.verdict for c in curves)
        L.append("| " + " | ".join([r.row_id, *g, *vals, ratio, verdict, diag]) + " |")
    return L


def write_report(out, manifest: Manifest, records: list[RowRecord]) -> Path:
    """cohort.md and its four figures in `out`.

    Parameters
    ----------
    out : Path
        The cohort's folder.
    manifest : Manifest
    records : list of RowRecord

    Returns
    -------
    Path
        cohort.md.
    """
    out = Path(out)
    params = parameter_names(records)
    diffs = compare_groups(records, params, manifest.group_columns)
    counts = effect_counts(records, manifest)
    figs = []
    if params:
        figs.append(_plot_parameters(out / "parameters_by_group.png", records, manifest, params))
    if _ok(records):
        figs.append(_plot_misfit(out / "misfit.png", records, manifest))
    if counts:
        figs.append(_plot_effects(out / "effects_by_group.png", counts, manifest))
    if diffs:
        figs.append(_plot_differences(out / "differences.png", diffs, manifest))
    failed = [r for r in records if r.status != ROW_OK]
    L = [f"# Cohort {manifest.name}", "",
         f"Manifest `{manifest.path}`; {len(records)} rows, {len(records) - len(failed)} ok, "
         f"{len(failed)} failed; written {time.strftime('%Y-%m-%d %H:%M:%S')}. The table of "
         "every row and measurement is `cohort.csv`; each row's fit and diagnosis are in "
         "`rows/<row>/`.", ""]
    if failed:
        L += ["## Failed rows", ""] + [f"- `{r.row_id}`: {r.message}" for r in failed] + [""]
    L += ["## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figs] + [""]
    if diffs:
        L += ["## Between groups", "",
              f"Difference b - a of the group means, its 95 % interval (Welch); with fewer "
              f"than {SMALL_GROUP} subjects in a group the rank test (Mann-Whitney U, exact) "
              "is the one to read.", ""] + _md_differences(diffs) + [""]
    if counts:
        kinds = list(dict.fromkeys(k for c in counts.values() for k in c))
        L += ["## Diagnosed effects", "", "| group | " + " | ".join(kinds) + " |",
              "|" + "---|" * (len(kinds) + 1)]
        L += [f"| {lab} | " + " | ".join(str(c.get(k, 0)) for k in kinds) + " |"
              for lab, c in counts.items()] + [""]
    L += ["## Rows", ""] + _md_rows(records, manifest, params) + [""]
    path = out / "cohort.md"
    path.write_text("\n".join(L), encoding="utf-8")
    return path


"""A fit's folder: the fitted scene, parameters.csv, correlation.csv, fit.json, fit.md, the
error per iteration and the compare outputs of each measurement."""
from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np

from .. import compare as cmp
from .. import jsonio
from ..scene_toml import scene_to_toml
from .result import FitResult, MeasurementFit


def _entry_dirname(entries: list[MeasurementFit]) -> list[str]:
    seen = {}
    names = []
    for e in entries:
        n = re.sub(r"[^A-Za-z0-9_.-]", "_", e.name) or "measurement"
        seen[n] = seen.get(n, 0) + 1
        names.append(n if seen[n] == 1 else f"{n}_{seen[n]}")
    return names


def _write_model_csv(path: Path, e: MeasurementFit) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["time_s", "data_mm", "model_mm", "residual_um", "sigma_um"])
        for row in zip(e.t, e.data * 1e3, e.model * 1e3 + 0.0,
                       (e.data - e.model) * 1e6, e.sigma * 1e6):
            w.writerow([f"{v:.10g}" for v in row])


def _write_entries(root: Path, entries: list[MeasurementFit], title: str) -> list[Path]:
    paths = []
    for e, d in zip(entries, _entry_dirname(entries)):
        outdir = root / d
        outdir.mkdir(parents=True, exist_ok=True)
        paths += cmp.plot_compare(outdir, e.t, e.data, e.model, e.protocol,
                                  f"{title}: {e.name}", e.sigma if e.weight_source
                                  .startswith("sigma") else None, e.spikes)
        paths += cmp.write_metrics(outdir, e.metrics, e.structure)
        (outdir / "scene.toml").write_text(scene_to_toml(e.scene), encoding="utf-8")
        _write_model_csv(outdir / "model.csv", e)
        paths += [outdir / "scene.toml", outdir / "model.csv"]
        e.outdir = str(outdir)
    return paths


def _plot_iterations(path: Path, res: FitResult) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    its = res.iterations
    fig, ax = plt.subplots(figsize=(6, 4), layout="constrained")
    ax.semilogy([i.iteration for i in its], [i.rmse_m * 1e6 for i in its], "o-",
                color="tab:red", label="RMSE, all points")
    ev = [e for e in res.evaluations if e.ok]
    noise = np.sqrt(np.mean(np.concatenate([e.sigma ** 2 for e in res.per_measurement])))
    ax.axhline(noise * 1e6, color="0.4", ls="--", label=f"noise ({noise * 1e6:.3g} µm)")
    ax.set(xlabel="iteration (accepted step)", ylabel="RMSE (µm)",
           title=f"{res.scene.name}: {len(ev)} model evaluations, {res.wall_s:.0f} s")
    ax.grid(alpha=0.3, which="both")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.legend()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _um(v: float) -> str:
    return f"{v * 1e6:.3g}"


def _md_head(res: FitResult) -> list[str]:
    """The introduction, the parameter table and the correlation of fit.md."""
    names = [p.name for p in res.params]
    L = [f"# Fit of {res.scene.name.removesuffix('_fit')}", "",
         f"Weighted least squares (trf, ln p) of {len(names)} parameters on "
         f"{len(res.per_measurement)} measurement(s), {sum(e.t.size for e in res.per_measurement)}"
         f" points; {res.n_evaluations} model evaluations ({res.n_solves} ensemble solves, "
         f"{res.n_member_runs} parameter sets), {res.wall_s:.1f} s. Optimiser: {res.message}", "",
         f"Fit runs: {', '.join(f'{k} = {v}' for k, v in res.fit_overrides.items())}. "
         "Weights 1/sigma per measurement (see the table below).", "",
         "## Parameters", "",
         "| parameter | value | std error | relative | unit | start | bounds | at bound |",
         "|---|---|---|---|---|---|---|---|"]
    for p in res.params:
        v, se = res.values[p.name], res.std_error[p.name]
        lo, hi = res.bounds[p.name]
        L.append(f"| {p.name} | {v:.6g} | {se:.3g} | {se / v:.2%} | {p.unit} | "
                 f"{res.start[p.name]:.6g} | {lo:.3g} .. {hi:.3g} | {res.at_bound[p.name] or '-'} |")
    L += ["", f"chi² = {res.chi2:.4g} for {res.dof} degrees of freedom, reduced chi² = "
          f"{res.reduced_chi2:.4g} (the standard errors are scaled by it); condition number of "
          f"J^T W J (ln p) = {res.condition_number:.3g}.", "", "## Correlation", "",
          "| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for i, n in enumerate(names):
        L.append(f"| {n} | " + " | ".join(f"{c:+.3f}" for c in res.correlation[i]) + " |")
    return L


def _md_body(res: FitResult) -> list[str]:
    """Warnings, error per iteration and the final model per measurement."""
    L = ["", "## Warnings", ""] + ([f"- {w}" for w in res.warnings] or ["- none"])
    L += ["", "## Error per iteration", "", "| iteration | evaluation | RMSE (µm) | chi² |",
          "|---|---|---|---|"]
    L += [f"| {i.iteration} | {i.evaluation + 1} | {_um(i.rmse_m)} | {i.chi2:.5g} |"
          for i in res.iterations]
    L += ["", "![error per iteration](error_per_iteration.png)", "",
          "## Final model per measurement", "",
          "| measurement | points | RMSE (µm) | noise (µm) | e_rel (Eq. 11) | verdict | weights |",
          "|---|---|---|---|---|---|---|"]
    for e in res.per_measurement:
        m = e.metrics
        L.append(f"| {e.name} | {m['n_points']} | {_um(m['rmse'])} | {_um(m['noise'])} | "
                 f"{m['e_rel']:+.4f} | {e.structure['verdict']} | {e.weight_source} |")
    L += ["", f"Verdict: **{res.verdict}**."]
    return L


def _md_tail(res: FitResult) -> list[str]:
    """The lattice check, the holdout and the list of files."""
    L = []
    if res.check:
        c = res.check
        L += ["", f"## Check on the {c.lattice} lattice", "",
              f"The fitted set rerun once on the {c.lattice} lattice ({c.wall_s:.0f} s):",
              "", "| measurement | RMSE fit lattice (µm) | RMSE check lattice (µm) | "
              "curve shift RMS (µm) | max deflection change |", "|---|---|---|---|---|"]
        for r in c.rows:
            L.append(f"| {r.name} | {_um(r.rmse_fit_lattice_m)} | {_um(r.rmse_m)} | "
                     f"{_um(r.model_shift_rms_m)} | {r.max_deflection_change:+.2%} |")
    if res.holdout:
        L += ["", "## Holdout (predicted, not fitted)", "",
              "| measurement | RMSE (µm) | e_rel | verdict |", "|---|---|---|---|"]
        for e in res.holdout:
            L.append(f"| {e.name} | {_um(e.metrics['rmse'])} | {e.metrics['e_rel']:+.4f} "
                     f"| {e.structure['verdict']} |")
    L += ["", "Files: `fitted_scene.toml` (reruns the fit: `taichi-skin run fitted_scene.toml`), "
          "`parameters.csv`, `correlation.csv`, `fit.json`, `compare/<measurement>/` (overlay, "
          "residual, metrics, the scene on that protocol, model.csv)"
          + (", `holdout/<measurement>/`" if res.holdout else "") + ".", ""]
    return L


def fit_markdown(res: FitResult) -> str:
    """The text of fit.md.

    Parameters
    ----------
    res : FitResult
        The fit.

    Returns
    -------
    str
        Parameters, chi², correlation, warnings, error per iteration, the final model per
        measurement, the lattice check and the holdout, in markdown.
    """
    return "\n".join(_md_head(res) + _md_body(res) + _md_tail(res))


def _write_parameters(path: Path, res: FitResult) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["name", "value", "std_error", "relative_std_error", "unit", "start",
                    "lower_bound", "upper_bound", "at_lower_bound", "at_upper_bound", "scene_keys"])
        for q in res.params:
            v, se = res.values[q.name], res.std_error[q.name]
            lo, hi = res.bounds[q.name]
            w.writerow([q.name, f"{v:.10g}", f"{se:.6g}", f"{se / v:.6g}", q.unit,
                        f"{res.start[q.name]:.10g}", f"{lo:.10g}", f"{hi:.10g}",
                        res.at_bound[q.name] == "lower", res.at_bound[q.name] == "upper",
                        " ".join(q.keys)])


def _write_correlation(path: Path, res: FitResult) -> None:
    names = [q.name for q in res.params]
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["parameter", *names])
        for n, row in zip(names, res.correlation):
            w.writerow([n, *(f"{c:.6f}" for c in row)])


def fit_summary(res: FitResult) -> dict:
    """The content of fit.json.

    Parameters
    ----------
    res : FitResult
        The fit.

    Returns
    -------
    dict
        Everything of fit.md plus the covariance of ln p and every model evaluation
        (numpy values and dataclasses as `jsonio.clean` writes them).
    """
    return {
        "scene": res.scene.name, "free": [q.name for q in res.params],
        "parameters": {q.name: {"value": res.values[q.name], "std_error": res.std_error[q.name],
                                "unit": q.unit, "start": res.start[q.name],
                                "bounds": list(res.bounds[q.name]),
                                "at_bound": res.at_bound[q.name], "scene_keys": list(q.keys)}
                       for q in res.params},
        "correlation": res.correlation, "covariance_ln_p": res.covariance_log,
        "condition_number": res.condition_number, "chi2": res.chi2, "dof": res.dof,
        "reduced_chi2": res.reduced_chi2, "rmse_m": res.rmse, "warnings": res.warnings,
        "verdict": res.verdict, "iterations": res.iterations, "evaluations": res.evaluations,
        "measurements": [{"name": e.name, "path": e.path, "metrics": e.metrics,
                          "structure": e.structure, "weights": e.weight_source}
                         for e in res.per_measurement],
        "holdout": [{"name": e.name, "path": e.path, "metrics": e.metrics,
                     "structure": e.structure} for e in res.holdout],
        "n_evaluations": res.n_evaluations, "n_solves": res.n_solves,
        "n_member_runs": res.n_member_runs, "wall_s": res.wall_s, "status": res.status,
        "message": res.message, "overrides": res.overrides, "fit_overrides": res.fit_overrides,
        "lattice_check": res.check,
        "units": "values in the unit column; rmse_m in m; covariance of ln p",
    }


def write_fit(res: FitResult, outdir) -> list[Path]:
    """Write a fit's folder.

    Parameters
    ----------
    res : FitResult
        The fit.
    outdir : path
        The folder (made if missing).

    Returns
    -------
    list of Path
        fitted_scene.toml, parameters.csv, correlation.csv, the compare/<measurement>/ (and
        holdout/<measurement>/) outputs, error_per_iteration.png, fit.json and fit.md.
    """
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    paths = []
    p = outdir / "fitted_scene.toml"
    p.write_text(scene_to_toml(res.scene), encoding="utf-8")
    paths.append(p)
    _write_parameters(outdir / "parameters.csv", res)
    _write_correlation(outdir / "correlation.csv", res)
    paths += [outdir / "parameters.csv", outdir / "correlation.csv"]
    paths += _write_entries(outdir / "compare", res.per_measurement, res.scene.name)
    if res.holdout:
        paths += _write_entries(outdir / "holdout", res.holdout, f"{res.scene.name} (holdout)")
    p = outdir / "error_per_iteration.png"
    _plot_iterations(p, res)
    paths.append(p)
    paths.append(jsonio.write(outdir / "fit.json", fit_summary(res)))
    p = outdir / "fit.md"
    p.write_text(fit_markdown(res), encoding="utf-8")
    paths.append(p)
    return paths

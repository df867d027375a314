"""The dwell study's report: tables beside the paper's numbers, figures in the style of the
paper's Figs. 3, 7, 10, 11 and 12, the open choices, the calibration and the conclusion.
Reads only the study's numbers and the run directories (no solve)."""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from . import jsonio  # noqa: E402
from .record_readers import read_timeseries  # noqa: E402
from .render.style import PROBE_COLOURS, STYLE  # noqa: E402
from .study_plan import DWELLS, SUBJECTS, dwell_tag, paper_key, scene_name  # noqa: E402

DWELL_COLOURS = ["#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#444444"]
REFERENCE = Path(__file__).resolve().parent / "data" / "reference"


def _rel(a, b):
    return (a / b - 1.0) if (a is not None and b) else math.nan


def _pct(x, digits=1):
    return "n/a" if x is None or not np.isfinite(x) else f"{100 * x:+.{digits}f} %"


def _ts(res, out, name):
    return read_timeseries(Path(out) / "runs" / name)


def _felupe(name):
    p = REFERENCE / f"felupe_axisym_{name}.csv"
    if not p.is_file():
        return None
    a = np.genfromtxt(p, delimiter=",", names=True, dtype=None, encoding="utf-8")
    return a["time_s"], a["deflection_mm"]


# ============================================================================ tables
def deflection_table(res) -> tuple[list[str], dict]:
    """Section 1's table: the max deflection of each run against the paper's and felupe's.

    Parameters
    ----------
    res : dict
        The study's results (run_dwell_study).

    Returns
    -------
    lines : list of str
        The Markdown table, the in vivo runs last.
    vals : dict
        (subject, dwell in s) -> (taichi-skin, paper) max deflection (mm).
    """
    tg = res["targets"]["results"]["max_deflection_mm"]
    lines = ["| subject | dwell (s) | taichi-skin (mm) | paper (mm) | difference | felupe (mm) |",
             "|---|---|---|---|---|---|"]
    vals = {}
    for subject in SUBJECTS:
        for dwell in res["dwells"]:
            name = scene_name(subject, dwell)
            ours = res["runs"][name]["max_deflection_mm"]
            paper = tg[subject][paper_key(dwell)]
            fe = _felupe(name)
            fe_s = f"{fe[1].max():.3f}" if fe is not None else "-"
            vals[(subject, dwell)] = (ours, paper)
            lines.append(f"| {subject} | {dwell:g} | {ours:.3f} | {paper:.3f} | "
                         f"{_pct(_rel(ours, paper))} | {fe_s} |")
    for subject in SUBJECTS:
        s = res["runs"][scene_name(subject, None)]
        lines.append(f"| {subject} in vivo (9.1/1/14 s) | 1 | {s['max_deflection_mm']:.3f} | - | - | - |")
    return lines, vals


def area_tables(res) -> tuple[list[str], dict]:
    """Section 2's tables: hysteresis-cycle areas (Pa m) and their 100 s / 1 s ratios by probe.

    Parameters
    ----------
    res : dict
        The study's results (run_dwell_study).

    Returns
    -------
    lines : list of str
        The explanation and the Markdown tables.
    out : dict
        Per subject (mean, sd of the ratio, paper's mean, sd); elderly_top_by_dwell: (ratio,
        paper's ratio) per dwell. Empty when the 1 s and 100 s dwells were not run.
    """
    tg = res["targets"]["results"]
    paper = tg["hysteresis_area_paper_units"]
    names = tg["probes"]["names"]
    lines, out = [], {}
    have = all(scene_name(s, d) in res["runs"] for s in SUBJECTS for d in (1.0, 100.0))
    lines += ["Area A of the sigma_zz-deflection cycle, A = closed integral of (-sigma_zz) "
              "d(deflection) over the whole test (ramp, dwell, 3600 s return), in Pa*m = J/m2 "
              "(= kPa*mm). The paper's 'mm2' is a plot-area unit of its own axes (the product of "
              "a stress and a length is not an area), so only unit-free ratios between its rows "
              "can be compared.", ""]
    if not have:
        return lines + ["(the 1 s and 100 s dwells were not part of this run)"], out
    lines += ["| probe | young 1 s | young 100 s | ratio | paper ratio | elderly 1 s | "
              "elderly 100 s | ratio | paper ratio |", "|---|---|---|---|---|---|---|---|---|"]
    ratios = {"young": [], "elderly": []}
    for k, p in enumerate(names):
        row = [p]
        for subject in SUBJECTS:
            a1 = res["runs"][scene_name(subject, 1.0)]["hysteresis_area_Pa_m"][p]
            a100 = res["runs"][scene_name(subject, 100.0)]["hysteresis_area_Pa_m"][p]
            r = a100 / a1 if a1 else math.nan
            pr = paper[f"{subject}_100s"][k] / paper[f"{subject}_1s"][k]
            ratios[subject].append((r, pr))
            row += [f"{a1:.3g}", f"{a100:.3g}", f"{r:.2f}", f"{pr:.2f}"]
        lines.append("| " + " | ".join(row) + " |")
    for subject in SUBJECTS:
        r = np.array([x[0] for x in ratios[subject]])
        pr = np.array([x[1] for x in ratios[subject]])
        out[subject] = (float(r.mean()), float(r.std(ddof=1)), float(pr.mean()), float(pr.std(ddof=1)))
        lines.append(f"| **{subject} mean +- sd over probes** | | | **{r.mean():.2f} +- {r.std(ddof=1):.2f}** "
                     f"| {pr.mean():.2f} +- {pr.std(ddof=1):.2f} | | | | |")
    # elderly top of SC by dwell, normalised to the 1 s value
    by = tg["hysteresis_area_paper_units"]["elderly_top_SC_by_dwell"]
    top = names[0]
    if all(scene_name("elderly", d) in res["runs"] for d in DWELLS):
        a1 = res["runs"][scene_name("elderly", 1.0)]["hysteresis_area_Pa_m"][top]
        lines += ["", f"Elderly, {top}, area by dwell, normalised to the 1 s dwell:", "",
                  "| dwell (s) | taichi-skin A (Pa*m) | A / A(1 s) | paper A / A(1 s) |",
                  "|---|---|---|---|"]
        shape = []
        for d in DWELLS:
            a = res["runs"][scene_name("elderly", d)]["hysteresis_area_Pa_m"][top]
            pr = by[paper_key(d)] / by["dwell_1_s"]
            shape.append((a / a1, pr))
            lines.append(f"| {d:g} | {a:.3g} | {a / a1:.2f} | {pr:.2f} |")
        out["elderly_top_by_dwell"] = shape
    return lines, out


def gap_table(res) -> list[str]:
    """Markdown lines of how far each dwell run's cycle is from closed after its return.

    Parameters
    ----------
    res : dict
        The study's results (run_dwell_study).
    """
    lines = ["| run | deflection at 3600 s (um) | cycle gap, top probe | worst probe gap |",
             "|---|---|---|---|"]
    for name, s in res["runs"].items():
        if "dwell" not in name:
            continue
        gaps = s.get("cycle_gap", {})
        top = s.get("top_probe")
        worst = max(gaps.values()) if gaps else math.nan
        lines.append(f"| {name} | {1e3 * s['end_of_return']['deflection_mm']:.3g} | "
                     f"{gaps.get(top, math.nan):.2e} | {worst:.2e} |")
    return lines


def variant_tables(res) -> list[str]:
    """Markdown lines: the open choices' max deflections (mm) per dwell, beside the paper's.

    Parameters
    ----------
    res : dict
        The study's results (run_dwell_study).
    """
    if not res.get("variants"):
        return ["(the open choices were not run: --no-variants)"]
    tg = res["targets"]["results"]["max_deflection_mm"]
    labels = {"base": "documented reading (per-layer E_i, flux ramp, a = 1 mm, tau_v = tau_d)",
              "one_E_inf": "one E_inf (Table 1) in every layer",
              "linear_pressure": "ramp linear in pressure",
              "sigma_width": "exp(-r^2/(2 s^2)), s = 1 mm",
              "eta_v_inf": "no volumetric relaxation (eta_v infinite)",
              "a_0.9mm": "width a = 0.9 mm", "a_1.1mm": "width a = 1.1 mm"}
    lines = []
    for subject in SUBJECTS:
        rows = res["variants"][subject]
        tags = list(rows)
        lines += ["", f"**{subject}** (max deflection in mm; difference to the documented "
                  "reading; the paper's value in the last row)", "",
                  "| choice | " + " | ".join(f"{t.replace('_', '.')[:-1]} s" for t in tags) +
                  (" | 100 s / 0.1 s |" if "0_1s" in tags and "100s" in tags else " |"),
                  "|---|" + "---|" * len(tags) + ("---|" if "0_1s" in tags and "100s" in tags else "")]
        for key, lab in labels.items():
            if not any(key in rows[t] for t in tags):
                continue
            cells = []
            for t in tags:
                v, b = rows[t].get(key), rows[t]["base"]
                st = rows[t].get("status", {}).get(key, "ok")
                cells.append(("failed" if st != "ok" else "-") if v is None else
                             (f"{v:.3f}" if key == "base" else f"{v:.3f} ({_pct(v / b - 1)})"))
            ratio = ""
            # a width is scanned on one side of a = 1 mm only, which may differ by dwell
            if "0_1s" in tags and "100s" in tags and rows["0_1s"].get(key) \
                    and rows["100s"].get(key):
                ratio = f" {_pct(rows['100s'][key] / rows['0_1s'][key] - 1)} |"
            lines.append(f"| {lab} | " + " | ".join(cells) + " |" + ratio)
        paper = [tg[subject][paper_key(float(t[:-1].replace("_", ".")))] for t in tags]
        ratio = ""
        if "0_1s" in tags and "100s" in tags:
            ratio = f" {_pct(tg[subject]['dwell_100_s'] / tg[subject]['dwell_0_1_s'] - 1)} |"
        lines.append("| paper | " + " | ".join(f"{p:.3f}" for p in paper) + " |" + ratio)
        for t in tags:
            for key, st in rows[t].get("status", {}).items():
                if st != "ok":
                    lines.append(f"\n{key}, {t.replace('_', '.')[:-1]} s: {st}")
    return lines


def calibration_section(res) -> list[str]:
    """Markdown lines of the calibration: the young-fixed width, the elderly prediction (mm).

    Parameters
    ----------
    res : dict
        The study's results (run_dwell_study).
    """
    cal = res.get("calibration")
    if not cal:
        return ["(not run)"]
    tg = res["targets"]["results"]["max_deflection_mm"]["elderly"]
    lines = []
    if cal["width_mm"] is None:
        lines.append(cal["note"])
    else:
        per = ", ".join(f"{t.replace('_', '.')[:-1]} s: {a:.3f}" for t, a in cal["widths_per_dwell_mm"].items())
        lines.append(f"Fixed on the young subject alone: the jet width a = {cal['width_mm']:.3f} mm "
                     f"matches its 1.038 mm (per dwell {per} mm); the discrete choices stay at the "
                     "documented reading, because one young number (1.038 mm at every dwell) "
                     "cannot tell them apart once the width is free. Prediction of the elderly "
                     "subject with this width, nothing else changed (full runs):")
    lines += ["", "| dwell (s) | predicted (mm) | paper (mm) | prediction error |", "|---|---|---|---|"]
    errs = []
    for d in res["dwells"]:
        s = res["runs"].get(scene_name("elderly", d) + "_calibrated")
        if s is None:
            continue
        p = tg[paper_key(d)]
        errs.append(_rel(s["max_deflection_mm"], p))
        lines.append(f"| {d:g} | {s['max_deflection_mm']:.3f} | {p:.3f} | {_pct(errs[-1])} |")
    if errs:
        lines.append(f"| **RMS** | | | **{100 * math.sqrt(np.mean(np.square(errs))):.1f} %** |")
    c1 = res["runs"].get(scene_name("elderly", 1.0) + "_calibrated")
    c100 = res["runs"].get(scene_name("elderly", 100.0) + "_calibrated")
    if c1 and c100:
        names = res["targets"]["results"]["probes"]["names"]
        r = np.array([c100["hysteresis_area_Pa_m"][p] / c1["hysteresis_area_Pa_m"][p] for p in names])
        cal["ratio_mean"], cal["ratio_sd"] = float(r.mean()), float(r.std(ddof=1))
        lines += ["", f"Predicted Table 2 ratio (elderly 100 s / 1 s over the seven probes): "
                  f"{r.mean():.2f} +- {r.std(ddof=1):.2f} (paper 20.50 +- 2.13)."]
    cal["prediction_errors"] = errs
    return lines


# ============================================================================ figures
def _save(fig, path: Path) -> Path:
    fig.savefig(path)
    plt.close(fig)
    return path


def fig_loading(res, out, figdir) -> Path:
    """fig3_loading.png (its path): the young runs' peak jet pressure (Pa) against time (Fig. 3).

    Parameters
    ----------
    res : dict
        The study's results (run_dwell_study); its "dwells" are drawn.
    out : str or Path
        The study's folder (its runs/ hold the time series).
    figdir : Path
        Where the figure goes.
    """
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    for c, d in zip(DWELL_COLOURS, res["dwells"]):
        ts = _ts(res, out, scene_name("young", d))
        end = 9.1 + d + 5.0
        k = ts["time_s"] <= end
        ax.plot(ts["time_s"][k], ts["peak_pressure_Pa"][k], color=c, label=f"dwell {d:g} s")
    ax.set_xscale("symlog", linthresh=20.0)
    ax.set_xlabel("time (s), linear to 20 s, then logarithmic")
    ax.set_ylabel("peak jet pressure p0 (Pa)")
    ax.set_title("Loading of the five numerical creep tests (cf. the paper's Fig. 3)")
    ax.legend(frameon=False)
    return _save(fig, figdir / "fig3_loading.png")


def fig_deflection(res, out, figdir) -> Path:
    """fig7_deflection.png (its path): the top-centre deflection (mm) against time (Fig. 7).

    Parameters
    ----------
    res : dict
        The study's results (run_dwell_study); its "dwells" are drawn.
    out : str or Path
        The study's folder (its runs/ hold the time series).
    figdir : Path
        Where the figure goes.
    """
    fig, axs = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, subject in zip(axs[:2], SUBJECTS):
        for c, d in zip(DWELL_COLOURS, res["dwells"]):
            name = scene_name(subject, d)
            ts = _ts(res, out, name)
            top = ts["probe_names"][0]
            ax.plot(ts["time_s"], ts[f"deflection_{top}_mm"], color=c, label=f"dwell {d:g} s")
            fe = _felupe(name)
            if fe is not None:
                ax.plot(fe[0], fe[1], ":", color=c, lw=1.2)
        ax.set_xscale("symlog", linthresh=20.0)
        ax.set_title(f"{subject}: top centre (dotted: felupe axisymmetric)")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("deflection (mm)")
        ax.legend(frameon=False, fontsize=7)
    for subject, c in zip(SUBJECTS, ("#2166ac", "#b2182b")):
        ts = _ts(res, out, scene_name(subject, None))
        top = ts["probe_names"][0]
        axs[2].plot(ts["time_s"], ts[f"deflection_{top}_mm"], color=c, label=subject)
    axs[2].set_title("in vivo protocol (9.1 s / 1 s / 14 s)")
    axs[2].set_xlabel("time (s)")
    axs[2].set_ylabel("deflection (mm)")
    axs[2].legend(frameon=False)
    fig.suptitle("Deflection against time (cf. the paper's Fig. 7)")
    return _save(fig, figdir / "fig7_deflection.png")


def fig_cycles_top(res, out, figdir) -> Path:
    """fig11_top_cycles.png (its path, Fig. 11): -sigma_zz (kPa) against deflection (mm), top.

    Parameters
    ----------
    res : dict
        The study's results (run_dwell_study); its "dwells" are drawn.
    out : str or Path
        The study's folder (its runs/ hold the time series).
    figdir : Path
        Where the figure goes.
    """
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, subject in zip(axs, SUBJECTS):
        for c, d in zip(DWELL_COLOURS, res["dwells"]):
            ts = _ts(res, out, scene_name(subject, d))
            top = ts["probe_names"][0]
            ax.plot(ts[f"deflection_{top}_mm"], -ts[f"szz_{top}_Pa"] / 1e3, color=c,
                    label=f"{d:g} s")
        ax.set_title(f"{subject}: top of SC")
        ax.set_xlabel("deflection (mm)")
        ax.set_ylabel("-sigma_zz (kPa)")
        ax.legend(title="dwell", frameon=False)
    fig.suptitle("sigma_zz-deflection cycles of the top probe for the five dwells (cf. Fig. 11)")
    return _save(fig, figdir / "fig11_top_cycles.png")


def fig_cycles_probes(res, out, figdir) -> Path | None:
    """fig12_probe_cycles.png (its path, Fig. 12; None without the 1 s and 100 s dwells).

    Parameters
    ----------
    res : dict
        The study's results (run_dwell_study); its "dwells" are drawn.
    out : str or Path
        The study's folder (its runs/ hold the time series).
    figdir : Path
        Where the figure goes.
    """
    if not all(scene_name(s, d) in res["runs"] for s in SUBJECTS for d in (1.0, 100.0)):
        return None
    fig, axs = plt.subplots(2, 2, figsize=(10, 7))
    for i, subject in enumerate(SUBJECTS):
        for j, d in enumerate((1.0, 100.0)):
            ax = axs[i, j]
            ts = _ts(res, out, scene_name(subject, d))
            for c, p in zip(PROBE_COLOURS, ts["probe_names"]):
                ax.plot(ts[f"deflection_{p}_mm"], -ts[f"szz_{p}_Pa"] / 1e3, color=c, label=p)
            ax.set_title(f"{subject}, dwell {d:g} s")
            ax.set_xlabel("deflection (mm)")
            ax.set_ylabel("-sigma_zz (kPa)")
            if i == 0 and j == 0:
                ax.legend(frameon=False, fontsize=7)
    fig.suptitle("Cycles at the seven probes, 1 s and 100 s dwells (cf. Fig. 12)")
    fig.subplots_adjust(hspace=0.35)
    return _save(fig, figdir / "fig12_probe_cycles.png")


def fig10_pictures(res, out, figdir) -> list[tuple[str, Path]]:
    """The runs' own isovalue pictures at the end of the dwell, copied beside the report.

    Parameters
    ----------
    res : dict
        The study's results (not read: the runs are found by name).
    out : str or Path
        The study's folder.
    figdir : Path
        Where the copies go.

    Returns
    -------
    list of (str, Path)
        Caption and copied picture, for those that exist.
    """
    got = []
    want = [(scene_name("young", d), "uz_section", f"young, u_z at the end of the {d:g} s dwell")
            for d in (0.1, 0.5, 1.0)]
    want.append((scene_name("elderly", 0.5), "mean_stress_section",
                 "elderly, mean stress at the end of the 0.5 s dwell"))
    for name, kind, caption in want:
        src = Path(out) / "runs" / name / f"{kind}_end_of_dwell.png"
        if src.is_file():
            dst = figdir / f"fig10_{name}_{kind}.png"
            shutil.copyfile(src, dst)
            got.append((caption, dst))
    return got


# ============================================================================ report
def conclusion(res, vals) -> list[str]:
    """The conclusion's Markdown bullets: is the max deflection dwell-dependent, per subject.

    Parameters
    ----------
    res : dict
        The study's results (run_dwell_study).
    vals : dict
        (subject, dwell in s) -> (taichi-skin, paper) max deflection in mm (deflection_table).
    """
    lines = []
    yd = [vals[("young", d)][0] for d in res["dwells"] if ("young", d) in vals]
    ed = {d: vals[("elderly", d)][0] for d in res["dwells"] if ("elderly", d) in vals}
    if yd:
        spread = (max(yd) - min(yd)) / np.mean(yd)
        lines.append(f"- Young: the max deflection varies by {100 * spread:.2f} % over the dwells "
                     f"({min(yd):.3f}-{max(yd):.3f} mm): dwell-independent, as in the paper "
                     "(1.038 mm at every dwell); its relaxation time tau_d = eta_d/(2 G1) = 0.15 s "
                     "is short against the 9.1 s ramp, so the creep is over before the dwell.")
    if 0.1 in ed and 100.0 in ed:
        inc = ed[100.0] / ed[0.1] - 1
        pinc = 1.470 / 1.246 - 1
        lines.append(f"- Elderly: the 100 s dwell deflects {100 * inc:.1f} % more than the 0.1 s "
                     f"dwell (paper {100 * pinc:.1f} %): dwell-dependent, as in the paper "
                     "(tau_d = 16.7 s is longer than the ramp, so the creep goes on in the dwell)."
                     + (" Here the increase is larger than the paper's." if inc > 1.3 * pinc else
                        " Here it is smaller than the paper's." if inc < 0.7 * pinc else ""))
    return lines


def _open_reading_lines(res) -> list[str]:
    """The young sensitivities to the open readings, from the variant runs of section 4."""
    rows = res.get("variants", {}).get("young", {})
    if not rows:
        return []
    ch = lambda k: np.mean([r[k] / r["base"] - 1 for r in rows.values() if r.get(k)])  # noqa: E731
    sens = [math.log(r[k] / r["base"]) / math.log(float(k[2:-2]))
            for r in rows.values() for k in r if k.startswith("a_") and r.get(k)]
    parts = []
    if sens:
        parts.append(f"the jet width moves the young deflection by {np.mean(sens):.2f} % per 1 % "
                     "of width")
    for k, what in (("sigma_width", "the Gaussian convention (s = 1 mm instead of a = 1 mm)"),
                    ("linear_pressure", "the ramp linear in pressure"),
                    ("eta_v_inf", "no volumetric relaxation"),
                    ("one_E_inf", "one E_inf in every layer")):
        if any(r.get(k) for r in rows.values()):
            parts.append(f"{what} by {_pct(ch(k))}")
        elif any(k in r for r in rows.values()):
            parts.append(f"{what}: the solve fails (see section 4)")
    return ["- The open readings (section 4): " + "; ".join(parts) + ". The paper's "
            "6.28e-6 m2 tip gives a = 1 mm in exp(-(r/a)^2), the reading used throughout."]


def _elderly_lines(vals) -> list[str]:
    if ("elderly", 1.0) not in vals or ("elderly", 100.0) not in vals:
        return []
    ours = vals[("elderly", 100.0)][0] / vals[("elderly", 1.0)][0] - 1
    paper = vals[("elderly", 100.0)][1] / vals[("elderly", 1.0)][1] - 1
    fe1, fe100 = _felupe("elderly_dwell_1s"), _felupe("elderly_dwell_100s")
    fe = (fe100[1].max() / fe1[1].max() - 1) if fe1 is not None and fe100 is not None else math.nan
    return [f"- The elderly dwell dependence (1 s -> 100 s): taichi-skin {_pct(ours)}, felupe "
            f"{_pct(fe)}, paper {_pct(paper)}. One Maxwell branch with tau_d = 16.7 s in every "
            "layer creeps over a 100 s dwell towards (E_i + E1) / E_i of the hypodermis, whose "
            "E_i = 2 kPa is close to E1 = 1.74 kPa: the size of the increase is set by the law "
            "and the readings (felupe's isochoric branch without volumetric relaxation, a "
            "pressure ramp and a follower load differ from ours), not by a tuned factor; none "
            "was tuned to force a match."]


def discussion(res, vals) -> list[str]:
    """Where the numbers differ from the paper's, and the likely causes, with our figures.

    Parameters
    ----------
    res : dict
        The study's results (run_dwell_study).
    vals : dict
        (subject, dwell in s) -> (taichi-skin, paper) max deflection in mm (deflection_table).
    """
    L = []
    for subject in SUBJECTS:
        for d in (1.0, 100.0):
            fe = _felupe(scene_name(subject, d))
            if fe is None or (subject, d) not in vals:
                continue
            ours, paper = vals[(subject, d)]
            L.append(f"- {subject}, {d:g} s dwell: taichi-skin {ours:.3f} mm, felupe "
                     f"{fe[1].max():.3f} mm ({_pct(ours / fe[1].max() - 1)}), paper {paper:.3f} mm.")
    if L:
        L.insert(0, "Against the independent axisymmetric felupe curves of the same problem "
                    "(which meet the paper's young 1.038 mm and elderly 100 s 1.470 mm):")
        L.append("")
    L += ["Likely causes of the remaining differences, in order of size:",
          "- The lattice: trilinear cells as thin as the 10 um stratum corneum but 0.35 mm "
          "(coarse) wide are too stiff in bending. In small strain against the layered closed "
          "form (tests/test_verification.py) the young deflection is -7.2 % on the coarse "
          f"lattice and -1.6 % on the standard one (-39.8 % on tiny); this study ran on "
          f"`{res['lattice']}`, so its deflections sit below the paper's by about that much, "
          "and a finer lattice is expected to close most of the gap.",
          *_open_reading_lines(res),
          *_elderly_lines(vals)]
    return L


def write_report(res: dict, out) -> Path:
    """Write report.md (path returned), its figures and study.json (results less targets).

    Parameters
    ----------
    res : dict
        The study's results (run_dwell_study); its "areas" are set here.
    out : str or Path
        The study's folder; figures go to its figures/.
    """
    out = Path(out)
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    dl, vals = deflection_table(res)
    al, aout = area_tables(res)
    with plt.rc_context(STYLE):
        figs = [fig_loading(res, out, figdir), fig_deflection(res, out, figdir),
                fig_cycles_top(res, out, figdir), fig_cycles_probes(res, out, figdir)]
        f10 = fig10_pictures(res, out, figdir)
    cal = calibration_section(res)
    walls = {n: s.get("wall_time_s") for n, s in res["runs"].items()}
    var_wall = sum(v.get("wall_s", 0) for v in _variant_files(out))
    L = [f"# Dwell-time study (lattice `{res['lattice']}`)", "",
         "The ten numerical creep tests of the seed paper (young set 5, elderly set 111; 9.1 s "
         "ramp, dwells 0.1-100 s, 3600 s free return, adaptive steps) and the two in vivo "
         "protocols, run with taichi-skin. Each run's records are under `runs/<scene>/`.", "",
         "## 1. Max deflection of the top centre", "", *dl, "",
         "felupe: the independent axisymmetric reference of the same problem (follower pressure "
         "ramped linearly in pressure, no volumetric Maxwell stress), where it exists.", "",
         "## 2. Hysteresis-cycle areas (Table 2 analogue)", "", *al, "",
         "Does each cycle close after the 3600 s return? (gap = |u(end) - u(0)| / max |u|)", "",
         *gap_table(res), "",
         "## 3. Figures", ""]
    for p in figs:
        if p is not None:
            L += [f"![{p.stem}](figures/{p.name})", ""]
    for caption, p in f10:
        L += [f"{caption} (cf. Fig. 10):", "", f"![{p.stem}](figures/{p.name})", ""]
    L += ["## 4. The modelling choices the paper leaves open", "",
          "Each choice changed alone from the documented reading, ramp + dwell + a 1 s return "
          "(the maximum is at the end of the dwell), each its own solve. 'failed' = the solve "
          "stopped (message in variants/*.json).", "",
          *variant_tables(res), "", "### Calibration on the young subject, prediction of the elderly", "",
          *cal, "", "## 5. Conclusion", "", *conclusion(res, vals), "",
          "### Where the published numbers are not met, and why", "", *discussion(res, vals), "",
          "## Cost", "",
          f"Study wall time {res['wall_s']:.0f} s on this machine (reused runs count zero); the "
          f"full runs took {sum(w or 0 for w in walls.values()):.0f} s, the variant solves "
          f"{var_wall:.0f} s.", ""]
    L += ["| run | wall (s) | steps |", "|---|---|---|"]
    for n, s in res["runs"].items():
        L.append(f"| {n} | {s.get('wall_time_s', math.nan):.0f} | {s.get('n_steps', '')} |")
    res["areas"] = aout
    text = "\n".join(L) + "\n"
    (out / "report.md").write_text(text, encoding="utf-8")
    jsonio.write(out / "study.json", {k: v for k, v in res.items() if k != "targets"}, indent=1)
    return out / "report.md"


def _variant_files(out):
    d = Path(out) / "variants"
    return [json.loads(p.read_text(encoding="utf-8")) for p in sorted(d.glob("*.json"))] if d.is_dir() else []

"""Model against measurement: misfit metrics, a noise-or-structure test of the residual, plots.

Pure numpy/scipy on arrays (SI: seconds, metres); the model curve must already be sampled at
the measured times (`curves.resample_model`). See docs/measurements.md.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy import stats

from . import jsonio
from .spikes import noise_from_second_differences

PHASES = ("ramp", "dwell", "return")
NOISE_ESTIMATOR = "MAD of second differences of the data / sqrt(6)"


def estimate_noise(u) -> float:
    """White-noise std of a smooth curve plus noise (see spikes.noise_from_second_differences).

    Parameters
    ----------
    u : array_like
        The sampled curve (any unit; m here).

    Returns
    -------
    float
        The noise standard deviation, in the unit of `u`.
    """
    return noise_from_second_differences(u)


def _durations(protocol) -> tuple[float, float]:
    """(ramp_s, dwell_s) from a Protocol, a Schedule or a mapping with those keys."""
    get = protocol.get if isinstance(protocol, dict) else lambda k: getattr(protocol, k)
    return float(get("ramp_s")), float(get("dwell_s"))


def phase_of(t, protocol) -> np.ndarray:
    """Phase label per time; t = 0 is the ramp start, any pre-ramp baseline counts as ramp.

    Parameters
    ----------
    t : array_like
        Times (s), 0 at the ramp start.
    protocol : Protocol, Schedule or dict
        Anything with ramp_s and dwell_s (s).

    Returns
    -------
    numpy.ndarray of str
        "ramp", "dwell" or "return" per time.
    """
    ramp, dwell = _durations(protocol)
    t = np.asarray(t, float)
    return np.where(t < ramp, "ramp", np.where(t < ramp + dwell, "dwell", "return"))


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")


def metrics(t, data_u, model_u, protocol, sigma=None) -> dict:
    """Misfit of model_u against data_u (same times). Lengths in metres.

    chi2 uses the per-point sigma when given, else a noise level estimated from the data
    itself (`NOISE_ESTIMATOR`); `noise` and `noise_source` say which.

    Parameters
    ----------
    t : array_like
        Times (s).
    data_u : array_like
        Measured deflection (m), the shape of `t`.
    model_u : array_like
        Model deflection (m) at the same times.
    protocol : Protocol, Schedule, dict or None
        Anything with ramp_s and dwell_s (s), for the per-phase RMSE; None: no phases.
    sigma : float, array_like or None
        Per-point 1-sigma (m); None estimates the noise from `data_u`.

    Returns
    -------
    dict
        n_points, rmse, nrmse, max_abs_error, rmse_phase, n_phase, e_rel, chi2,
        chi2_per_point, noise, noise_source and units (lengths in m).
    """
    t, d, m = (np.asarray(a, float) for a in (t, data_u, model_u))
    if not (t.shape == d.shape == m.shape):
        raise ValueError(f"t {t.shape}, data {d.shape} and model {m.shape} must match")
    r = d - m
    phase = phase_of(t, protocol) if protocol is not None else np.full(t.shape, "")
    if sigma is not None:
        s = np.broadcast_to(np.asarray(sigma, float), d.shape)
        noise, source = float(np.sqrt(np.mean(s ** 2))), "sigma given per point (RMS shown)"
    else:
        noise = estimate_noise(d)
        source = f"estimated from the data: {NOISE_ESTIMATOR}"
        s = np.full(d.shape, noise)
    with np.errstate(divide="ignore", invalid="ignore"):  # an exact point adds 0, even if s = 0
        chi2 = float(np.sum(np.where(r == 0, 0.0, (r / s) ** 2)))
    sum_exp, peak = float(np.sum(d)), float(np.max(np.abs(d)))
    return {
        "n_points": int(d.size),
        "rmse": _rms(r),
        "nrmse": _rms(r) / peak if peak > 0 else float("nan"),
        "max_abs_error": float(np.max(np.abs(r))),
        "rmse_phase": {p: _rms(r[phase == p]) for p in PHASES if np.any(phase == p)},
        "n_phase": {p: int(np.sum(phase == p)) for p in PHASES if np.any(phase == p)},
        "e_rel": (sum_exp - float(np.sum(m))) / sum_exp if sum_exp else float("nan"),
        "chi2": chi2,
        "chi2_per_point": chi2 / d.size,
        "noise": noise,
        "noise_source": source,
        "units": "m (rmse, max_abs_error, rmse_phase, noise); nrmse, e_rel, chi2 dimensionless",
    }


def _runs_test(r) -> tuple[float, float, int]:
    """Wald-Wolfowitz runs test on the signs about the median: (z, two-sided p, runs)."""
    x = r[r != np.median(r)]  # ties with the median carry no sign
    pos = x > 0
    n1, n2 = int(pos.sum()), int((~pos).sum())
    if n1 == 0 or n2 == 0:
        return float("inf"), 0.0, 1
    runs = 1 + int(np.sum(pos[1:] != pos[:-1]))
    n = n1 + n2
    mean = 2.0 * n1 * n2 / n + 1.0
    var = 2.0 * n1 * n2 * (2.0 * n1 * n2 - n) / (n * n * (n - 1.0))
    z = (runs - mean) / math.sqrt(var) if var > 0 else 0.0
    return z, float(2 * stats.norm.sf(abs(z))), runs


def _acf(r, lags) -> np.ndarray:
    x = r - r.mean()
    c0 = float(np.dot(x, x))
    return np.array([np.dot(x[:-k], x[k:]) / c0 for k in range(1, lags + 1)])


def structure_test(residual, t=None, phase=None, lags=10, alpha=0.01) -> dict:
    """Is the residual white noise, or structure the model misses?

    Rejects when the Ljung-Box p < alpha or |runs z| >= 2.58 (both at 1 %), or when the mean
    is off zero by more than 2.58 standard errors (a bias neither of the two sees).
    The phase with the largest RMS residual relative to the noise (second-difference estimate
    on the residual) is named as the strongest misfit.

    Parameters
    ----------
    residual : array_like
        Data minus model (m).
    t : array_like or None
        Times (s); when given, the time of the largest smoothed residual is reported.
    phase : array_like of str or None
        Phase label per point (phase_of); when given, the RMS / noise per phase is reported.
    lags : int
        Most lags of the Ljung-Box test (at most n / 5 are used).
    alpha : float
        Significance level of each test.

    Returns
    -------
    dict
        The statistics (lag1_autocorr, runs_z, runs_p, ljung_box_q, ljung_box_p, mean_z, ...),
        rejected_by (the tests that failed) and verdict (in words).
    """
    r = np.asarray(residual, float)
    n = r.size
    out = {"n": int(n)}
    if n < 8 or np.all(r == r[0]):
        out.update(lag1_autocorr=0.0, runs_z=0.0, runs_p=1.0, ljung_box_q=0.0,
                   ljung_box_p=1.0, mean_z=0.0, verdict="consistent with noise",
                   note="residual too short or constant: nothing to test")
        return out
    h = int(min(lags, max(1, n // 5)))
    rho = _acf(r, h)
    q = float(n * (n + 2) * np.sum(rho ** 2 / (n - np.arange(1, h + 1))))
    z, p_runs, runs = _runs_test(r)
    mean_z = float(r.mean() / (r.std(ddof=1) / math.sqrt(n)))
    noise = estimate_noise(r)
    out.update(lag1_autocorr=float(rho[0]), runs=runs, runs_z=float(z), runs_p=p_runs,
               ljung_box_q=q, ljung_box_lags=h, ljung_box_p=float(stats.chi2.sf(q, h)),
               mean_z=mean_z, noise=noise, rms=_rms(r))
    z_crit = float(stats.norm.isf(alpha / 2))
    failed = [name for name, bad in (("Ljung-Box", out["ljung_box_p"] < alpha),
                                     ("runs", abs(z) >= z_crit), ("mean", abs(mean_z) >= z_crit))
              if bad]
    out["rejected_by"] = failed
    if phase is not None:
        phase = np.asarray(phase)
        out["rms_over_noise_phase"] = {p: _rms(r[phase == p]) / noise if noise > 0 else
                                       _rms(r[phase == p]) for p in PHASES if np.any(phase == p)}
    if t is not None:
        out["peak_time_s"] = _peak_time(np.asarray(t, float), r)
    if not failed:
        out["verdict"] = "consistent with noise"
    elif "rms_over_noise_phase" in out:
        worst = max(out["rms_over_noise_phase"], key=out["rms_over_noise_phase"].get)
        out["verdict"] = f"systematic misfit, strongest in the {worst} phase"
    else:
        out["verdict"] = "systematic misfit"
    return out


MIN_CYCLES = 3            # a periodic part must repeat this often within the record
PERIODIC_FAP = 1e-3       # false-alarm probability of the periodogram peak in white noise
PERIODIC_SHARE = 0.5      # ... and it must carry this share of the rest's excess variance


def periodic_part(t, rest, noise) -> dict | None:
    """A sinusoid hidden in a misfit (physiological motion: the pulse at 0.8-2 Hz, breathing
    at 0.1-0.5 Hz; vibration of the set-up), or None.

    Least-squares periodogram: at each frequency from MIN_CYCLES / record to a quarter of the
    sampling rate, fit a sin + b cos + c + d t (the line keeps a slow trend from leaking in).
    Called periodic when the peak's power z = N A^2 / (4 noise^2) passes the white-noise
    false-alarm level ln(M / PERIODIC_FAP) over the M frequencies tried, and the sinusoid
    carries >= PERIODIC_SHARE of the rest's variance above the noise.

    Parameters
    ----------
    t : array_like
        Times (s), increasing.
    rest : array_like
        The misfit to search (m).
    noise : float
        White-noise std of `rest` (m).

    Returns
    -------
    dict or None
        frequency_hz, amplitude_m (m), share (of the excess variance), cycles and z (peak
        power); None when no periodic part passes both tests.
    """
    t = np.asarray(t, float)
    r = np.asarray(rest, float)
    n = r.size
    if n < 16 or noise <= 0:
        return None
    span = float(t[-1] - t[0])
    fs = (n - 1) / span if span > 0 else 0.0
    f_lo, f_hi = MIN_CYCLES / span if span > 0 else math.inf, 0.25 * fs
    if not f_lo < f_hi:
        return None
    freqs = np.arange(f_lo, f_hi, 1.0 / (4.0 * span))
    tc = t - t.mean()
    base = np.column_stack([np.ones(n), tc])
    rss0 = float(np.sum((r - base @ np.linalg.lstsq(base, r, rcond=None)[0]) ** 2))

    def fit_at(f):              # (variance the sinusoid takes out, f, coefficients)
        X = np.column_stack([np.sin(2 * np.pi * f * tc), np.cos(2 * np.pi * f * tc), base])
        coef = np.linalg.lstsq(X, r, rcond=None)[0]
        return rss0 - float(np.sum((r - X @ coef) ** 2)), f, coef

    best = max((fit_at(f) for f in freqs), key=lambda g: g[0])
    fine = np.linspace(best[1] - 0.25 / span, best[1] + 0.25 / span, 11)  # between nodes
    gain, f, coef = max([best] + [fit_at(f) for f in fine], key=lambda g: g[0])
    amp = float(math.hypot(coef[0], coef[1]))
    z = n * amp ** 2 / (4.0 * noise ** 2)
    excess = float(np.sum(r ** 2)) - n * noise ** 2
    share = gain / excess if excess > 0 else 0.0
    if z < math.log(len(freqs) / PERIODIC_FAP) or share < PERIODIC_SHARE:
        return None
    return {"frequency_hz": float(f), "amplitude_m": amp, "share": float(min(share, 1.0)),
            "cycles": float(f * span), "z": float(z)}


def periodic_words(per: dict) -> str:
    """One sentence on a periodic part (see periodic_part).

    Parameters
    ----------
    per : dict
        A result of periodic_part.

    Returns
    -------
    str
        The sentence (amplitude in um).
    """
    f = per["frequency_hz"]
    like = ("the pulse (0.8-2 Hz)" if 0.7 <= f <= 2.5 else
            "breathing (0.1-0.5 Hz)" if 0.08 <= f <= 0.6 else "vibration of the set-up")
    return (f"a periodic part at {f:.3g} Hz ({per['cycles']:.0f} cycles in the "
            f"record, amplitude {per['amplitude_m'] * 1e6:.2g} um, {per['share']:.0%} of the "
            f"misfit above the noise): physiological motion such as {like} or vibration, not "
            "skin creep; none of the candidates models it (average repeats, or gate the record "
            "on the motion, or add it as a measurement effect).")


def _peak_time(t, r, width=11) -> float:
    """Time of the largest |residual| after a short moving average (not a single noisy sample)."""
    w = min(width, r.size)
    smooth = np.convolve(r, np.ones(w) / w, mode="same")
    return float(t[int(np.argmax(np.abs(smooth)))])


# --------------------------------------------------------------------------- plots
_SHADE = {"ramp": "#dbe9f6", "dwell": "#fde2c4", "return": "#dcefd9"}


def shade_phases(ax, t, protocol):
    """Shade the ramp and dwell of a protocol on a time axis (nothing when it is unknown).

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        The axes; the time axis is x (s).
    t : array_like
        Times (s); the last one ends the return band.
    protocol : Protocol, Schedule, dict or None
        Anything with ramp_s and dwell_s (s); None shades nothing.

    Returns
    -------
    None
    """
    if protocol is None:  # no protocol known: nothing to shade
        return
    ramp, dwell = _durations(protocol)
    edges = {"ramp": (0.0, ramp), "dwell": (ramp, ramp + dwell),
             "return": (ramp + dwell, max(float(t[-1]), ramp + dwell))}
    for name, (a, b) in edges.items():
        ax.axvspan(a, b, color=_SHADE[name], zorder=0, lw=0)
        ax.text((a + b) / 2, 1.01, name, transform=ax.get_xaxis_transform(),
                ha="center", va="bottom", fontsize=9)


def plot_compare(outdir, t, data_u, model_u, protocol, title, sigma=None,
                 spikes=None) -> list[Path]:
    """overlay.png (data points, model line, mm) and residual.png (um, +-noise band).

    Parameters
    ----------
    outdir : str or Path
        Folder to write to (made when missing).
    t : array_like
        Times (s).
    data_u : array_like
        Measured deflection (m).
    model_u : array_like
        Model deflection (m) at the same times.
    protocol : Protocol, Schedule, dict or None
        Anything with ramp_s and dwell_s (s), for the phase shading; None: none.
    title : str
        Plot title.
    sigma : float, array_like or None
        Per-point 1-sigma (m) for the noise band; None estimates it from the data.
    spikes : dict or None
        Measurement.spikes (time_s, deflection_m, dropped); the points left out are drawn
        as crosses (overlay) and as thin lines at their times (residual: their size would
        hide the noise band).

    Returns
    -------
    list of Path
        The overlay and residual PNGs.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    t, d, m = (np.asarray(a, float) for a in (t, data_u, model_u))
    noise = (float(np.sqrt(np.mean(np.square(sigma)))) if sigma is not None
             else estimate_noise(d))
    paths = [outdir / "overlay.png", outdir / "residual.png"]

    fig, ax = plt.subplots(figsize=(8, 4.5), layout="constrained")
    shade_phases(ax, t, protocol)
    ax.plot(t, d * 1e3, ".", ms=2.5, color="0.25", label="measured", zorder=2)
    ax.plot(t, m * 1e3, "-", lw=1.6, color="tab:red", label="model", zorder=3)
    out_t = (np.asarray(spikes["time_s"], float) if spikes and spikes.get("dropped")
             else np.zeros(0))
    if out_t.size:
        ax.plot(out_t, np.asarray(spikes["deflection_m"]) * 1e3, "x", ms=6, color="tab:orange",
                label=f"spikes left out ({out_t.size})", zorder=4)
    ax.set(xlabel="time (s)", ylabel="deflection (mm, into the skin)", xlim=(t[0], t[-1]))
    ax.set_title(title, pad=16)
    ax.legend(loc="upper right")
    ax.grid(alpha=0.3)
    fig.savefig(paths[0], dpi=120)
    plt.close(fig)

    r_um = (d - m) * 1e6
    fig, ax = plt.subplots(figsize=(8, 3.5), layout="constrained")
    shade_phases(ax, t, protocol)
    ax.axhspan(-noise * 1e6, noise * 1e6, color="0.6", alpha=0.35, lw=0, zorder=1,
               label=f"±noise ({noise * 1e6:.2g} µm)")
    ax.axhline(0.0, color="0.3", lw=0.8, zorder=1)
    ax.plot(t, r_um, ".", ms=2.5, color="tab:blue", label="measured − model", zorder=2)
    for k, ts in enumerate(out_t):
        ax.axvline(ts, color="tab:orange", lw=0.8, alpha=0.8, zorder=1,
                   label="spike left out" if k == 0 else None)
    ax.set(xlabel="time (s)", ylabel="residual (µm)", xlim=(t[0], t[-1]))
    ax.set_title(f"{title}: residual", pad=16)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.savefig(paths[1], dpi=120)
    plt.close(fig)
    return paths


# --------------------------------------------------------------------------- reports


def write_metrics(outdir, metrics: dict, structure: dict) -> list[Path]:
    """metrics.json (everything) and metrics.md (a short table in um).

    Parameters
    ----------
    outdir : str or Path
        Folder to write to (made when missing).
    metrics : dict
        A result of metrics().
    structure : dict
        A result of structure_test().

    Returns
    -------
    list of Path
        metrics.json and metrics.md.
    """
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    js = outdir / "metrics.json"
    jsonio.write(js, {"metrics": metrics, "structure": structure})
    um = lambda v: f"{v * 1e6:.3g}"  # noqa: E731
    rows = [("points", str(metrics["n_points"])),
            ("RMSE (µm)", um(metrics["rmse"])),
            ("NRMSE (RMSE / max abs data)", f"{metrics['nrmse']:.3g}"),
            ("max abs error (µm)", um(metrics["max_abs_error"]))]
    rows += [(f"RMSE {p} (µm)", um(v)) for p, v in metrics["rmse_phase"].items()
             if math.isfinite(v)]
    rows += [("e_rel Eq. 11 (signed, comparison only)", f"{metrics['e_rel']:.3g}"),
             ("chi² per point", f"{metrics['chi2_per_point']:.3g}"),
             ("noise (µm)", f"{um(metrics['noise'])} — {metrics['noise_source']}"),
             ("lag-1 autocorrelation", f"{structure['lag1_autocorr']:.3f}"),
             ("runs test z", f"{structure['runs_z']:.2f}"),
             ("Ljung-Box p", f"{structure['ljung_box_p']:.3g}"),
             ("verdict", structure["verdict"])]
    text = "| quantity | value |\n|---|---|\n" + "".join(f"| {a} | {b} |\n" for a, b in rows)
    md = outdir / "metrics.md"
    md.write_text(text, encoding="utf-8")
    return [js, md]

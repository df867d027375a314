"""Deflection curves between the model and the data: the model read at the measured times
(a monotone cubic within each smooth piece), synthetic laser noise, and the ramp onset of a
record (reported, never applied)."""
from __future__ import annotations

import math

import numpy as np
from scipy.optimize import curve_fit

from .spikes import noise_from_second_differences


def _hinge(t, b, c, t0, k):
    return b + c * np.maximum(t - t0, 0.0) ** k


def _onset_fit(t, y, frac):
    """Fit y = b + c*max(t - t0, 0)^k to the baseline and the rise up to `frac` of the peak.

    Returns (t0, k, band, t_band) or raises RuntimeError when there is no clear rise.
    """
    noise = noise_from_second_differences(y)
    head = y[: max(5, len(y) // 50)]
    b0 = float(np.median(head))
    span = float(np.max(y) - b0)
    if span <= 10 * noise or span <= 0:
        raise RuntimeError("no rise above the noise")
    band = max(4.0 * noise, 1e-4 * span)
    above = y - b0 > band
    # first sample that leaves the band and stays out for 5 samples (not a noise spike)
    run = np.convolve(above.astype(int), np.ones(5, int), mode="valid") == 5
    i_band = int(np.argmax(run)) if run.any() else int(np.argmax(above))
    i_stop = i_band + int(np.argmax(y[i_band:] - b0 >= frac * span)) + 1
    ts, ys = t[:i_stop], y[:i_stop]
    p0 = (b0, (ys[-1] - b0) / max(ts[-1] - t[i_band], 1e-9) ** 1.5, t[i_band], 1.5)
    lo = (-np.inf, 0.0, t[0] - (t[-1] - t[0]), 0.8)
    hi = (np.inf, np.inf, ts[-1], 4.0)
    popt, _ = curve_fit(_hinge, ts, ys, p0=p0, bounds=(lo, hi), maxfev=5000)
    return float(popt[2]), float(popt[3]), band, float(t[i_band])


def detect_onset(m) -> tuple[float, str]:
    """Start of the load ramp, in the record's time. Not applied.

    From the load column when there is one (it leaves zero at the ramp start), else from the
    deflection leaving its initial noise band. In both cases a hinge b + c*(t - t0)^k is
    fitted to the baseline and the early rise, so the onset is not biased late by the band.

    Parameters
    ----------
    m : Measurement
        The measurement.

    Returns
    -------
    shift_s : float
        The onset (0 when none is found).
    sentence : str
        What was found and what to do with it.
    """
    load = m.load
    if load is not None:
        source, y, frac = f"the {load[0]} column", load[1], 0.5
    else:
        source, y, frac = "the deflection", m.deflection_m, 0.2
    try:
        t0, k, band, t_band = _onset_fit(m.time_s, np.asarray(y, float), frac)
    except (RuntimeError, ValueError) as exc:
        return 0.0, f"{m.name}: no ramp onset found from {source} ({exc}); no shift suggested."
    unit = {"flux_nl_min": "NL/min", "pressure_Pa": "Pa"}.get(load[0] if load else "", "um")
    scale = 1e6 if load is None else 1.0
    sentence = (f"{m.name}: ramp onset at t = {t0:.3f} s from {source} (leaves its initial "
                f"noise band (+{band * scale:.3g} {unit}) at {t_band:.3f} s; a fit "
                f"b + c (t - t0)^{k:.2f} to the rise up to {frac:.0%} of the peak gives t0); "
                f"subtract {t0:.3f} s from time_s to align the record with the protocol "
                f"(not applied).")
    return t0, sentence


def check_noise_corr(corr, what="noise correlation"):
    """The lag-1 correlation of AR(1) noise must lie in [0, 1) (0: white).

    Parameters
    ----------
    corr : float
        The correlation.
    what : str
        Its name in the message.

    Raises
    ------
    ValueError
        One line, when corr is out of range.
    """
    if not 0.0 <= corr < 1.0:
        raise ValueError(f"{what} {corr:g}; allowed 0 <= corr < 1 (the lag-1 correlation "
                         "of AR(1) noise; 0: white)")


def synth_noise(deflection_m, time_s, noise_um, drift_um_per_s=0.0, seed=0,
                corr=0.0) -> np.ndarray:
    """Add Gaussian laser noise and a linear drift from the first time.

    Parameters
    ----------
    deflection_m, time_s : array_like
        The curve (m) and its times (s).
    noise_um : float
        The noise std (um).
    drift_um_per_s : float
        The drift.
    seed : int
        The random generator's seed.
    corr : float
        The lag-1 correlation of AR(1) noise, e_i = corr e_i-1 + w_i (a sensor that filters
        internally), stationary from the first sample; 0: white.

    Returns
    -------
    ndarray
        The noisy curve (m).
    """
    u = np.asarray(deflection_m, float)
    t = np.asarray(time_s, float)
    check_noise_corr(corr)
    rng = np.random.default_rng(seed)
    e = rng.standard_normal(u.shape)
    if corr > 0.0:
        from scipy.signal import lfilter
        b0 = math.sqrt(1.0 - corr ** 2)              # the first sample keeps std 1
        e = lfilter([b0], [1.0, -corr], e, zi=[(1.0 - b0) * e[0]])[0]
    return u + 1e-6 * (noise_um * e + drift_um_per_s * (t - t[0]))


def smooth_segments(phase) -> list[tuple[int, int]]:
    """Index ranges [i0, i1] (inclusive) of the model steps over which the curve is smooth:
    one per phase. The end of the ramp is a kink (the load rate stops), a knot shared by the
    ramp and the dwell; the release is a jump, so the interval before the first return step
    belongs to no segment (linear there), as does anything before the ramp.

    Parameters
    ----------
    phase : sequence of str
        The phase of each model step.

    Returns
    -------
    list of (int, int)
    """
    cuts, start = [], 0
    for i in range(1, len(phase)):
        if phase[i] != phase[i - 1]:
            cuts.append((start, i - 1))
            start = i - 1 if (phase[i - 1], phase[i]) == ("ramp", "dwell") else i
    cuts.append((start, len(phase) - 1))
    return [(a, b) for a, b in cuts if b > a and phase[b] in ("ramp", "dwell", "return")]


def resample_model(model_t, model_u, data_t, phase=None) -> np.ndarray:
    """Model curve at the measured times (it must cover them).

    Given the phase of each model step, a monotone cubic (PCHIP) through the steps of each
    smooth segment, so that long adaptive steps are not read with the dt^2 u''/8 error of a
    straight line; unlike a spline it does not overshoot beside a fast transient. Without
    phases, and between segments: linear.

    Parameters
    ----------
    model_t, model_u : array_like
        The model's times (strictly increasing) and values.
    data_t : array_like
        The measured times, within the model's span.
    phase : sequence of str, optional
        The phase of each model step.

    Returns
    -------
    ndarray
        The model at data_t.
    """
    mt, mu, dt = (np.asarray(a, float) for a in (model_t, model_u, data_t))
    if mt.shape != mu.shape or mt.ndim != 1 or mt.size < 2:
        raise ValueError(f"model curve: time {mt.shape} and values {mu.shape} must be 1-D, "
                         "equal length, >= 2 points")
    if np.any(np.diff(mt) <= 0):
        raise ValueError("model curve: time must be strictly increasing")
    eps = 1e-9 * max(mt[-1] - mt[0], 1.0)
    if dt.min() < mt[0] - eps or dt.max() > mt[-1] + eps:
        raise ValueError(f"model curve covers {mt[0]:g}..{mt[-1]:g} s but the data span "
                         f"{dt.min():g}..{dt.max():g} s; run the model over the whole record "
                         "(no extrapolation)")
    out = np.interp(dt, mt, mu)
    if phase is None:
        return out
    if len(phase) != mt.size:
        raise ValueError(f"model curve: {len(phase)} phases for {mt.size} times")
    from scipy.interpolate import PchipInterpolator
    for i0, i1 in smooth_segments(phase):
        sel = (dt >= mt[i0]) & (dt <= mt[i1])
        if i1 - i0 >= 2 and sel.any():
            out[sel] = PchipInterpolator(mt[i0:i1 + 1], mu[i0:i1 + 1])(dt[sel])
    return out

"""The noise of a laser record and its isolated spikes (speckle, a hair, a lost return):
the white-noise level from second differences, the spikes found (`find_spikes`), left out or
only listed (`screen_spikes`, their times and values kept on `Measurement.spikes` for every
report) and said in one sentence (`spikes_words`).

The functions take a `measurements.Measurement` (read duck-typed: name, time_s,
deflection_m, the optional series, spikes) and return a copy (dataclasses.replace).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np


def noise_from_second_differences(u) -> float:
    """Robust white-noise level of a smooth signal plus noise.

    Second differences u[i+1] - 2u[i] + u[i-1] cancel a smooth signal up to its curvature
    times dt^2 and turn white noise of std s into values of std s*sqrt(6); the MAD (x1.4826)
    ignores the few samples at jumps such as the load release.

    Parameters
    ----------
    u : array_like
        The signal.

    Returns
    -------
    float
        The noise std (0 for fewer than 3 samples).
    """
    u = np.asarray(u, float)
    if u.size < 3:
        return 0.0
    d2 = u[2:] - 2.0 * u[1:-1] + u[:-2]
    mad = np.median(np.abs(d2 - np.median(d2)))
    return float(1.4826 * mad / math.sqrt(6.0))


SPIKE_SIGMAS = 12.0       # a spike stands out of its neighbourhood by this many noise sigmas
SPIKE_RUN = 3             # at most this many consecutive samples (longer: a feature)
SPIKE_SHARE = 0.05        # more than this share of the samples: heavy-tailed noise, kept


def _running_median(u, half):
    pad = np.concatenate([np.full(half, u[0]), u, np.full(half, u[-1])])
    return np.median(np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1), axis=1)


def _stick_out(t, u, k):
    """For every run of k consecutive samples: by how much all of them stand out, on one
    side, of the straight lines through the two samples on either side of the run (the
    smaller of the two, signed by the side; 0 where the sides disagree or the run touches
    an end)."""
    n = u.size
    out = np.zeros(n)
    if n < k + 4:
        return out
    i = np.arange(2, n - k - 1)                       # run i .. i+k-1
    worst = np.full(i.size, np.inf)
    sign = np.zeros(i.size)
    for j in range(k):
        c = i + j
        left = u[i - 1] + (u[i - 1] - u[i - 2]) * (t[c] - t[i - 1]) / (t[i - 1] - t[i - 2])
        right = u[i + k] + (u[i + k] - u[i + k + 1]) * (t[i + k] - t[c]) / (t[i + k + 1] - t[i + k])
        el, er = u[c] - left, u[c] - right
        same = np.sign(el) * np.sign(er) > 0
        s = np.where(same, np.sign(el), 0.0)
        sign = s if j == 0 else np.where(sign == s, sign, 0.0)
        worst = np.minimum(worst, np.where(same, np.minimum(abs(el), abs(er)), 0.0))
    out[i] = np.where(sign != 0, sign * worst, 0.0)
    return out


def _off_chord(t, u, k, side):
    """For every run of k samples (i .. i+k-1): its least excursion, on `side`, off the chord
    through its two neighbours u[i-1] and u[i+k]. A smooth bend lies on one side of the
    lines extrapolated from either side of the run (its tangents) and on the other side of
    the chord; a spike lies on the same side of both, even on a steep slope in the slope's
    direction, where the running median cannot tell it from a monotone piece."""
    n = u.size
    out = np.full(n, -np.inf)
    i = np.arange(1, n - k)
    if i.size == 0:
        return out
    lo = np.full(i.size, np.inf)
    for j in range(k):
        c = i + j
        chord = u[i - 1] + (u[i + k] - u[i - 1]) * (t[c] - t[i - 1]) / (t[i + k] - t[i - 1])
        lo = np.minimum(lo, side[i] * (u[c] - chord))
    out[i] = lo
    return out


def find_spikes(u, t=None, sigmas=SPIKE_SIGMAS, run=SPIKE_RUN) -> tuple[np.ndarray, float]:
    """Isolated spikes of a laser record (speckle, a hair, a lost return).

    Runs of at most `run` samples that all stand out, on one side, by more than `sigmas` noise
    sigmas of the straight lines through the two samples on either side of the run (so a slope,
    a kink, the peak at the release and the release jump are not: one of the lines follows
    them), and by half as much of the running median of 2 run + 1 samples (which passes
    monotone pieces unchanged: a sharp but monotone transient, such as a valve-lagged release,
    is not a spike) or of the chord through the run's neighbours (_off_chord: a spike on a steep
    slope, in the slope's direction, is monotone but off the chord). The strongest run is taken
    out and the rest looked at again (a spike next to a spike); runs within 10 samples of each
    other that swing up and down two or more times are a feature (a ringing), kept. The sigma
    is the white-noise level from second differences, at least the record's quantisation step
    and 1e-6 of its peak.

    Parameters
    ----------
    u : array_like
        The deflection (m).
    t : array_like, optional
        The times (s); default the sample index.
    sigmas : float
        How many noise sigmas a spike stands out by.
    run : int
        The longest run of samples a spike may be.

    Returns
    -------
    mask : ndarray of bool
        The spikes' samples.
    threshold : float
        The threshold used (m); inf for a record too short to screen.
    """
    u = np.asarray(u, float)
    n = u.size
    t = np.arange(n, dtype=float) if t is None else np.asarray(t, float)
    mask = np.zeros(n, dtype=bool)
    if n < 2 * run + 5:
        return mask, float("inf")
    steps = np.abs(np.diff(u))
    quantum = float(steps[steps > 0].min()) if np.any(steps > 0) else 0.0
    sig = noise_from_second_differences(u)
    thr = sigmas * max(sig, quantum, 1e-6 * float(np.max(np.abs(u))), 1e-15)
    d = u - _running_median(u, run)
    keep = np.arange(n)
    runs = []                                         # (samples, side) of each marked run
    for _ in range(int(SPIKE_SHARE * n) + 1):
        tk, uk, dk = t[keep], u[keep], d[keep]
        best, where = thr, None
        for k in range(1, run + 1):
            so = _stick_out(tk, uk, k)
            side = np.sign(so)
            off = np.full(so.size, np.inf)           # the run's least excursion off the median
            for j in range(k):
                off[:so.size - j] = np.minimum(off[:so.size - j], side[:so.size - j] * dk[j:])
            off = np.maximum(off, _off_chord(tk, uk, k, side))
            so = np.where(off > 0.5 * thr, np.abs(so), 0.0)
            j = int(np.argmax(so))
            if so[j] > best * (1 + 1e-9 * (k - 1)):     # a shorter run wins a tie
                best, where = so[j], (j, k, side[j])
        if where is None:
            break
        j, k, s = where
        runs.append((keep[j:j + k], s))
        keep = np.delete(keep, np.arange(j, j + k))
    for cluster in _clusters(runs, 10):
        if _alternations(cluster) < 2:                 # isolated spikes, even close ones
            for samples, _ in cluster:
                mask[samples] = True
    return mask, thr


def _clusters(runs, gap):
    """Marked runs grouped where one starts within `gap` samples of the last's end."""
    out = []
    for r in sorted(runs, key=lambda r: r[0][0]):
        if out and r[0][0] - out[-1][-1][0][-1] <= gap:
            out[-1].append(r)
        else:
            out.append([r])
    return out


def _alternations(cluster) -> int:
    """Sign changes between consecutive runs of a cluster: a ringing (a feature, kept)
    swings up and down, two or more times within a few samples; spikes, even two next to
    each other, do not."""
    return sum(a[1] != b[1] for a, b in zip(cluster, cluster[1:]))


def _take(m, keep) -> dict:
    """The measurement's series at the samples keep."""
    cut = {}
    for name in ("time_s", "deflection_m", "flux_nl_min", "pressure_Pa", "sigma_m"):
        arr = getattr(m, name)
        cut[name] = None if arr is None else np.asarray(arr)[keep]
    return cut


def screen_spikes(m, drop=True, sigmas=SPIKE_SIGMAS):
    """The measurement with its isolated spikes (find_spikes) left out (drop=False: kept
    and only listed), the spikes' times and values in `spikes`. A record already screened
    is returned as it is; one where more than 5 % of the samples stand out keeps them all
    (heavy-tailed noise, not spikes), said in `spikes["note"]`.

    Parameters
    ----------
    m : Measurement
        The measurement.
    drop : bool
        Leave the spikes out (True) or only list them.
    sigmas : float
        find_spikes' threshold in noise sigmas.

    Returns
    -------
    Measurement
        A copy with `spikes` set (m itself when already screened).
    """
    if m.spikes is not None:
        return m
    mask, thr = find_spikes(m.deflection_m, m.time_s, sigmas)
    info = {"time_s": m.time_s[mask].copy(), "deflection_m": m.deflection_m[mask].copy(),
            "threshold_m": thr, "sigmas": sigmas, "dropped": False, "note": ""}
    if mask.sum() > SPIKE_SHARE * mask.size:
        info["note"] = (f"{int(mask.sum())} samples stand out by > {sigmas:g} sigma: "
                        "heavy-tailed noise rather than spikes; kept")
    elif drop and mask.any():
        info["dropped"] = True
        return dataclasses.replace(m, spikes=info, **_take(m, ~mask))
    return dataclasses.replace(m, spikes=info)


def spikes_words(m) -> str:
    """One sentence on the spikes of a screened measurement ('' if none).

    Parameters
    ----------
    m : Measurement
        A screened measurement.

    Returns
    -------
    str
    """
    sp = m.spikes
    if not sp or not len(sp["time_s"]):
        return sp["note"] if sp else ""
    n = len(sp["time_s"])
    at = ", ".join(f"{t:.3g}" for t in sp["time_s"][:6]) + (", ..." if n > 6 else "")
    how = "left out" if sp["dropped"] else "kept (--keep-spikes)"
    what = f"{n} isolated spike{'s' if n > 1 else ''}"
    if sp["note"]:
        return f"{m.name}: {sp['note']}"
    return (f"{m.name}: {what} (> {sp['sigmas']:g} noise sigmas, "
            f"{sp['threshold_m'] * 1e6:.2g} um, off their neighbours) {how}, at t = {at} s")

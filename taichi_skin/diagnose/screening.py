"""Screening: rank the candidates against the data by how much of the residual their
fingerprints explain once the free parameters' directions are projected out (linear algebra
on the fingerprints, no solves; docs/physics.md section 8), and the test of correlated noise.

With weights W = 1/sigma, Q an orthonormal basis of W J and P = I - Q Q^T, an effect's
explained fraction is EF = 1 - |P W r - P W F c|^2 / |P W r|^2 (c with the physical sign)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import compare as cmp
from ..forward import as_measurements, measurement_sigma
from .candidates import one_sided
from .families import (estimate, estimate_se, family_fit, interchangeable, level_of_estimate,
                       nonlinearity)
from .fingerprints import Fingerprints, fingerprint_failures
from .results import Analysis, DiagnoseError, RankEntry
from .rules import MAX_LINEAR_STEP, ar1_consistent


def stack(lst):
    """The per-measurement arrays as one (empty: length 0).

    Parameters
    ----------
    lst : list of numpy.ndarray
        The arrays.

    Returns
    -------
    numpy.ndarray
    """
    return np.concatenate(lst) if lst else np.zeros(0)


def projector(Jw):
    """Orthonormal basis Q of the column space of W J (rank-revealing).

    Parameters
    ----------
    Jw : numpy.ndarray
        (n, k) weighted Jacobian W J.

    Returns
    -------
    numpy.ndarray
        (n, r) Q, r the numerical rank (singular values > 1e-10 x the largest).
    """
    if Jw.shape[1] == 0:
        return np.zeros((Jw.shape[0], 0))
    U, s, _ = np.linalg.svd(Jw, full_matrices=False)
    keep = s > 1e-10 * max(s[0], 1e-300)
    return U[:, keep]


def perp(Q, x):
    """x with its part in the column space of the orthonormal Q removed.

    Parameters
    ----------
    Q : numpy.ndarray
        (n, r) orthonormal columns.
    x : numpy.ndarray
        (n,) or (n, m) vectors.

    Returns
    -------
    numpy.ndarray
        The projected copy.
    """
    return x - Q @ (Q.T @ x) if Q.shape[1] else x.copy()


def _bounded_lstsq(A, b, lower):
    """min |A c - b| with c_j >= 0 where lower[j] (the physical sign), else free."""
    from scipy.optimize import lsq_linear
    if A.shape[1] == 0:
        return np.zeros(0)
    lo = np.where(lower, 0.0, -np.inf)
    if not np.any(lower):
        return np.linalg.lstsq(A, b, rcond=None)[0]
    return lsq_linear(A, b, bounds=(lo, np.full(A.shape[1], np.inf)), method="bvls").x


def _structure(ms, resid, fp):
    """Per measurement: its name, the structure test and the metrics of its residual."""
    out = []
    for m, r in zip(ms, resid):
        proto = m.protocol or fp.scene.schedule
        st = cmp.structure_test(r, m.time_s, cmp.phase_of(m.time_s, proto))
        met = cmp.metrics(m.time_s, m.deflection_m, m.deflection_m - r, proto, m.sigma_m)
        out.append({"name": m.name, "structure": st, "metrics": met})
    return out


def analyse(fp: Fingerprints, measurements=None, top=3) -> Analysis:
    """Rank the candidates against the data (linear algebra on the fingerprints, no solves).

    Parameters
    ----------
    fp : Fingerprints
        The model side (`fingerprints`).
    measurements : list of Measurement, optional
        Data on the same times and protocols as the fingerprints' (default theirs; their
        spikes are listed, not dropped: that would change the times).
    top : int
        How many kinds `top` lists.

    Returns
    -------
    Analysis
        The residual's figures (chi2, RMSE of the model as given and after the linearised
        refit of the free parameters, its structure test per measurement, correlated noise)
        and `ranking`, per candidate (by explained fraction): `explained` (EF, the fraction
        of the residual after projection), `explained_excess` (the fraction of its part
        above the noise: chi2 - (N - n_free)), the chosen columns and coefficients,
        `estimate` (effect parameters, linear) with `estimate_se`, the predicted RMSE, the
        linearised Delta BIC and `nonlinearity`.
    """
    ms = (as_measurements(measurements, drop_spikes=False) if measurements is not None
          else fp.measurements)
    if len(ms) != len(fp.measurements) or any(
            a.time_s.shape != b.time_s.shape or not np.allclose(a.time_s, b.time_s)
            for a, b in zip(ms, fp.measurements)):
        raise DiagnoseError("the data must be sampled at the fingerprints' times (same "
                            "measurements, other values); run fingerprints() for new times")
    s = stack([measurement_sigma(m)[0] for m in ms])
    d = stack([m.deflection_m for m in ms])
    m0 = stack(fp.base)
    J = np.vstack(fp.jac) if fp.jac else np.zeros((d.size, 0))
    N, p = d.size, J.shape[1]
    r = d - m0
    rw = r / s
    Jw = J / s[:, None]
    Q = projector(Jw)
    rp = perp(Q, rw)                          # weighted residual of the linearised base refit
    dtheta = np.linalg.lstsq(Jw, rw, rcond=None)[0] if p else np.zeros(0)
    r_lin = r - J @ dtheta if p else r.copy()
    chi2_actual, chi2_lin = float(rw @ rw), float(rp @ rp)
    excess = chi2_lin - (N - Q.shape[1])        # chi2 above what white noise would leave
    splits = np.cumsum([m.time_s.size for m in ms])[:-1]
    resid_lin = np.split(r_lin, splits)
    per = _structure(ms, resid_lin, fp)
    systematic = any(not e["structure"]["verdict"].startswith("consistent") for e in per)
    pj = _Projected(Q, Jw, rw, rp, s, N, chi2_lin, excess, splits)
    rows = []
    for c in fp.candidates:
        row = _rank_candidate(c, pj)
        row.artefact = bool(getattr(c.cls, "artefact", False))
        row.base_choice = bool(getattr(c.cls, "base_choice", False))
        rows.append(row)
    rows.sort(key=lambda row: -row.explained)
    for i, row in enumerate(rows):
        row.rank = i + 1
    return Analysis(
        n_points=N, noise_m=float(np.sqrt(np.mean(s ** 2))), failed=fingerprint_failures(fp),
        chi2_actual=chi2_actual, chi2_lin=chi2_lin, chi2_excess=excess,
        rmse_actual_m=float(np.sqrt(np.mean(r ** 2))),
        rmse_lin_m=float(np.sqrt(np.mean(r_lin ** 2))), dtheta_ln=dtheta.tolist(),
        residual_lin=resid_lin, residual_actual=np.split(r, splits), per_measurement=per,
        systematic=systematic, ranking=rows, top=[x.kind for x in rows[:top]],
        correlated_noise=correlated_noise(resid_lin, [m.time_s for m in ms]),
        free=list(fp.free), sigma=np.split(s, splits), data_m=[m.deflection_m for m in ms],
        time_s=[m.time_s for m in ms])


def correlated_noise(residuals, times) -> dict:
    """Is a residual that fails the white-noise test short-range correlated laser noise (a
    sensor's internal filter: AR(1), e_i = phi e_i-1 + w_i) rather than a misfit?

    Per measurement: phi = the residual's lag-1 autocorrelation, sigma its std. Consistent
    when 0 < phi <= rules.PHI_MAX (correlation time -dt / ln phi of at most ~10 samples: a creep
    misfit is smooth, phi -> 1), the prewhitened residual r_i - phi r_i-1 passes the
    structure test (a smooth misfit or a pulse survives prewhitening), and the variance of
    the residual's second differences (robust) is within rules.S1_BAND of AR(1)'s
    sigma^2 (6 - 8 phi + 2 phi^2) (the high frequencies are those of the same process).
    The second-difference noise estimate of white noise undercounts such noise
    (by sqrt(1 - 4 phi / 3 + phi^2 / 3)), so its residual looks systematic.

    Parameters
    ----------
    residuals, times : list of numpy.ndarray
        Per measurement: the residual (m) and its times (s).

    Returns
    -------
    dict
        `per_measurement` (consistent, phi, sigma_m, s1_ratio, corr_time_s and the whitened
        residual's Ljung-Box p and verdict) and `consistent` (every measurement is).
    """
    per = []
    for r, t in zip(residuals, times):
        r = np.asarray(r, float)
        rc = r - r.mean()
        if r.size < 20 or not np.any(rc):
            per.append({"consistent": False, "phi": 0.0, "why": "too short"})
            continue
        phi = float(rc[1:] @ rc[:-1] / (rc @ rc))
        sigma = float(np.std(r))
        s1 = 6.0 * cmp.estimate_noise(r) ** 2      # robust variance of second differences
        s1_ratio = s1 / max(sigma ** 2 * (6.0 - 8.0 * phi + 2.0 * phi ** 2), 1e-300)
        white = cmp.structure_test(r[1:] - phi * r[:-1])
        dt = float(np.median(np.diff(np.asarray(t, float))))
        ok = ar1_consistent(phi, white["verdict"], s1_ratio)
        per.append({"consistent": bool(ok), "phi": phi, "sigma_m": sigma, "s1_ratio": s1_ratio,
                    "corr_time_s": -dt / math.log(phi) if 0 < phi < 1 else math.inf,
                    "whitened_ljung_box_p": white["ljung_box_p"],
                    "whitened_verdict": white["verdict"]})
    return {"per_measurement": per, "consistent": bool(per) and all(p["consistent"]
                                                                    for p in per)}


@dataclass
class _Projected:
    """The weighted data of one analysis after projecting out the free parameters."""
    Q: np.ndarray            # orthonormal basis of W J
    Jw: np.ndarray           # W J
    rw: np.ndarray           # W r
    rp: np.ndarray           # P W r
    s: np.ndarray            # sigma per point
    N: int
    chi2_lin: float
    excess: float            # chi2_lin - (N - n_free)
    splits: np.ndarray       # measurement boundaries


def _combos(c, pj: _Projected, Fp) -> list:
    """The candidate's single columns that change the model and its pairs that are not
    collinear."""
    cols = [col for col in c.columns if col.status == "ok"]
    combos = [[col] for col in cols if np.any(Fp[id(col)])]
    for i, j in c.pairs:
        a, b = c.columns[i], c.columns[j]
        if a.status == "ok" and b.status == "ok":
            fa, fb = Fp[id(a)], Fp[id(b)]
            na, nb = np.linalg.norm(fa), np.linalg.norm(fb)
            if na > 0 and nb > 0 and abs(fa @ fb) / (na * nb) < 0.995:   # not collinear
                combos.append([a, b])
    return combos


def _best_combo(c, pj: _Projected, Fp, combos) -> tuple[dict, list]:
    """The combination with the lowest linearised BIC, and each single column's fit."""
    best, singles = None, []
    for combo in combos:
        A = np.column_stack([Fp[id(col)] for col in combo])
        lower = np.array([all(one_sided(c.cls.params[k], col.values[k]) for k in col.amp)
                          for col in combo])
        coef = _bounded_lstsq(A, pj.rp, lower)
        e = pj.rp - A @ coef
        chi2 = float(e @ e)
        ef = 1.0 - chi2 / pj.chi2_lin if pj.chi2_lin > 0 else 0.0
        item = {"combo": combo, "coef": coef, "chi2": chi2, "explained": ef,
                "bic_lin": chi2 + len(combo) * math.log(pj.N), "A": A}
        if len(combo) == 1:
            singles.append({"column": combo[0].label, "explained": ef, "coef": float(coef[0])})
        if best is None or item["bic_lin"] < best["bic_lin"]:
            best = item
    return best, singles


def _rank_candidate(c, pj: _Projected) -> RankEntry:
    """The best column (or pair) of one candidate by linearised BIC, and what it predicts."""
    cols = [col for col in c.columns if col.status == "ok"]
    if not cols:
        return RankEntry(c.kind, c.description,
                         status="every fingerprint run failed: " + c.columns[0].status)
    Q, Jw, rw, rp, s, N = pj.Q, pj.Jw, pj.rw, pj.rp, pj.s, pj.N
    Fw = {id(col): stack(col.curve) / s for col in cols}
    Fp = {k: perp(Q, v) for k, v in Fw.items()}
    combos = _combos(c, pj, Fp)
    if not combos:
        return RankEntry(c.kind, c.description,
                         status="switching it on does not change the model")
    best, singles = _best_combo(c, pj, Fp, combos)
    combo, coef = best["combo"], best["coef"]
    Fc = np.column_stack([Fw[id(col)] for col in combo])
    beta_J = (np.linalg.lstsq(Jw, rw - Fc @ coef, rcond=None)[0] if Jw.shape[1]
              else np.zeros(0))
    e_w = rw - Jw @ beta_J - Fc @ coef
    A_full = np.column_stack([Jw, Fc])
    dof = max(N - A_full.shape[1], 1)
    cov_c = (np.linalg.pinv(A_full.T @ A_full) * float(e_w @ e_w) / dof)[-len(combo):,
                                                                        -len(combo):]
    est = estimate(c, combo, coef)
    se = estimate_se(c, combo, coef, cov_c, est)
    fam = family_fit(c, Fp, rp, Fw)
    ef, chi2_best, how = best["explained"], best["chi2"], "columns"
    if fam is not None:
        for k, v in fam["estimate"].items():     # keep the columns' relative uncertainty
            if k in se and est.get(k) and math.isfinite(se[k]):
                se[k] = abs(se[k] * v / est[k])
        est = fam["estimate"]                    # and the free parameters' step with it
        if Jw.shape[1]:
            beta_J = np.linalg.lstsq(Jw, rw - fam["column_w"], rcond=None)[0]
        ef_fam = 1.0 - fam["chi2"] / pj.chi2_lin if pj.chi2_lin > 0 else 0.0
        if ef_fam > ef and fam["chi2"] + 2 * math.log(N) < best["bic_lin"]:
            ef, chi2_best, how = ef_fam, fam["chi2"], f"interpolated in {fam['param']}"
            e_w = fam["residual"]                # = rw - Jw beta - F c at the optimum beta
    return _entry(c, pj, dict(best, explained=ef, chi2=chi2_best, fit=how, singles=singles,
                               est=est, se=se, beta_J=beta_J, e_w=e_w, Fw=Fw, Fp=Fp,
                               trials=fam["trials"] if fam is not None else []))


def _entry(c, pj: _Projected, b) -> RankEntry:
    """The ranking entry of a candidate's best combination `b`."""
    est, beta_J, combo = b["est"], b["beta_J"], b["combo"]
    gain = pj.chi2_lin - b["chi2"]
    in_range = bool(np.all(np.abs(beta_J) <= MAX_LINEAR_STEP)) and all(
        c.cls.params[k].lower <= v <= c.cls.params[k].upper for k, v in est.items()
        if v != c.cls.params[k].off)
    return RankEntry(
        c.kind, c.description, explained=b["explained"], fit=b["fit"],
        linear_in_range=in_range,
        explained_excess=(float(min(gain / pj.excess, 1.0)) if pj.excess > 0 else 0.0),
        columns=[col.label for col in combo], coef=b["coef"].tolist(), k=len(combo),
        tied=[list(col.amp) for col in combo if len(col.amp) > 1],
        interchangeable=interchangeable(c, b["Fw"]),
        delta_bic_lin=b["bic_lin"] - pj.chi2_lin,
        rmse_pred_m=float(np.sqrt(np.mean((b["e_w"] * pj.s) ** 2))),
        estimate=est, estimate_se=b["se"], singles=b["singles"], dtheta_ln=beta_J.tolist(),
        nonlinearity=nonlinearity(c, b["Fp"]), level_of_estimate=level_of_estimate(c, est),
        explained_curve_m=np.split(pj.s * (pj.rp - b["e_w"]), pj.splits),
        trials=[{"estimate": est_t, "dtheta_ln": (np.linalg.lstsq(
            pj.Jw, pj.rw - col_t, rcond=None)[0].tolist() if pj.Jw.shape[1] else [])}
            for est_t, col_t in b["trials"]])

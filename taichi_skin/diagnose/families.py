"""One candidate's fingerprint columns as estimates: the linear estimate of its parameters
from the chosen columns' coefficients, its standard errors, and the one-parameter family fit
on the columns interpolated in a nonlinear parameter (no solves)."""
from __future__ import annotations

import math

import numpy as np

from .candidates import SCAN_LEVEL, Candidate, from_coefficient, level_of, two_sided_ratio

# ln steps of the extra trials of the first candidate's nonlinear parameter (confirm "linear")
TRIALS = (-0.2, -0.15, -0.1, -0.05, 0.05, 0.1, 0.15, 0.2)


def interchangeable(c: Candidate, Fw) -> list:
    """Amplitude parameters whose own ("alone") columns at one level give the same curves
    (within 1e-3): the data cannot tell them apart, only their pattern (sigma_x and sigma_y
    seen from the jet axis of a lattice symmetric in x and y).

    Parameters
    ----------
    c : Candidate
        The candidate (its effect class's params, amplitude and shape names, columns).
    Fw : dict
        id(column) -> its weighted fingerprint (numpy.ndarray).

    Returns
    -------
    list of list of str
        Pairs of amplitude parameter names.
    """
    alone = [col for col in c.columns if len(col.amp) == 1 and not col.shape
             and len(c.amp) > 1 and id(col) in Fw]
    out = []
    for i, a in enumerate(alone):
        for b in alone[i + 1:]:
            fa, fb = Fw[id(a)], Fw[id(b)]
            if a.level == b.level and np.linalg.norm(fa) > 0 and \
                    np.linalg.norm(fa - fb) <= 1e-3 * np.linalg.norm(fa):
                out.append([a.amp[0], b.amp[0]])
    return out


def estimate(c: Candidate, combo, coef) -> dict:
    """Effect parameter values from the coefficients of the chosen columns (linear).

    One column: each amplitude parameter scaled from its level by c, shape values as in the
    column. Two scan points of a shape parameter q: amplitude from c1 + c2, q from the
    coefficient-weighted geometric mean. Two single-parameter columns: each on its own.

    Parameters
    ----------
    c : Candidate
        The candidate (its effect class's params, amplitude and shape names, columns).
    combo : sequence of Column
        The chosen columns (one or two).
    coef : array_like
        Their coefficients in the linear fit.

    Returns
    -------
    dict of str to float
        Effect parameter values (their units).
    """
    vals = dict(combo[0].values)
    coef = np.asarray(coef, float)
    qs = set(combo[0].shape) | (set(combo[1].shape) if len(combo) > 1 else set())
    if len(combo) == 2 and combo[0].amp == combo[1].amp and qs:
        q = next(iter(qs))
        v = [col.shape.get(q, c.cls.params[q].typical) for col in combo]
        w = np.maximum(coef, 0.0)
        tot = float(w.sum())
        if tot > 0:
            vals[q] = float(math.exp(sum(wi * math.log(vi) for wi, vi in zip(w, v)) / tot))
        for a in combo[0].amp:
            vals[a] = from_coefficient(c.cls.params[a], combo[0].values[a], tot)
    else:
        for col, cf in zip(combo, coef):
            for a in col.amp:
                vals[a] = from_coefficient(c.cls.params[a], col.values[a], float(cf))
            vals.update(col.shape)
    return {k: float(v) for k, v in vals.items()}


def _family(c: Candidate, Fp) -> tuple:
    """The candidate's columns that sample one nonlinear family, as (parameter, nodes):
    the scan of a shape parameter at SCAN_LEVEL, else the levels of a single amplitude
    parameter. nodes: [(ln value, projected weighted column, column)], sorted."""
    if c.shape:
        q = c.shape[0]
        p = c.cls.params[q]
        fam = [col for col in c.columns if id(col) in Fp and col.level == SCAN_LEVEL
               and col.amp == tuple(c.amp) and set(col.shape) <= {q}]
        nodes = sorted(((math.log(col.shape.get(q, p.typical)), Fp[id(col)], col)
                        for col in fam), key=lambda x: x[0])
        return q, nodes
    if len(c.amp) == 1:
        a = c.amp[0]
        p = c.cls.params[a]
        fam = [col for col in c.columns if id(col) in Fp and not col.shape
               and col.amp == (a,) and col.values[a] > 0]
        if p.log and p.off == 0:
            nodes = sorted(((math.log(col.values[a]), Fp[id(col)], col) for col in fam),
                           key=lambda x: x[0])
            return a, nodes
        if two_sided_ratio(p):           # x = ln(a / off), the model itself at x = 0: 0
            nodes = [(math.log(col.values[a] / p.off), Fp[id(col)], col) for col in fam]
            nodes.append((0.0, np.zeros_like(nodes[0][1]), None))
            return a, sorted(nodes, key=lambda x: x[0])
    return None, []


def _interp_family(nodes, x):
    """Piecewise-quadratic (Lagrange, the 3 nearest nodes) interpolation in x; beyond the
    nodes the end node's vector."""
    xs = [n[0] for n in nodes]
    if x <= xs[0]:
        return nodes[0][1]
    if x >= xs[-1]:
        return nodes[-1][1]
    i = int(np.clip(np.searchsorted(xs, x), 1, len(xs) - 2))
    (x0, g0, _), (x1, g1, _), (x2, g2, _) = nodes[i - 1:i + 2]
    l0 = (x - x1) * (x - x2) / ((x0 - x1) * (x0 - x2))
    l1 = (x - x0) * (x - x2) / ((x1 - x0) * (x1 - x2))
    l2 = (x - x0) * (x - x1) / ((x2 - x0) * (x2 - x1))
    return l0 * g0 + l1 * g1 + l2 * g2


def family_fit(c: Candidate, Fp, rp, Fw=None) -> dict | None:
    """A nonlinear one-parameter fit on the fingerprints themselves (no solve).

    Shape family (tau2 at SCAN_LEVEL): min over (A >= 0, x = ln q) of |rp - A G(x)|, G the
    columns interpolated in x. Amplitude family (the levels of one parameter a): the model is
    a H(ln a) with H = column / level value interpolated (constant for an effect linear in a,
    so the minimum is then the linear estimate), min over ln a, a factor 4 beyond the
    levels allowed. Returns the estimate, its chi2 and the parameter, or None.

    Parameters
    ----------
    c : Candidate
        The candidate (its effect class's params, amplitude and shape names, columns).
    Fp : dict
        id(column) -> its projected, weighted fingerprint (numpy.ndarray).
    rp : numpy.ndarray
        The projected, weighted residual.
    Fw : dict or None
        id(column) -> the weighted fingerprint, not projected; when given, the fitted column
        and trial points are added.

    Returns
    -------
    dict or None
        estimate, chi2, x (the parameter's value), param, residual, trials (and column_w with
        `Fw`); None without a family of three or more nodes, or when the amplitude wants to
        leave the levels.
    """
    q, nodes = _family(c, Fp)
    if q is None or len(nodes) < 3:
        return None
    shape = q in c.shape
    ratio = not shape and two_sided_ratio(c.cls.params[q])
    per_unit = not shape and not ratio
    if per_unit:                                    # per unit of the parameter
        nodes = [(x, g / math.exp(x), col) for x, g, col in nodes]

    def chi(x):
        G = _interp_family(nodes, x)
        if shape:
            gg = float(G @ G)
            A = max(float(rp @ G) / gg, 0.0) if gg > 0 else 0.0
        else:
            A = 1.0 if ratio else math.exp(x)
        e = rp - A * G
        return float(e @ e), A

    lo, hi = nodes[0][0], nodes[-1][0]
    if per_unit:               # a ratio's end nodes are held beyond them: no extension
        lo, hi = lo - math.log(4.0), hi + math.log(4.0)
    grid = np.linspace(lo, hi, 201)
    vals = [chi(x)[0] for x in grid]
    k = int(np.argmin(vals))
    a_, b_ = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    g = (math.sqrt(5) - 1) / 2
    for _ in range(40):                                  # golden section
        x1, x2 = b_ - g * (b_ - a_), a_ + g * (b_ - a_)
        if chi(x1)[0] < chi(x2)[0]:
            b_ = x2
        else:
            a_ = x1
    xs = 0.5 * (a_ + b_)
    if not shape and min(xs - lo, hi - xs) < 1e-3:
        return None            # the amplitude wants to leave the levels: the linear estimate
    col = next(n[2] for n in nodes if n[2] is not None)
    off = c.cls.params[q].off if ratio else 1.0

    def estimate_at(x):
        A = chi(x)[1]
        est = dict(col.values)
        est[q] = float(off * math.exp(x))
        if shape:
            for a in c.amp:
                est[a] = from_coefficient(c.cls.params[a], col.values[a], A)
        return {k_: float(v) for k_, v in est.items()}

    chi2, A = chi(xs)
    e = rp - A * _interp_family(nodes, xs)
    out = {"estimate": estimate_at(xs), "chi2": chi2, "x": float(math.exp(xs)), "param": q,
           "residual": e, "trials": []}
    if Fw is not None:                    # the same interpolation, not projected
        unp = [(x, (Fw[id(col)] if col is not None else 0.0 * g)
                / (math.exp(x) if per_unit else 1.0), col) for x, g, col in nodes]
        col_at = lambda x: chi(x)[1] * _interp_family(unp, x)  # noqa: E731
        out["column_w"] = col_at(xs)
        out["trials"] = [(estimate_at(xs + d), col_at(xs + d)) for d in TRIALS]
    return out


def estimate_se(c: Candidate, combo, coef, cov_c, est) -> dict:
    """Standard errors of the estimated parameters: the coefficients' covariance propagated
    through estimate (numerical derivative). Parameters the columns do not estimate
    (a shape at a single scan point) get nan.

    Parameters
    ----------
    c : Candidate
        The candidate (its effect class's params, amplitude and shape names, columns).
    combo : sequence of Column
        The chosen columns.
    coef : array_like
        Their coefficients.
    cov_c : numpy.ndarray
        The coefficients' covariance.
    est : dict of str to float
        The estimate at `coef` (estimate()).

    Returns
    -------
    dict of str to float
        Standard error per parameter of `est` (its unit; nan where not estimated).
    """
    coef = np.asarray(coef, float)
    keys = list(est)
    G = np.zeros((len(keys), coef.size))
    for j in range(coef.size):
        h = 1e-6 * max(abs(coef[j]), 1e-3)
        cp = coef.copy()
        cp[j] += h
        e2 = estimate(c, combo, cp)
        G[:, j] = [(e2[k] - est[k]) / h for k in keys]
    var = np.einsum("ij,jk,ik->i", G, cov_c, G)
    out = {}
    for i, k in enumerate(keys):
        out[k] = float(math.sqrt(max(var[i], 0.0))) if np.any(G[i]) else math.nan
    return out


def level_of_estimate(c: Candidate, est) -> float:
    """How far out the linear estimate lies, in units of the typical size (the largest
    fingerprint level, 1): the largest |s| of its amplitude parameters (level_value's s).

    Parameters
    ----------
    c : Candidate
        The candidate (its effect class's params, amplitude and shape names, columns).
    est : dict of str to float
        The linear estimate (its units).

    Returns
    -------
    float
        The largest |s|, 0 when none is finite.
    """
    levels = [abs(level_of(c.cls.params[q], est[q])) for q in c.amp
              if math.isfinite(est.get(q, math.nan))
              and c.cls.params[q].typical != c.cls.params[q].off]
    return max(levels, default=0.0)



def nonlinearity(c: Candidate, Fp) -> list:
    """|F(s1) - (s1/s2) F(s2)| / |F(s1)| between consecutive levels of the joint column.

    Parameters
    ----------
    c : Candidate
        The candidate (its effect class's params, amplitude and shape names, columns).
    Fp : dict
        id(column) -> its fingerprint (numpy.ndarray).

    Returns
    -------
    list of dict
        One per pair of consecutive levels: levels (s1, s2) and eta.
    """
    out = []
    lev = [col for col in c.columns if not col.shape and col.amp == tuple(c.amp)
           and col.status == "ok" and col.level > 0]
    for a, b in zip(lev[:-1], lev[1:]):
        fa, fb = Fp.get(id(a)), Fp.get(id(b))
        if fa is None or fb is None or not np.any(fa):
            continue
        out.append({"levels": (a.level, b.level),
                    "eta": float(np.linalg.norm(fa - (a.level / b.level) * fb) /
                                 np.linalg.norm(fa))})
    return out

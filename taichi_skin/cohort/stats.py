"""Between-group comparison of fitted parameters: the difference of the group means with its
95 % confidence interval (Welch), Welch's t test and, for small groups, the Mann-Whitney
rank test (exact p), per parameter and group column (docs/cohort.md, "cohort.md")."""
from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations

import numpy as np

from .results import ROW_OK, RowRecord

SMALL_GROUP = 10          # fewer subjects than this in a group: read the rank test
LEVEL = 0.95


@dataclass(frozen=True)
class GroupDifference:
    """level_b minus level_a of one parameter: means, difference, 95 % CI, two p values."""
    parameter: str
    column: str
    level_a: str
    level_b: str
    n_a: int
    n_b: int
    mean_a: float
    mean_b: float
    difference: float
    ci_low: float
    ci_high: float
    welch_p: float
    rank_p: float
    small: bool                       # a group under SMALL_GROUP subjects


def levels(records: list[RowRecord], column: str) -> list[str]:
    """The labels of a group column, in the order they first appear.

    Parameters
    ----------
    records : list of RowRecord
        The cohort's rows.
    column : str
        A group column of the manifest.

    Returns
    -------
    list of str
        The labels ("" for a row without the column).
    """
    return list(dict.fromkeys(r.groups.get(column, "") for r in records))


def values_by_level(records: list[RowRecord], parameter: str, column: str) -> dict:
    """{label: [fitted value of each ok row that has the parameter]}.

    Parameters
    ----------
    records : list of RowRecord
        The cohort's rows; failed rows and non-finite values are left out.
    parameter : str
        A fitted parameter name.
    column : str
        A group column of the manifest.

    Returns
    -------
    dict of str to list of float
        Label -> fitted values (the parameter's unit); every label of `column` is a key.
    """
    out: dict[str, list[float]] = {lv: [] for lv in levels(records, column)}
    for r in records:
        if r.status != ROW_OK or r.summary is None:
            continue
        for e in r.summary.estimates:
            if e.name == parameter and math.isfinite(e.value):
                out[r.groups.get(column, "")].append(e.value)
    return out


def difference(a, b, parameter="", column="", level_a="", level_b="") -> GroupDifference:
    """b - a: Welch interval and test, Mann-Whitney U (two-sided); NaN where a group has fewer
    than two values.

    Parameters
    ----------
    a, b : array_like
        The values of the two groups (the parameter's unit).
    parameter, column, level_a, level_b : str
        Labels carried into the result.

    Returns
    -------
    GroupDifference
        Means, b - a with its interval at LEVEL, Welch and Mann-Whitney p-values, and whether
        a group is under SMALL_GROUP.
    """
    from scipy import stats
    a, b = np.asarray(a, float), np.asarray(b, float)
    ma = float(a.mean()) if a.size else math.nan
    mb = float(b.mean()) if b.size else math.nan
    lo = hi = p_t = p_u = math.nan
    if a.size >= 2 and b.size >= 2:
        va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
        se = math.sqrt(va + vb)
        if se > 0:
            dof = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
            q = float(stats.t.ppf(0.5 + LEVEL / 2, dof))
            lo, hi = mb - ma - q * se, mb - ma + q * se
            p_t = float(2 * stats.t.sf(abs(mb - ma) / se, dof))
        p_u = float(stats.mannwhitneyu(b, a, alternative="two-sided").pvalue)
    return GroupDifference(parameter, column, level_a, level_b, int(a.size), int(b.size), ma,
                           mb, mb - ma, lo, hi, p_t, p_u,
                           min(a.size, b.size) < SMALL_GROUP)


def compare_groups(records: list[RowRecord], parameters: list[str],
                   columns: tuple) -> list[GroupDifference]:
    """Every pair of labels of every group column, for every parameter.

    Parameters
    ----------
    records : list of RowRecord
    parameters : list of str
    columns : tuple of str
        The group columns.

    Returns
    -------
    list of GroupDifference
    """
    out = []
    for col in columns:
        for p in parameters:
            vals = values_by_level(records, p, col)
            for la, lb in combinations([k for k, v in vals.items() if v], 2):
                out.append(difference(vals[la], vals[lb], p, col, la, lb))
    return out

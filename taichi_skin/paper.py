"""The seed paper's published figures (paper_targets.toml): Table 1's trial sets, the maximum
deflections and ratios of section 3.2 (docs/physics.md)."""
from __future__ import annotations

import os
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib


def targets(path=None) -> dict:
    """paper_targets.toml as a dict: from `path`, $TAICHI_SKIN_PAPER_TARGETS, the copy shipped
    in the package, or ../shared of a checkout, the first that exists.

    Parameters
    ----------
    path : str, Path or None
        An explicit paper_targets.toml, tried first.

    Returns
    -------
    dict
        The parsed TOML.

    Raises
    ------
    FileNotFoundError
        When none of the candidates exists.
    """
    cands = [Path(path)] if path else []
    if os.environ.get("TAICHI_SKIN_PAPER_TARGETS"):
        cands.append(Path(os.environ["TAICHI_SKIN_PAPER_TARGETS"]))
    here = Path(__file__).resolve()
    cands += [here.parent / "data" / "paper_targets.toml",      # a copy shipped with the package
              here.parents[2] / "shared" / "paper_targets.toml",
              here.parents[1] / "shared" / "paper_targets.toml"]
    for c in cands:
        if c.is_file():
            return tomllib.loads(c.read_text(encoding="utf-8"))
    raise FileNotFoundError("paper_targets.toml not found (looked in "
                            f"{', '.join(map(str, cands))}); set TAICHI_SKIN_PAPER_TARGETS")


_PAPER_SETS = {"young": {"set2": "young_set2", "set3": "young_set3", "set5": None},
               "elderly": {"set101": "elderly_set101", "set102": "elderly_set102",
                           "set111": None}}


def _paper_table(subject, path):
    if subject not in _PAPER_SETS:
        raise ValueError(f"subject {subject!r}; allowed: {', '.join(_PAPER_SETS)}")
    t = targets(path)
    mat = t["material"]
    return {name: (mat["other_sets"][k] if k else mat[subject])
            for name, k in _PAPER_SETS[subject].items()}, mat["common"]["nu"]


def paper_sets(subject: str, path=None) -> dict[str, dict]:
    """Table 1's trial sets of a subject ("young": set2, set3, set5; "elderly": set101,
    set102, set111) as scene overrides: per-layer E_i as E_inf_MPa, one E1 and eta_d (and
    nu = 0.45) in every layer (docs/physics.md section 5).

    Parameters
    ----------
    subject : str
        "young" or "elderly".
    path : str, Path or None
        paper_targets.toml to read (see targets).

    Returns
    -------
    dict of str to dict
        Set name -> dotted scene-key overrides (MPa, MPa s).
    """
    table, nu = _paper_table(subject, path)
    out = {}
    for name, s in table.items():
        ov = {}
        for layer, E in s["E_MPa"].items():
            ov[f"layers.{layer}.E_inf_MPa"] = float(E)
            ov[f"layers.{layer}.E1_MPa"] = float(s["E1_MPa"])
            ov[f"layers.{layer}.eta_d_MPa_s"] = float(s["eta_d_MPa_s"])
            ov[f"layers.{layer}.nu"] = float(nu)
        out[name] = ov
    return out


def paper_relative_errors(subject: str, path=None) -> dict[str, float]:
    """The paper's relative error (Eq. 11) of each trial set of Table 1.

    Parameters
    ----------
    subject : str
        "young" or "elderly".
    path : str, Path or None
        paper_targets.toml to read (see targets).

    Returns
    -------
    dict of str to float
        Set name -> relative error (dimensionless).
    """
    table, _ = _paper_table(subject, path)
    return {name: float(s["relative_error"]) for name, s in table.items()}

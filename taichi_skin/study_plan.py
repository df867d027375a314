"""The plan of the paper's dwell-time study (seed paper section 3.2): its subjects, dwells,
scene names, the paper's keys, and the open modelling choices run as variants (docs/study.md).
Shared by the study's runner (study.py) and its report (study_report.py)."""
from __future__ import annotations

import math
from pathlib import Path

DWELLS = (0.1, 0.5, 1.0, 2.0, 100.0)
SUBJECTS = ("young", "elderly")
IN_VIVO = {"young": "young_in_vivo", "elderly": "elderly_in_vivo"}
PAPER_YOUNG_MM = 1.038
VARIANT_RETURN_S = 1.0          # the variants need the peak only: a short return
WIDTHS_MM = (0.9, 1.1)          # the width scan around a = 1 mm


def dwell_tag(dwell: float) -> str:
    """0.1 -> '0_1s', 100 -> '100s' (scene file names and paper_targets keys).

    Parameters
    ----------
    dwell : float
        Dwell time (s).

    Returns
    -------
    str
        The tag.
    """
    return f"{dwell:g}".replace(".", "_") + "s"


def paper_key(dwell: float) -> str:
    """0.1 -> 'dwell_0_1_s' (the keys of paper_targets.toml).

    Parameters
    ----------
    dwell : float
        Dwell time (s).

    Returns
    -------
    str
        The key.
    """
    return "dwell_" + f"{dwell:g}".replace(".", "_") + "_s"


def scenes_dir() -> Path:
    d = Path(__file__).resolve().parents[1] / "scenes"
    if not (d / "young_dwell_1s.toml").is_file():
        raise FileNotFoundError(f"{d}: the dwell scenes (young_dwell_1s.toml, ...) are not "
                                "there; run from a checkout of taichi-skin")
    return d


def scene_name(subject: str, dwell: float | None) -> str:
    """The study scene of a subject at a dwell, or its in vivo protocol.

    Parameters
    ----------
    subject : str
        "young" or "elderly".
    dwell : float or None
        Dwell time (s); None: the subject's in vivo protocol.

    Returns
    -------
    str
        The scene's name (its file in scenes_dir() without .toml).
    """
    return IN_VIVO[subject] if dwell is None else f"{subject}_dwell_{dwell_tag(dwell)}"


def variants(subject: str, tg: dict, widths=WIDTHS_MM) -> dict[str, dict]:
    """The open choices, each changed alone from the documented reading: name -> overrides.

    Parameters
    ----------
    subject : str
        "young" or "elderly".
    tg : dict
        The paper's targets (paper.targets()); its material.<subject>.E_inf_MPa is used.
    widths : sequence of float
        Jet widths a (mm) to scan, one variant each.

    Returns
    -------
    dict of str to dict
        Variant name -> dotted scene-key overrides.
    """
    e_inf = tg["material"][subject]["E_inf_MPa"]
    out = {"one_E_inf": {"material.E_inf_MPa": e_inf},
           "linear_pressure": {"schedule.ramp_shape": "linear_pressure"},
           "sigma_width": {"jet.width_convention": "sigma"},
           "eta_v_inf": {"material.eta_v_MPa_s": math.inf}}
    for w in widths:
        out[f"a_{w:g}mm"] = {"jet.width_mm": w}
    return out

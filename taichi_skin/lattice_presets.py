"""The lattice presets of both geometries, their ladders from coarse to fine, and which keys of
a lattice depart from its preset (what a written scene keeps when the preset changes)."""
from dataclasses import fields

from .scene_schema import LatticeSpec

LATTICE_PRESETS = {
    "tiny": dict(nx=4, dx0_mm=1.0, cells_z=dict(SC=2, VE=1, DE=2, HY=4), hy_growth=1.5),
    "coarse": dict(nx=12, dx0_mm=0.35, cells_z=dict(SC=2, VE=2, DE=4, HY=8), hy_growth=1.35),
    "standard": dict(nx=32, dx0_mm=0.12, cells_z=dict(SC=2, VE=2, DE=6, HY=16), hy_growth=1.18),
    "fine": dict(nx=48, dx0_mm=0.08, cells_z=dict(SC=2, VE=4, DE=10, HY=24), hy_growth=1.12),
    # axisymmetric ring lattices (rev.geometry "axisymmetric"), nx = cells along r: nested
    # refinements by 2 in r and z (the 10 um top layer keeps 2 cells), grading ratios by
    # square roots (docs/verification.md (f): convergence, the converged preset's error)
    "axi_tiny": dict(nx=6, dx0_mm=0.5, cells_z=dict(SC=2, VE=1, DE=2, HY=4), hy_growth=1.5),
    "axi_coarse": dict(nx=32, dx0_mm=0.12, cells_z=dict(SC=2, VE=2, DE=8, HY=16),
                       hy_growth=1.4 ** 0.5),
    "axi_converged": dict(nx=64, dx0_mm=0.06, cells_z=dict(SC=2, VE=4, DE=16, HY=32),
                          hy_growth=1.4 ** 0.25),
    "axi_fine": dict(nx=128, dx0_mm=0.03, cells_z=dict(SC=2, VE=8, DE=32, HY=64),
                     hy_growth=1.4 ** 0.125),
}
LATTICE_PRESET_NAMES = (*LATTICE_PRESETS, "custom")
GEOMETRIES = ("quarter", "axisymmetric")


# each geometry's presets from coarse to fine: the fit's check and the diagnosis's floor
# use the next one
LATTICE_LADDERS = {"quarter": ("tiny", "coarse", "standard", "fine"),
                   "axisymmetric": ("axi_tiny", "axi_coarse", "axi_converged", "axi_fine")}
FINER_PRESET = {a: b for ladder in LATTICE_LADDERS.values() for a, b in zip(ladder, ladder[1:])}
LOOP_LATTICE = "axi_converged"     # the measurement loop's default lattice (converged)


def preset_geometry(preset: str) -> str | None:
    """The geometry a lattice preset is made for.

    Parameters
    ----------
    preset : str
        A lattice preset name, or "custom".

    Returns
    -------
    str or None
        "quarter" or "axisymmetric"; None for custom (rev.geometry says).
    """
    if preset == "custom":
        return None
    return "axisymmetric" if preset.startswith("axi_") else "quarter"


def preset_departures(lat: LatticeSpec) -> list[tuple[str, object]]:
    """The [lattice] keys whose values differ from the preset's own.

    A written scene (and an overridden one) then follows a later `lattice.preset` change (a
    finer check, the error floor) instead of pinning the old preset's cells; keys set apart
    from the preset stay explicit.

    Parameters
    ----------
    lat : LatticeSpec
        The lattice of a scene.

    Returns
    -------
    list of (str, object)
        ("preset", name) first, then every departing key and its value; every key for a
        custom lattice.
    """
    items = [(f.name, getattr(lat, f.name)) for f in fields(lat)]
    base = LATTICE_PRESETS.get(lat.preset)
    if base is None:                                     # custom: every key
        return items
    out = [("preset", lat.preset)]
    for k, v in items:
        ref = lat.nx if k == "ny" else base.get(k)     # ny defaults to nx
        if k != "preset" and v != ref:
            out.append((k, v))
    return out

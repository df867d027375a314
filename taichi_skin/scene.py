"""Scenes: the dataclasses every module reads (docs/design.md) and the TOML loader building them.

A scene file maps one to one onto the dataclasses below. Keys carry their unit in the name and are
kept as written (mm, MPa, NL/min); SI values come from the helper properties (`Layer.E_inf_Pa`,
`Jet.a_m`, `Scene.depth_m`, ...).

Loading (`load_scene`):
- `extends = "parent.toml"` or `extends = ["a.toml", "b.toml"]` (merged left to right), paths
  relative to the file, under the top scene's folder or the shipped scenes (`allow_any_path`
  for others). Tables are deep-merged and this file wins; arrays (`effects` included) are
  replaced whole. A bare name (`young_in_vivo`) that is no file names a shipped scene.
- A scene file's effects are resolved when it loads (a user effect file is Python code and
  runs then; it must lie under the scene's folder too) and their parameters checked against
  the effects' `Param` bounds; a dict scene (a fit's member) is checked for finite values only.
- `overrides` (flat dotted keys, `{"layers.HY.E_inf_MPa": 0.003}`) are applied to the merged raw
  dict before validation; the value None deletes a key.
- TOML has no null: `eta_v_MPa_s = "tau_d"` spells the default None (tau_v = tau_d), so a file can
  undo a parent's eta_v.

Every problem raises `SceneError` with one line `<source>: <dotted.key>: <problem>; allowed: <...>`.
List elements are named `key[i]` in messages (`effects[0].kind`).

z nodes (`z_node_depths_m`, shared with the lattice): uniform inside every layer but the last
(bottom, HY); the last layer is split at its middle into two halves of cells/2 cells, the upper
half geometric with ratio `hy_growth` (smallest cell at the DE-HY interface), the lower uniform. So every layer interface, the middle
of every layer with an even cell count and the middle of HY are exact nodes.
"""
import copy
import json
import math
import re
import types
import typing
import warnings
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib


class SceneError(ValueError):
    """A scene file or dict that cannot be used; the message is one line naming the key."""


# --- the contract (docs/design.md) -----------------------------------------------------------

@dataclass
class Layer:
    """One skin layer with its Zener parameters; Scene.layers is ordered top to bottom."""
    name: str
    thickness_mm: float
    E_inf_MPa: float            # this layer's long-term modulus (the paper's E_i)
    E1_MPa: float               # Maxwell branch; 0 = elastic layer
    eta_d_MPa_s: float
    eta_v_MPa_s: float | None   # None: tau_v = tau_d; inf: no volumetric relaxation
    nu: float
    cells: int                  # cells through the thickness (lattice.cells_z)

    @property
    def E_inf_Pa(self) -> float:
        return self.E_inf_MPa * 1e6

    @property
    def E1_Pa(self) -> float:
        return self.E1_MPa * 1e6

    @property
    def eta_d_Pa_s(self) -> float:
        return self.eta_d_MPa_s * 1e6

    @property
    def eta_v_Pa_s(self) -> float | None:
        return None if self.eta_v_MPa_s is None else self.eta_v_MPa_s * 1e6

    @property
    def G_inf_Pa(self) -> float:
        return self.E_inf_Pa / (2 * (1 + self.nu))

    @property
    def K_inf_Pa(self) -> float:
        return self.E_inf_Pa / (3 * (1 - 2 * self.nu))

    @property
    def G1_Pa(self) -> float:
        return self.E1_Pa / (2 * (1 + self.nu))

    @property
    def K1_Pa(self) -> float:
        return self.E1_Pa / (3 * (1 - 2 * self.nu))

    @property
    def tau_d_s(self) -> float:
        """eta_d / (2 G1); inf for an elastic layer (E1 = 0)."""
        return math.inf if self.E1_MPa == 0 else self.eta_d_Pa_s / (2 * self.G1_Pa)

    @property
    def tau_v_s(self) -> float:
        """eta_v / (3 K1); tau_d when eta_v is None, inf when eta_v is inf or E1 = 0."""
        if self.eta_v_MPa_s is None:
            return self.tau_d_s
        if math.isinf(self.eta_v_MPa_s) or self.E1_MPa == 0:
            return math.inf
        return self.eta_v_Pa_s / (3 * self.K1_Pa)


@dataclass
class LatticeSpec:
    """Preset values with any [lattice] key overriding them (LATTICE_PRESETS)."""
    preset: str
    nx: int
    ny: int
    dx0_mm: float               # first x-y cell at the jet axis, geometric growth outwards
    cells_z: dict[str, int]
    hy_growth: float            # ratio of the HY cells, see z_node_depths_m


@dataclass
class Jet:
    flux_nl_min: float = 20.0
    nozzle_diameter_mm: float = 2.0
    standoff_mm: float = 10.0
    rho_n_kg_m3: float = 1.293
    profile: str = "gaussian"
    width_mm: float = 1.0
    width_convention: str = "a"               # "a": exp(-(r/a)^2); "sigma": exp(-r^2/(2 s^2))
    follower: bool = False
    peak_pressure_Pa: float | None = None     # override of 0.5 rho (Q/A)^2

    def peak_pressure(self, flux_nl_min: float | None = None) -> float:
        """Stagnation pressure 0.5 rho (Q/A)^2 in Pa at flux_nl_min (default: the set point)."""
        q = (self.flux_nl_min if flux_nl_min is None else flux_nl_min) / 60000.0  # m3/s
        area = math.pi * (self.nozzle_diameter_mm * 1e-3) ** 2 / 4
        return 0.5 * self.rho_n_kg_m3 * (q / area) ** 2

    @property
    def peak_pressure_Pa_effective(self) -> float:
        """The override peak_pressure_Pa if set, else the pressure from the flux."""
        return self.peak_pressure() if self.peak_pressure_Pa is None else self.peak_pressure_Pa

    @property
    def a_m(self) -> float:
        """Width as the `a` of exp(-(r/a)^2), in m; a sigma width s converts as a = sqrt(2) s."""
        w = self.width_mm * 1e-3
        return math.sqrt(2.0) * w if self.width_convention == "sigma" else w


@dataclass
class Schedule:
    ramp_s: float = 9.1
    ramp_shape: str = "linear_flux"
    ramp_table: list[tuple[float, float]] | None = None  # (t_s, flux fraction) for "table"
    dwell_s: float = 1.0
    return_s: float = 14.0
    dt_ramp_s: float = 0.1
    dt_dwell_s: float = 0.001
    dt_return_s: float = 1.0
    return_growth: float = 1.0                # geometric growth of dt in the return; 1 = fixed
    dt_return_first_s: float | None = None    # None: the stepper's default (dt_dwell_s * 10)
    adaptive: bool = False
    adaptive_tol: float = 2e-3                # local error per step, relative to the peak deflection
    dt_min_s: float = 1e-4
    dt_max_s: float = 100.0

    @property
    def total_s(self) -> float:
        """End time of the protocol: ramp + dwell + return."""
        return self.ramp_s + self.dwell_s + self.return_s


@dataclass
class Probes:
    names: list[str]
    depth_mm: list[float]


@dataclass
class Outputs:
    directory: str = "outputs"
    snapshot_times_s: list[float] = field(default_factory=list)
    formats: list[str] = field(default_factory=lambda: ["csv", "json", "xdmf", "png"])
    fields_every: int = 0


@dataclass
class Solver:
    tolerance: float = 1e-6
    residual_floor_N: float = 1e-9
    max_iterations: int = 3000
    preconditioner: str = "auto"     # "auto": direct on the axisymmetric lattice, else multigrid
    multigrid_backend: str = "auto"      # taichi (device kernels), host (scipy), auto
    multigrid_sweeps: int = 0            # z-line Gauss-Seidel sweeps per level and side
                                         # (0: auto, 2 for one member above 40,000 dofs, else 4)
    dr_backend: str = "auto"             # device (Taichi kernels), host (numpy), auto
    check_every: int = 0                 # device loop: residual norms read every k its
                                         # (0: auto, 1 on the CPU, 4 on a GPU)
    adaptive_bounds: bool = True         # refine l_min / l_max from the iterates (section 6)
    arch: str = "cpu"
    precision: str = "f64"
    kinematics: str = "large"


@dataclass
class EffectSpec:
    kind: str
    params: dict[str, float]


@dataclass
class Scene:
    name: str
    source: str | None = field(compare=False)  # where it came from; not part of equality
    size_mm: tuple[float, float, float]
    layers: list[Layer]
    lattice: LatticeSpec
    jet: Jet
    schedule: Schedule
    probes: Probes
    outputs: Outputs
    solver: Solver
    effects: list[EffectSpec]
    geometry: str = "quarter"       # "quarter" (3-D box) | "axisymmetric" (ring lattice)

    @property
    def depth_m(self) -> float:
        """Total thickness of the layer stack."""
        return _bounds_mm([l.thickness_mm for l in self.layers])[-1] * 1e-3

    @property
    def layer_tops_m(self) -> list[float]:
        """Depth below the top surface of each layer's top, top to bottom (first 0)."""
        return [b * 1e-3 for b in _bounds_mm([l.thickness_mm for l in self.layers])[:-1]]

    def layer(self, name: str) -> Layer:
        return next(l for l in self.layers if l.name == name)


# --- choices and presets -----------------------------------------------------------------------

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
    """The geometry a lattice preset is made for (None for custom: rev.geometry says)."""
    if preset == "custom":
        return None
    return "axisymmetric" if preset.startswith("axi_") else "quarter"
PROFILES = ("gaussian",)
WIDTH_CONVENTIONS = ("a", "sigma")
RAMP_SHAPES = ("linear_flux", "linear_pressure", "table")
PRECONDITIONERS = ("auto", "diagonal", "line", "multigrid", "direct")
MG_BACKENDS = ("auto", "taichi", "host")
DR_BACKENDS = ("auto", "device", "host")
ARCHS = ("cpu", "cuda", "vulkan", "auto")
PRECISIONS = ("f64", "f32")
KINEMATICS = ("large", "small")
FORMATS = ("csv", "json", "xdmf", "png")

TOP_KEYS = ("name", "rev", "material", "layers", "lattice", "jet", "schedule", "probes",
            "outputs", "solver", "effects")
MATERIAL_KEYS = ("E_inf_MPa", "E1_MPa", "eta_d_MPa_s", "eta_v_MPa_s", "nu")
LAYER_KEYS = ("thickness_mm", *MATERIAL_KEYS)
LATTICE_KEYS = ("preset", "nx", "ny", "dx0_mm", "cells_z", "hy_growth")
DX0_MIN_MM = 1e-3
PROBE_TOL_MM = 1e-6  # a probe must sit within 1 nm of a node depth
NUMBER = "a number (int or float; bool is not a number)"


# --- errors and typed reads ----------------------------------------------------------------------

def _fail(src: str, key: str, problem: str, allowed: str):
    msg = f"{src}: {key}: {problem}; allowed: {allowed}"
    raise SceneError(" ".join(msg.split()))  # one line, whatever the values contain


def _show(v) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _join(prefix: str, key) -> str:
    return f"{prefix}.{key}" if prefix else str(key)


def _check(ok: bool, src: str, key: str, problem: str, allowed: str):
    if not ok:
        _fail(src, key, problem, allowed)


def _range(ok: bool, src: str, key: str, value, allowed: str):
    _check(ok, src, key, f"{value} is out of range", allowed)


def _float(v, key, src) -> float:
    _check(isinstance(v, (int, float)) and not isinstance(v, bool), src, key,
           f"expected a number, got {_show(v)}", NUMBER)
    _check(not math.isnan(v), src, key, "nan is not a value", NUMBER)
    return float(v)


def _int(v, key, src) -> int:
    _check(isinstance(v, int) and not isinstance(v, bool), src, key,
           f"expected an integer, got {_show(v)}", "an integer")
    return v


def _str(v, key, src) -> str:
    _check(isinstance(v, str), src, key, f"expected a string, got {_show(v)}", "a string")
    return v


def _bool(v, key, src) -> bool:
    _check(isinstance(v, bool), src, key, f"expected true or false, got {_show(v)}", "true, false")
    return v


def _table(v, key, src) -> dict:
    _check(isinstance(v, dict), src, key, f"expected a table, got {_show(v)}", "a TOML table")
    return v


def _no_unknown(tbl: dict, allowed, prefix: str, src: str):
    for k in tbl:
        _check(k in allowed, src, _join(prefix, k), "unknown key", ", ".join(allowed))


def _coerce(v, hint, key, src):
    """Check v against a dataclass field's type hint; ints become floats where floats belong."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):  # "X | None": TOML has no null
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (list, tuple):
        _check(isinstance(v, (list, tuple)), src, key, f"expected an array, got {_show(v)}",
               "an array")
        if origin is tuple:
            _check(len(v) == len(args), src, key, f"expected {len(args)} values, got {len(v)}",
                   f"an array of {len(args)} values")
            return tuple(_coerce(x, a, f"{key}[{i}]", src) for i, (x, a) in enumerate(zip(v, args)))
        return [_coerce(x, args[0], f"{key}[{i}]", src) for i, x in enumerate(v)]
    return {float: _float, int: _int, str: _str, bool: _bool}[hint](v, key, src)


def _choice(v: str, choices, key, src):
    _check(v in choices, src, key, f"unknown value {_show(v)}", ", ".join(choices))


def _section(raw: dict, key: str, cls, src: str):
    """Build dataclass cls from table raw[key]: defaults for absent keys, no unknown keys."""
    tbl = _table(raw.get(key, {}), key, src)
    hints = {f.name: f.type for f in fields(cls)}
    _no_unknown(tbl, tuple(hints), key, src)
    return cls(**{k: _coerce(v, hints[k], f"{key}.{k}", src) for k, v in tbl.items()})


# --- z nodes -----------------------------------------------------------------------------------

def _bounds_mm(thickness_mm) -> list[float]:
    """Depth of every layer interface below the top, top (0) to bottom, summed once here."""
    out = [0.0]
    for t in thickness_mm:
        out.append(out[-1] + t)
    return out


def _split(a: float, c: float, n: int, growth: float) -> list[float]:
    """n cells from a to c, geometric with ratio growth, smallest first; nodes after a, c exact."""
    if growth == 1.0:
        fracs = [k / n for k in range(1, n)]
    else:
        fracs = [(growth**k - 1) / (growth**n - 1) for k in range(1, n)]
    return [a + (c - a) * f for f in fracs] + [c]


def _z_nodes_mm(thickness_mm, cells, hy_growth) -> list[float]:
    bounds = _bounds_mm(thickness_mm)
    nodes = [0.0]
    last = len(cells) - 1
    for i, n in enumerate(cells):
        a, c = bounds[i], bounds[i + 1]
        if i < last:
            nodes += _split(a, c, n, 1.0)
        else:  # HY: upper half geometric from the DE-HY interface, lower half uniform,
            # so mid-HY is a node and the cell size does not jump back down there
            b = a + 0.5 * (c - a)
            nodes += _split(a, b, n // 2, hy_growth) + _split(b, c, n // 2, 1.0)
    return nodes


def z_node_depths_m(scene: Scene) -> np.ndarray:
    """Node depths below the top surface on every vertical line (m), increasing, first 0.

    The rule is in the module docstring; the lattice builds its z coordinates from this.
    """
    layers = scene.layers
    nodes = _z_nodes_mm([l.thickness_mm for l in layers], [l.cells for l in layers],
                        scene.lattice.hy_growth)
    return np.array(nodes) * 1e-3


def _default_probes(names: list[str], thickness_mm) -> Probes:
    """The paper's seven probes, placed from the layer stack.

    top, mid of layer 1, interfaces 1|2 and 2|3, mid of 3, interface 3|4, mid of 4.
    """
    b = _bounds_mm(thickness_mm)
    mid = [b[i] + 0.5 * (b[i + 1] - b[i]) for i in range(len(thickness_mm))]
    n = names
    return Probes(
        names=[f"top_{n[0]}", f"mid_{n[0]}", f"{n[0]}_{n[1]}", f"{n[1]}_{n[2]}", f"mid_{n[2]}",
               f"{n[2]}_{n[3]}", f"mid_{n[3]}"],
        depth_mm=[b[0], mid[0], b[1], b[2], mid[2], b[3], mid[3]])


# --- sections --------------------------------------------------------------------------------

def _rev(raw, src) -> tuple[list[str], tuple[float, float], float | None]:
    _check("rev" in raw, src, "rev", "missing", "a [rev] table with size_mm and layers")
    tbl = _table(raw["rev"], "rev", src)
    _no_unknown(tbl, ("size_mm", "layers", "geometry"), "rev", src)
    for k in ("size_mm", "layers"):
        _check(k in tbl, src, f"rev.{k}", "missing", "size_mm = [x, y] and layers = [top, ...]")
    names = _coerce(tbl["layers"], list[str], "rev.layers", src)
    _check(len(names) > 0, src, "rev.layers", "empty", "layer names, top to bottom")
    for i, n in enumerate(names):
        _check(n.isidentifier(), src, f"rev.layers[{i}]", f"{_show(n)} is not a name",
               "identifiers such as SC")
        _check(names.count(n) == 1, src, f"rev.layers[{i}]", f"duplicate layer {n}", "unique names")
    size = _coerce(tbl["size_mm"], list[float], "rev.size_mm", src)
    _check(len(size) in (2, 3), src, "rev.size_mm", f"{len(size)} values",
           "[x, y] or [x, y, z] with z = sum of layer thicknesses")
    for i, s in enumerate(size):
        _check(0 < s < math.inf, src, f"rev.size_mm[{i}]", f"{s} mm", "a positive finite size")
    return names, (size[0], size[1]), (size[2] if len(size) == 3 else None)


def _geometry(raw, preset: str, src) -> str:
    """rev.geometry: the preset's geometry unless given; a named preset of the other
    geometry is refused (custom lattices take rev.geometry, default quarter)."""
    made_for = preset_geometry(preset)
    given = raw["rev"].get("geometry")
    if given is None:
        return made_for or "quarter"
    geometry = _str(given, "rev.geometry", src)
    _choice(geometry, GEOMETRIES, "rev.geometry", src)
    if made_for is not None and made_for != geometry:
        fits = [p for p in LATTICE_PRESETS if preset_geometry(p) == geometry]
        article = "an" if made_for[0] in "aeiou" else "a"
        _fail(src, "lattice.preset", f"{_show(preset)} is {article} {made_for} lattice but "
              f"rev.geometry is {_show(geometry)}", f"for {geometry}: {', '.join(fits)}, custom")
    return geometry


def _check_layer_names(raw, names, src):
    """A rev.layers entry without its table beside a table not in rev.layers: a misspelling,
    said at rev.layers (else it would surface later as a missing cell count)."""
    tables = raw.get("layers", {})
    if not isinstance(tables, dict):
        return                                   # _layers says what is wrong with it
    orphans = [k for k in tables if k not in names]
    for i, n in enumerate(names):
        _check(n in tables or not orphans, src, f"rev.layers[{i}]",
               f"{n!r} has no [layers.{n}] table and [layers.{orphans[0] if orphans else ''}] "
               "is not in rev.layers (misspelt?)", "the names of the [layers.*] tables, "
               "top to bottom: " + ", ".join(tables))


def _lattice(raw, names, size_xy, src) -> LatticeSpec:
    tbl = _table(raw.get("lattice", {}), "lattice", src)
    _no_unknown(tbl, LATTICE_KEYS, "lattice", src)
    preset = _str(tbl.get("preset", "standard"), "lattice.preset", src)
    _choice(preset, LATTICE_PRESET_NAMES, "lattice.preset", src)
    base = LATTICE_PRESETS.get(preset, {})
    if preset == "custom":
        for k in ("nx", "dx0_mm", "cells_z"):
            _check(k in tbl, src, f"lattice.{k}", "missing (preset custom)",
                   "nx, dx0_mm and cells_z set explicitly")
    nx = _int(tbl.get("nx", base.get("nx")), "lattice.nx", src)
    ny = _int(tbl.get("ny", nx), "lattice.ny", src)
    for k, n in (("nx", nx), ("ny", ny)):
        _check(n >= 1, src, f"lattice.{k}", f"{n} cells", "an integer >= 1")
    dx0 = _float(tbl.get("dx0_mm", base.get("dx0_mm")), "lattice.dx0_mm", src)
    dx_max = min(size_xy[0] / nx, size_xy[1] / ny)  # grading only coarsens away from the axis
    _check(DX0_MIN_MM <= dx0 <= dx_max, src, "lattice.dx0_mm", f"{dx0} mm",
           f"{DX0_MIN_MM} to {dx_max:.6g} mm (quarter size / cells)")
    growth = _float(tbl.get("hy_growth", base.get("hy_growth", 1.0)), "lattice.hy_growth", src)
    _range(1.0 <= growth < math.inf, src, "lattice.hy_growth", growth, "a ratio >= 1")
    return LatticeSpec(preset, nx, ny, dx0, _cells_z(tbl, base, names, src), growth)


def _cells_z(tbl, base, names, src) -> dict[str, int]:
    user = _table(tbl.get("cells_z", {}), "lattice.cells_z", src)
    _no_unknown(user, names, "lattice.cells_z", src)
    merged = {**base.get("cells_z", {}), **user}
    cells = {}
    for n in names:
        key = f"lattice.cells_z.{n}"
        _check(n in merged, src, key, "missing", "a cell count for every layer of rev.layers")
        cells[n] = _int(merged[n], key, src)
        _check(cells[n] >= 1, src, key, f"{cells[n]} cells", "an integer >= 1")
    # the middles of the 1st and 3rd layers carry default probes; the last one has two halves
    for i in sorted({0, 2, len(names) - 1} & set(range(len(names)))):
        n, c = names[i], cells[names[i]]
        _check(c >= 2 and c % 2 == 0, src, f"lattice.cells_z.{n}", f"{c} cells",
               "an even count >= 2 (its middle must be a node)")
    return cells


def _layers(raw, names, cells, src) -> list[Layer]:
    material = _table(raw.get("material", {}), "material", src)
    _no_unknown(material, MATERIAL_KEYS, "material", src)
    tables = _table(raw.get("layers", {}), "layers", src)
    for k in tables:
        _check(k in names, src, f"layers.{k}", "not in rev.layers", ", ".join(names))
    layers = []
    for n in names:
        _check(n in tables, src, f"layers.{n}", "missing table for a layer of rev.layers",
               f"a [layers.{n}] table with thickness_mm")
        own = _table(tables[n], f"layers.{n}", src)
        _no_unknown(own, LAYER_KEYS, f"layers.{n}", src)
        layers.append(_layer(n, own, material, cells[n], src))
    return layers


def _layer(name, own, material, cells, src) -> Layer:
    def get(k, required=True):
        key = f"layers.{name}.{k}" if k in own or k not in material else f"material.{k}"
        v = own.get(k, material.get(k))
        _check(v is not None or not required, src, f"layers.{name}.{k}", "missing",
               f"set it in [layers.{name}] or [material]")
        return key, v

    vals = {}
    for k, zero_ok in (("thickness_mm", False), ("E_inf_MPa", False), ("E1_MPa", True),
                       ("eta_d_MPa_s", False)):
        key, v = get(k)
        x = vals[k] = _float(v, key, src)
        _range((x >= 0 if zero_ok else x > 0) and x < math.inf, src, key, x,
               "a finite number >= 0" if zero_ok else "a positive finite number")
    key, nu = get("nu")
    vals["nu"] = _float(nu, key, src)
    _range(0 <= vals["nu"] < 0.5, src, key, vals["nu"], "0 <= nu < 0.5")
    key, eta_v = get("eta_v_MPa_s", required=False)
    if eta_v == "tau_d":  # the TOML spelling of None
        eta_v = None
    if eta_v is not None:
        eta_v = _float(eta_v, key, src)
        _range(eta_v > 0, src, key, eta_v, '> 0, inf, or "tau_d" (the default, tau_v = tau_d)')
    return Layer(name, eta_v_MPa_s=eta_v, cells=cells, **vals)


def _check_jet(j: Jet, src):
    for k in ("flux_nl_min", "nozzle_diameter_mm", "standoff_mm", "rho_n_kg_m3", "width_mm"):
        v = getattr(j, k)
        _range(0 < v < math.inf, src, f"jet.{k}", v, "a positive finite number")
    if j.peak_pressure_Pa is not None:
        p = j.peak_pressure_Pa
        _range(0 < p < math.inf, src, "jet.peak_pressure_Pa", p,
               "a positive pressure in Pa (omit it to use the flux)")
    _choice(j.profile, PROFILES, "jet.profile", src)
    _choice(j.width_convention, WIDTH_CONVENTIONS, "jet.width_convention", src)


def _check_schedule(s: Schedule, src):
    _range(0 < s.ramp_s < math.inf, src, "schedule.ramp_s", s.ramp_s, "> 0")
    for k in ("dwell_s", "return_s"):
        v = getattr(s, k)
        _range(0 <= v < math.inf, src, f"schedule.{k}", v, ">= 0")
    for k in ("dt_ramp_s", "dt_dwell_s", "dt_return_s", "dt_min_s", "dt_max_s"):
        v = getattr(s, k)
        _range(v > 0, src, f"schedule.{k}", v, "a time step > 0")
    _check(s.dt_max_s >= s.dt_min_s, src, "schedule.dt_max_s", f"{s.dt_max_s} < dt_min_s",
           ">= dt_min_s")
    if s.dt_return_first_s is not None:
        _range(s.dt_return_first_s > 0, src, "schedule.dt_return_first_s",
               s.dt_return_first_s, "a time step > 0")
    _range(1.0 <= s.return_growth < math.inf, src, "schedule.return_growth", s.return_growth,
           ">= 1 (1 = fixed step)")
    _range(0 < s.adaptive_tol < 1, src, "schedule.adaptive_tol", s.adaptive_tol, "0 < tol < 1")
    _choice(s.ramp_shape, RAMP_SHAPES, "schedule.ramp_shape", src)
    if s.ramp_shape == "table":
        _check_ramp_table(s, src)
    else:
        _check(s.ramp_table is None, src, "schedule.ramp_table",
               f"given but ramp_shape is {s.ramp_shape!r}", 'ramp_shape = "table", or no table')


def _check_ramp_table(s: Schedule, src):
    key, t = "schedule.ramp_table", s.ramp_table
    _check(t is not None and len(t) >= 2, src, key, "missing or shorter than 2 points",
           "[[0, 0], ..., [ramp_s, 1]] (t_s, flux fraction)")
    _check(t[0] == (0.0, 0.0), src, f"{key}[0]", f"starts at {list(t[0])}", "[0, 0]")
    _check(t[-1][1] == 1.0, src, f"{key}[{len(t) - 1}]", f"ends at fraction {t[-1][1]}",
           "fraction 1 at the end")
    _check(abs(t[-1][0] - s.ramp_s) <= 1e-9 * s.ramp_s, src, f"{key}[{len(t) - 1}]",
           f"ends at {t[-1][0]} s, ramp_s is {s.ramp_s}", "end time = schedule.ramp_s")
    for i in range(1, len(t)):
        _check(t[i][0] > t[i - 1][0], src, f"{key}[{i}]", f"time {t[i][0]} not increasing",
               "strictly increasing times")
        _check(0 <= t[i][1] <= 1, src, f"{key}[{i}]", f"fraction {t[i][1]}", "0 to 1")


def _check_outputs(o: Outputs, s: Schedule, src):
    _check(o.directory != "", src, "outputs.directory", "empty", "a directory path")
    for i, f in enumerate(o.formats):
        _choice(f, FORMATS, f"outputs.formats[{i}]", src)
        _check(o.formats.count(f) == 1, src, f"outputs.formats[{i}]", f"duplicate {f}", "unique")
    _range(o.fields_every >= 0, src, "outputs.fields_every", o.fields_every,
           "an integer >= 0 (0 = only snapshots)")
    for i, t in enumerate(o.snapshot_times_s):
        _check(0 <= t <= s.total_s, src, f"outputs.snapshot_times_s[{i}]", f"{t} s",
               f"0 to {s.total_s:.6g} s (ramp + dwell + return)")


def _check_solver(v: Solver, src):
    _range(0 < v.tolerance < 1, src, "solver.tolerance", v.tolerance, "0 < tolerance < 1")
    _range(0 < v.residual_floor_N < math.inf, src, "solver.residual_floor_N",
           v.residual_floor_N, "> 0")
    _check(v.max_iterations >= 1, src, "solver.max_iterations", f"{v.max_iterations}",
           "an integer >= 1")
    _check(v.multigrid_sweeps >= 0, src, "solver.multigrid_sweeps", f"{v.multigrid_sweeps}",
           "an integer >= 1, or 0 (auto: 2 for one member above 40,000 dofs, else 4)")
    _check(v.check_every >= 0, src, "solver.check_every", f"{v.check_every}",
           "an integer >= 1, or 0 (auto: 1 on the CPU, 4 on a GPU)")
    _choice(v.preconditioner, PRECONDITIONERS, "solver.preconditioner", src)
    _choice(v.multigrid_backend, MG_BACKENDS, "solver.multigrid_backend", src)
    _choice(v.dr_backend, DR_BACKENDS, "solver.dr_backend", src)
    _choice(v.arch, ARCHS, "solver.arch", src)
    _choice(v.precision, PRECISIONS, "solver.precision", src)
    _choice(v.kinematics, KINEMATICS, "solver.kinematics", src)


def _probes(raw, layers: list[Layer], hy_growth, src) -> Probes:
    tbl = _table(raw.get("probes", {}), "probes", src)
    _no_unknown(tbl, ("names", "depth_mm"), "probes", src)
    thick = [l.thickness_mm for l in layers]
    if not tbl:
        _check(len(layers) >= 4, src, "probes", "missing (the default seven need 4 layers)",
               "names and depth_mm")
        probes = _default_probes([l.name for l in layers], thick)
    else:
        for k in ("names", "depth_mm"):
            _check(k in tbl, src, f"probes.{k}", "missing", "names and depth_mm given together")
        probes = Probes(_coerce(tbl["names"], list[str], "probes.names", src),
                        _coerce(tbl["depth_mm"], list[float], "probes.depth_mm", src))
    _check(len(probes.names) == len(probes.depth_mm), src, "probes.depth_mm",
           f"{len(probes.depth_mm)} depths for {len(probes.names)} names", "one depth per name")
    for i, n in enumerate(probes.names):
        _check(n != "" and probes.names.count(n) == 1, src, f"probes.names[{i}]",
               f"duplicate or empty name {_show(n)}", "unique non-empty names")
    nodes = np.array(_z_nodes_mm(thick, [l.cells for l in layers], hy_growth))
    for i, d in enumerate(probes.depth_mm):
        near = nodes[np.argsort(np.abs(nodes - d))[:2]]
        _check(abs(near[0] - d) <= PROBE_TOL_MM, src, f"probes.depth_mm[{i}]",
               f"{d} mm is not a node depth of the lattice",
               f"node depths, nearest {sorted(float(round(x, 6)) for x in near)} mm")
    return probes


def _effects(raw, src) -> list[EffectSpec]:
    entries = raw.get("effects", [])
    _check(isinstance(entries, list), src, "effects", "expected an array of tables",
           "[[effects]] tables")
    out = []
    for i, e in enumerate(entries):
        key = f"effects[{i}]"
        e = _table(e, key, src)
        _check("kind" in e, src, f"{key}.kind", "missing",
               'a built-in effect name or "file.py:ClassName"')
        kind = _str(e["kind"], f"{key}.kind", src)
        _check(kind.strip() != "", src, f"{key}.kind", "empty", "an effect name")
        params = {k: _effect_param(v, f"{key}.{k}", src) for k, v in e.items() if k != "kind"}
        out.append(EffectSpec(kind, params))
    return out


def _effect_param(v, key, src) -> float:
    x = _float(v, key, src)
    _range(math.isfinite(x), src, key, x, "a finite number within the effect's bounds")
    return x


def _check_effects(scene: Scene, src: str, roots=None):
    """Every effect of a scene file resolves (a user file is Python code: it runs here, at load
    time), once per kind, its parameters within their Param bounds or at the off value."""
    from .effects import effect_class     # effects import numpy only; taichi when a run builds them
    base_dir = Path(src).parent
    first: dict[str, int] = {}
    for i, e in enumerate(scene.effects):
        key = f"effects[{i}]"
        file = base_dir / e.kind.rsplit(":", 1)[0] if ":" in e.kind else None
        _check(file is None or _inside(file.resolve(), roots), src, f"{key}.kind",
               f"{file} is outside the scene's folder (a user effect is Python code that runs)",
               f"files under {roots and roots[0]} or the shipped scenes (--allow-any-path to "
               "run others)")
        try:
            cls = effect_class(e.kind, base_dir)
        except ValueError as exc:
            raise SceneError(f"{src}: {key}.kind: {str(exc).removeprefix('effects.kind: ')}") \
                from None
        _check(cls.name not in first, src, f"{key}.kind",
               f"a second {cls.name} (the first is effects[{first.get(cls.name)}])",
               "one effect of each kind (put all its parameters in one table)")
        first[cls.name] = i
        for k, v in e.params.items():
            _check(k in cls.params, src, f"{key}.{k}", f"unknown parameter of {cls.name}",
                   ", ".join(cls.params))
            p = cls.params[k]
            lo, hi = min(p.lower, p.off), max(p.upper, p.off)
            unit = "" if p.unit == "-" else f" {p.unit}"
            _range(lo <= v <= hi, src, f"{key}.{k}", v,
                   f"{lo:g} to {hi:g}{unit} ({p.off:g} switches it off)")


def scene_from_dict(raw: dict, source: str | None = None) -> Scene:
    """Validate a merged raw scene dict (no `extends`) and build the Scene."""
    src = source or "<dict>"
    _table(raw, "(scene)", src)
    _check("extends" not in raw, src, "extends", "not resolved by scene_from_dict",
           "load_scene() resolves extends")
    _no_unknown(raw, TOP_KEYS, "", src)
    name = raw.get("name", Path(source).stem if source else None)
    _check(name is not None, src, "name", "missing", "a scene name")
    name = _str(name, "name", src)
    _check(name.strip(". ") != "" and not set("/\\\0") & set(name) and ".." not in name,
           src, "name", f"{_show(name)} is a path, not a name (it names the output folder)",
           "a name without /, \\ or .. (outputs.directory or --out choose the folder)")
    names, size_xy, size_z = _rev(raw, src)
    _check_layer_names(raw, names, src)
    lattice = _lattice(raw, names, size_xy, src)
    geometry = _geometry(raw, lattice.preset, src)
    layers = _layers(raw, names, lattice.cells_z, src)
    depth_mm = _bounds_mm([l.thickness_mm for l in layers])[-1]
    if size_z is not None:
        _check(abs(size_z - depth_mm) <= 1e-9 * depth_mm, src, "rev.size_mm[2]",
               f"{size_z} mm but the layers sum to {depth_mm} mm", "the sum, or [x, y] only")
    jet = _section(raw, "jet", Jet, src)
    _check_jet(jet, src)
    schedule = _section(raw, "schedule", Schedule, src)
    _check_schedule(schedule, src)
    outputs = _section(raw, "outputs", Outputs, src)
    _check_outputs(outputs, schedule, src)
    solver = _section(raw, "solver", Solver, src)
    _check_solver(solver, src)
    return Scene(name=name, source=source, size_mm=(size_xy[0], size_xy[1], depth_mm),
                 layers=layers, lattice=lattice, jet=jet, schedule=schedule,
                 probes=_probes(raw, layers, lattice.hy_growth, src), outputs=outputs,
                 solver=solver, effects=_effects(raw, src), geometry=geometry)


# --- files: extends, overrides ---------------------------------------------------------------

def _deep_merge(a: dict, b: dict) -> dict:
    """a updated by b: tables merge recursively, b wins on everything else."""
    out = copy.deepcopy(a)
    for k, v in b.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def shipped_scenes_dir() -> Path:
    """The scenes that come with taichi-skin: package data when installed, scenes/ in a checkout."""
    inside = Path(__file__).resolve().parent / "scenes"
    return inside if inside.is_dir() else Path(__file__).resolve().parents[1] / "scenes"


def _scene_file(arg) -> Path:
    """A path as given, or a bare name (young_in_vivo) of a shipped scene when no such file."""
    path = Path(arg)
    shipped = shipped_scenes_dir() / f"{arg}.toml"
    if not path.exists() and path.name == str(arg) and not path.suffix and shipped.is_file():
        return shipped
    return path


def _inside(path: Path, roots) -> bool:
    return roots is None or any(path == r or r in path.parents for r in roots)


def _read_chain(path: Path, chain: tuple[Path, ...], referrer: str | None, roots=None) -> dict:
    resolved = path.resolve()
    if referrer is not None and not _inside(resolved, roots):
        _fail(referrer, "extends", f"{path} is outside the scene's folder",
              f"files under {roots[0]} or the shipped scenes {roots[1]} (--allow-any-path to "
              "read others)")
    if resolved in chain:
        loop = " -> ".join(p.name for p in (*chain[chain.index(resolved):], resolved))
        _fail(referrer, "extends", f"cycle {loop}", "a chain of files without cycles")
    if not resolved.is_file():
        if referrer is None:
            _fail(str(path), "(file)", "a folder, not a scene file" if path.is_dir() else
                  "no such scene file", "an existing TOML file")
        _fail(referrer, "extends", f"no such file {path}", "paths relative to the extending file")
    try:
        raw = tomllib.loads(_read_text(resolved, str(path)))
    except tomllib.TOMLDecodeError as e:
        _fail(str(path), "(toml)", str(e), "valid TOML")
    return _resolve_extends(raw, resolved.parent, str(path), (*chain, resolved), roots)


def _read_text(path: Path, src: str) -> str:
    """The file as text (a BOM is dropped); a binary file or a byte that is not UTF-8 is named
    with its line instead of a UnicodeDecodeError traceback."""
    data = path.read_bytes()
    if b"\x00" in data:
        line = data[:data.index(b"\x00")].count(b"\n") + 1
        _fail(f"{src}:{line}", "(file)", "a binary file, not text", "a UTF-8 TOML text file")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        _fail(f"{src}:{line}", "(file)", f"byte 0x{data[e.start]:02x} is not UTF-8",
              "a UTF-8 text file (save it as UTF-8)")


def _resolve_extends(raw: dict, base_dir: Path, src: str, chain: tuple[Path, ...],
                     roots=None) -> dict:
    parents = raw.pop("extends", [])
    if isinstance(parents, str):
        parents = [parents]
    _check(isinstance(parents, list) and all(isinstance(p, str) for p in parents), src,
           "extends", f"{_show(parents)} is not a path",
           "a path or an array of paths (merged left to right)")
    merged = {}
    for p in parents:
        merged = _deep_merge(merged, _read_chain(base_dir / p, chain, src, roots))
    return _deep_merge(merged, raw)


def _slot(node, part: str, parts: list[str], i: int, src: str):
    """The (container, key) that dotted part i names inside node."""
    if isinstance(node, dict):
        return node, part
    if isinstance(node, list):
        _check(part.isdigit() and int(part) < len(node), src, ".".join(parts[: i + 1]),
               "no such array index", f"0 to {len(node) - 1}")
        return node, int(part)
    _fail(src, ".".join(parts), f"{'.'.join(parts[:i])} is a value, not a table",
          "a path of table keys")


def _apply_overrides(raw: dict, overrides: dict, src: str):
    """Set dotted keys ("layers.HY.E_inf_MPa") in raw; integer parts index arrays; None deletes."""
    for dotted, value in overrides.items():
        _check(isinstance(dotted, str) and dotted != "", src, f"(override {_show(dotted)})",
               "not a dotted key", 'strings like "jet.flux_nl_min"')
        parts = dotted.split(".")
        node = raw
        for i, part in enumerate(parts[:-1]):
            container, key = _slot(node, part, parts, i, src)
            node = container.setdefault(key, {}) if isinstance(container, dict) else container[key]
        container, key = _slot(node, parts[-1], parts, len(parts) - 1, src)
        if value is not None:
            container[key] = copy.deepcopy(value)
        elif isinstance(container, list) or key in container:
            del container[key]


def load_scene(path_or_dict, overrides: dict | None = None, allow_any_path: bool = False) -> Scene:
    """Load a scene file (or raw dict, `extends` relative to the cwd), apply overrides, validate.

    A bare name (`young_in_vivo`) that is no file names a shipped scene. `extends` (and a
    scene file's user effect files) must lie under the scene's folder (the cwd for a dict) or
    the shipped scenes, unless allow_any_path."""
    if isinstance(path_or_dict, dict):
        source = None
        roots = None if allow_any_path else (Path.cwd().resolve(), shipped_scenes_dir())
        raw = _resolve_extends(copy.deepcopy(path_or_dict), Path.cwd(), "<dict>", (), roots)
    else:
        path = _scene_file(path_or_dict)
        source = str(path)
        roots = None if allow_any_path else (path.resolve().parent, shipped_scenes_dir())
        raw = _read_chain(path, (), None, roots)
    _apply_overrides(raw, overrides or {}, source or "<dict>")
    scene = scene_from_dict(raw, source)
    if source is not None:     # a file's values are the user's: a fit's members may leave bounds
        _check_effects(scene, source, roots)
        _warn_long_steps(scene.schedule, source)
    return scene


def _warn_long_steps(s: Schedule, src: str):
    """A fixed step longer than its phase runs, but that phase is then one step: say so."""
    if s.adaptive:
        return
    for phase in ("ramp", "dwell", "return"):
        dt_key = f"dt_{phase}_s"
        length, dt = getattr(s, f"{phase}_s"), getattr(s, dt_key)
        if length > 0 and dt > length * (1 + 1e-9):
            warnings.warn(f"{src}: schedule.{dt_key}: {dt:g} s is longer than the {phase} "
                          f"({length:g} s), which is then a single step; allowed: a step no "
                          f"longer than its phase, or schedule.adaptive = true", stacklevel=3)


# --- writing ---------------------------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)  # repr round-trips floats exactly; inf is TOML too
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {v!r} as TOML")


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _toml_value(k)


def _toml_table(header: str, items) -> list[str]:
    """A [header] block of `key = value` lines; None values are left out (TOML has no null)."""
    return [f"\n{header}"] + [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in items
                              if v is not None]


def _dataclass_items(obj):
    return [(f.name, getattr(obj, f.name)) for f in fields(obj)]


def _lattice_items(lat: LatticeSpec):
    """The [lattice] keys that differ from the preset's own values: a written scene then
    follows a later `lattice.preset` override (a finer check, the error floor) instead of
    pinning the old preset's cells; keys set apart from the preset stay explicit."""
    base = LATTICE_PRESETS.get(lat.preset)
    if base is None:                                     # custom: every key
        return _dataclass_items(lat)
    items = [("preset", lat.preset)]
    for k, v in _dataclass_items(lat):
        ref = lat.nx if k == "ny" else base.get(k)     # ny defaults to nx
        if k != "preset" and v != ref:
            items.append((k, v))
    return items


def scene_to_toml(scene: Scene) -> str:
    """The scene as a complete, self-contained TOML file (no extends) that loads back equal."""
    s = scene
    lines = [f"# Scene {s.name}: self-contained, written by taichi_skin.scene.scene_to_toml",
             f"name = {_toml_value(s.name)}"]
    rev = [("size_mm", list(s.size_mm[:2])), ("layers", [l.name for l in s.layers])]
    if preset_geometry(s.lattice.preset) is None:   # a named preset carries its geometry
        rev.append(("geometry", s.geometry))
    lines += _toml_table("[rev]", rev)
    for l in s.layers:
        lines += _toml_table(f"[layers.{_toml_key(l.name)}]",
                             [(k, v) for k, v in _dataclass_items(l) if k not in ("name", "cells")])
    lines += _toml_table("[lattice]", _lattice_items(s.lattice))
    for header, obj in (("[jet]", s.jet), ("[schedule]", s.schedule), ("[probes]", s.probes),
                        ("[outputs]", s.outputs), ("[solver]", s.solver)):
        lines += _toml_table(header, _dataclass_items(obj))
    for e in s.effects:
        lines += _toml_table("[[effects]]", [("kind", e.kind), *e.params.items()])
    return "\n".join(lines) + "\n"

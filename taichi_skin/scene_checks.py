"""Validating a scene: the rules of every section and `scene_from_dict`, which builds the Scene
from a merged raw dict.

Every problem raises `SceneError` with one line `<source>: <dotted.key>: <problem>; allowed:
<...>` (`scene_values`); list elements are named `key[i]` in messages (`effects[0].kind`). The
section readers and checks are public so that the overrides (`scene_overrides`) check a
changed value by the same rule as a file's. TOML has no null: `eta_v_MPa_s = "tau_d"` spells
the default None (tau_v = tau_d), so a file can undo a parent's eta_v.
"""
import math
from pathlib import Path

import numpy as np

from .lattice_presets import (GEOMETRIES, LATTICE_PRESET_NAMES, LATTICE_PRESETS,
                              preset_geometry)
from .scene_schema import (EffectSpec, Jet, Layer, LatticeSpec, Outputs, Probes, Scene,
                           Schedule, Solver, default_probes, layer_bounds_mm, z_nodes_mm)
from .scene_values import (as_table, check, check_choice, check_range, coerce, fail,
                           no_unknown, read_section, show)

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


def _float(v, key, src) -> float:
    return coerce(v, float, key, src)


def _int(v, key, src) -> int:
    return coerce(v, int, key, src)


def _str(v, key, src) -> str:
    return coerce(v, str, key, src)


# --- sections --------------------------------------------------------------------------------

def read_rev(raw, src) -> tuple[list[str], tuple[float, float], float | None]:
    """The [rev] table: layer names, the lateral size and the depth if given.

    Parameters
    ----------
    raw : dict
        The merged raw scene.
    src : str
        The scene's source, named first in a message.

    Returns
    -------
    names : list of str
        The layers, top to bottom.
    size_xy : tuple of float
        The lateral size (mm).
    size_z : float or None
        rev.size_mm[2], which must equal the layers' sum, or None.
    """
    check("rev" in raw, src, "rev", "missing", "a [rev] table with size_mm and layers")
    tbl = as_table(raw["rev"], "rev", src)
    no_unknown(tbl, ("size_mm", "layers", "geometry"), "rev", src)
    for k in ("size_mm", "layers"):
        check(k in tbl, src, f"rev.{k}", "missing", "size_mm = [x, y] and layers = [top, ...]")
    names = coerce(tbl["layers"], list[str], "rev.layers", src)
    check(len(names) > 0, src, "rev.layers", "empty", "layer names, top to bottom")
    for i, n in enumerate(names):
        check(n.isidentifier(), src, f"rev.layers[{i}]", f"{show(n)} is not a name",
              "identifiers such as SC")
        check(names.count(n) == 1, src, f"rev.layers[{i}]", f"duplicate layer {n}", "unique names")
    size = coerce(tbl["size_mm"], list[float], "rev.size_mm", src)
    check(len(size) in (2, 3), src, "rev.size_mm", f"{len(size)} values",
          "[x, y] or [x, y, z] with z = sum of layer thicknesses")
    for i, s in enumerate(size):
        check(0 < s < math.inf, src, f"rev.size_mm[{i}]", f"{s} mm", "a positive finite size")
    return names, (size[0], size[1]), (size[2] if len(size) == 3 else None)


def read_geometry(raw, preset: str, src) -> str:
    """rev.geometry: the preset's geometry unless given; a named preset of the other
    geometry is refused (custom lattices take rev.geometry, default quarter).

    Parameters
    ----------
    raw : dict
        The merged raw scene (its [rev] table).
    preset : str
        lattice.preset.
    src : str
        The scene's source, named first in a message.

    Returns
    -------
    str
        "quarter" or "axisymmetric".
    """
    made_for = preset_geometry(preset)
    given = raw["rev"].get("geometry")
    if given is None:
        return made_for or "quarter"
    geometry = _str(given, "rev.geometry", src)
    check_choice(geometry, GEOMETRIES, "rev.geometry", src)
    if made_for is not None and made_for != geometry:
        fits = [p for p in LATTICE_PRESETS if preset_geometry(p) == geometry]
        article = "an" if made_for[0] in "aeiou" else "a"
        fail(src, "lattice.preset", f"{show(preset)} is {article} {made_for} lattice but "
             f"rev.geometry is {show(geometry)}", f"for {geometry}: {', '.join(fits)}, custom")
    return geometry


def _check_layer_names(raw, names, src):
    """A rev.layers entry without its table beside a table not in rev.layers: a misspelling,
    said at rev.layers (else it would surface later as a missing cell count)."""
    tables = raw.get("layers", {})
    if not isinstance(tables, dict):
        return                                   # _layers says what is wrong with it
    orphans = [k for k in tables if k not in names]
    for i, n in enumerate(names):
        check(n in tables or not orphans, src, f"rev.layers[{i}]",
              f"{n!r} has no [layers.{n}] table and [layers.{orphans[0] if orphans else ''}] "
              "is not in rev.layers (misspelt?)", "the names of the [layers.*] tables, "
              "top to bottom: " + ", ".join(tables))


def lattice_spec(raw, names, size_xy, src) -> LatticeSpec:
    """The [lattice] table: the preset's values, any key given overriding them.

    Parameters
    ----------
    raw : dict
        The merged raw scene.
    names : list of str
        The layers (rev.layers): every one needs a cell count.
    size_xy : tuple of float
        The lateral size (mm), which bounds dx0_mm.
    src : str
        The scene's source, named first in a message.

    Returns
    -------
    LatticeSpec
    """
    tbl = as_table(raw.get("lattice", {}), "lattice", src)
    no_unknown(tbl, LATTICE_KEYS, "lattice", src)
    preset = _str(tbl.get("preset", "standard"), "lattice.preset", src)
    check_choice(preset, LATTICE_PRESET_NAMES, "lattice.preset", src)
    base = LATTICE_PRESETS.get(preset, {})
    if preset == "custom":
        for k in ("nx", "dx0_mm", "cells_z"):
            check(k in tbl, src, f"lattice.{k}", "missing (preset custom)",
                  "nx, dx0_mm and cells_z set explicitly")
    nx = _int(tbl.get("nx", base.get("nx")), "lattice.nx", src)
    ny = _int(tbl.get("ny", nx), "lattice.ny", src)
    for k, n in (("nx", nx), ("ny", ny)):
        check(n >= 1, src, f"lattice.{k}", f"{n} cells", "an integer >= 1")
    dx0 = _float(tbl.get("dx0_mm", base.get("dx0_mm")), "lattice.dx0_mm", src)
    dx_max = min(size_xy[0] / nx, size_xy[1] / ny)  # grading only coarsens away from the axis
    check(DX0_MIN_MM <= dx0 <= dx_max, src, "lattice.dx0_mm", f"{dx0} mm",
          f"{DX0_MIN_MM} to {dx_max:.6g} mm (quarter size / cells)")
    growth = _float(tbl.get("hy_growth", base.get("hy_growth", 1.0)), "lattice.hy_growth", src)
    check_range(1.0 <= growth < math.inf, src, "lattice.hy_growth", growth, "a ratio >= 1")
    return LatticeSpec(preset, nx, ny, dx0, _cells_z(tbl, base, names, src), growth)


def _cells_z(tbl, base, names, src) -> dict[str, int]:
    user = as_table(tbl.get("cells_z", {}), "lattice.cells_z", src)
    no_unknown(user, names, "lattice.cells_z", src)
    merged = {**base.get("cells_z", {}), **user}
    cells = {}
    for n in names:
        key = f"lattice.cells_z.{n}"
        check(n in merged, src, key, "missing", "a cell count for every layer of rev.layers")
        cells[n] = _int(merged[n], key, src)
        check(cells[n] >= 1, src, key, f"{cells[n]} cells", "an integer >= 1")
    # the middles of the 1st and 3rd layers carry default probes; the last one has two halves
    for i in sorted({0, 2, len(names) - 1} & set(range(len(names)))):
        n, c = names[i], cells[names[i]]
        check(c >= 2 and c % 2 == 0, src, f"lattice.cells_z.{n}", f"{c} cells",
              "an even count >= 2 (its middle must be a node)")
    return cells


def _layers(raw, names, cells, src) -> list[Layer]:
    material = as_table(raw.get("material", {}), "material", src)
    no_unknown(material, MATERIAL_KEYS, "material", src)
    tables = as_table(raw.get("layers", {}), "layers", src)
    for k in tables:
        check(k in names, src, f"layers.{k}", "not in rev.layers", ", ".join(names))
    layers = []
    for n in names:
        check(n in tables, src, f"layers.{n}", "missing table for a layer of rev.layers",
              f"a [layers.{n}] table with thickness_mm")
        own = as_table(tables[n], f"layers.{n}", src)
        no_unknown(own, LAYER_KEYS, f"layers.{n}", src)
        layers.append(_layer(n, own, material, cells[n], src))
    return layers


def _layer(name, own, material, cells, src) -> Layer:
    """Layer `name` from its own table, [material] filling what it leaves out."""
    def get(k, required=True):
        key = f"layers.{name}.{k}" if k in own or k not in material else f"material.{k}"
        v = own.get(k, material.get(k))
        check(v is not None or not required, src, f"layers.{name}.{k}", "missing",
              f"set it in [layers.{name}] or [material]")
        return key, v

    vals = {}
    for k in ("thickness_mm", "E_inf_MPa", "E1_MPa", "eta_d_MPa_s", "nu", "eta_v_MPa_s"):
        key, v = get(k, required=k != "eta_v_MPa_s")
        vals[k] = layer_value(k, v, key, src)
    return Layer(name, cells=cells, **vals)


def layer_value(k: str, v, key: str, src: str) -> float | None:
    """One value of a layer's table, checked.

    Parameters
    ----------
    k : str
        The field, one of LAYER_KEYS.
    v : object
        The raw value; for eta_v_MPa_s, None or "tau_d" mean tau_v = tau_d.
    key, src : str
        The dotted key and the source named in an error.

    Returns
    -------
    float or None
        The value as a float (None for the default eta_v).
    """
    if k == "eta_v_MPa_s":
        if v is None or v == "tau_d":  # "tau_d": the TOML spelling of None
            return None
        x = _float(v, key, src)
        check_range(x > 0, src, key, x, '> 0, inf, or "tau_d" (the default, tau_v = tau_d)')
        return x
    x = _float(v, key, src)
    if k == "nu":
        check_range(0 <= x < 0.5, src, key, x, "0 <= nu < 0.5")
    else:
        zero_ok = k == "E1_MPa"
        check_range((x >= 0 if zero_ok else x > 0) and x < math.inf, src, key, x,
                    "a finite number >= 0" if zero_ok else "a positive finite number")
    return x


def check_jet(j: Jet, src):
    """Refuse a jet value out of its range or an unknown profile or width convention.

    Parameters
    ----------
    j : Jet
        The jet.
    src : str
        The scene's source, named first in a message.
    """
    for k in ("flux_nl_min", "nozzle_diameter_mm", "standoff_mm", "rho_n_kg_m3", "width_mm"):
        v = getattr(j, k)
        check_range(0 < v < math.inf, src, f"jet.{k}", v, "a positive finite number")
    if j.peak_pressure_Pa is not None:
        p = j.peak_pressure_Pa
        check_range(0 < p < math.inf, src, "jet.peak_pressure_Pa", p,
                    "a positive pressure in Pa (omit it to use the flux)")
    check_choice(j.profile, PROFILES, "jet.profile", src)
    check_choice(j.width_convention, WIDTH_CONVENTIONS, "jet.width_convention", src)


def check_schedule(s: Schedule, src):
    """Refuse schedule values out of range, an unknown ramp shape, a bad ramp table.

    Parameters
    ----------
    s : Schedule
        The schedule.
    src : str
        The scene's source, named first in a message.
    """
    check_range(0 < s.ramp_s < math.inf, src, "schedule.ramp_s", s.ramp_s, "> 0")
    for k in ("dwell_s", "return_s"):
        v = getattr(s, k)
        check_range(0 <= v < math.inf, src, f"schedule.{k}", v, ">= 0")
    for k in ("dt_ramp_s", "dt_dwell_s", "dt_return_s", "dt_min_s", "dt_max_s"):
        v = getattr(s, k)
        check_range(v > 0, src, f"schedule.{k}", v, "a time step > 0")
    check(s.dt_max_s >= s.dt_min_s, src, "schedule.dt_max_s", f"{s.dt_max_s} < dt_min_s",
          ">= dt_min_s")
    if s.dt_return_first_s is not None:
        check_range(s.dt_return_first_s > 0, src, "schedule.dt_return_first_s",
                    s.dt_return_first_s, "a time step > 0")
    check_range(1.0 <= s.return_growth < math.inf, src, "schedule.return_growth", s.return_growth,
                ">= 1 (1 = fixed step)")
    check_range(0 < s.adaptive_tol < 1, src, "schedule.adaptive_tol", s.adaptive_tol, "0 < tol < 1")
    check_choice(s.ramp_shape, RAMP_SHAPES, "schedule.ramp_shape", src)
    if s.ramp_shape == "table":
        _check_ramp_table(s, src)
    else:
        check(s.ramp_table is None, src, "schedule.ramp_table",
              f"given but ramp_shape is {s.ramp_shape!r}", 'ramp_shape = "table", or no table')


def _check_ramp_table(s: Schedule, src):
    key, t = "schedule.ramp_table", s.ramp_table
    check(t is not None and len(t) >= 2, src, key, "missing or shorter than 2 points",
          "[[0, 0], ..., [ramp_s, 1]] (t_s, flux fraction)")
    check(t[0] == (0.0, 0.0), src, f"{key}[0]", f"starts at {list(t[0])}", "[0, 0]")
    check(t[-1][1] == 1.0, src, f"{key}[{len(t) - 1}]", f"ends at fraction {t[-1][1]}",
          "fraction 1 at the end")
    check(abs(t[-1][0] - s.ramp_s) <= 1e-9 * s.ramp_s, src, f"{key}[{len(t) - 1}]",
          f"ends at {t[-1][0]} s, ramp_s is {s.ramp_s}", "end time = schedule.ramp_s")
    for i in range(1, len(t)):
        check(t[i][0] > t[i - 1][0], src, f"{key}[{i}]", f"time {t[i][0]} not increasing",
              "strictly increasing times")
        check(0 <= t[i][1] <= 1, src, f"{key}[{i}]", f"fraction {t[i][1]}", "0 to 1")


def check_outputs(o: Outputs, s: Schedule, src):
    """Refuse unknown or repeated formats and snapshot times outside the schedule.

    Parameters
    ----------
    o : Outputs
        The outputs.
    s : Schedule
        The schedule the snapshot times must lie in.
    src : str
        The scene's source, named first in a message.
    """
    check(o.directory != "", src, "outputs.directory", "empty", "a directory path")
    for i, f in enumerate(o.formats):
        check_choice(f, FORMATS, f"outputs.formats[{i}]", src)
        check(o.formats.count(f) == 1, src, f"outputs.formats[{i}]", f"duplicate {f}", "unique")
    check_range(o.fields_every >= 0, src, "outputs.fields_every", o.fields_every,
                "an integer >= 0 (0 = only snapshots)")
    for i, t in enumerate(o.snapshot_times_s):
        check(0 <= t <= s.total_s, src, f"outputs.snapshot_times_s[{i}]", f"{t} s",
              f"0 to {s.total_s:.6g} s (ramp + dwell + return)")


def check_solver(v: Solver, src):
    """Refuse solver values out of range and unknown choices.

    Parameters
    ----------
    v : Solver
        The solver settings.
    src : str
        The scene's source, named first in a message.
    """
    check_range(0 < v.tolerance < 1, src, "solver.tolerance", v.tolerance, "0 < tolerance < 1")
    check_range(0 < v.residual_floor_N < math.inf, src, "solver.residual_floor_N",
                v.residual_floor_N, "> 0")
    check(v.max_iterations >= 1, src, "solver.max_iterations", f"{v.max_iterations}",
          "an integer >= 1")
    check(v.multigrid_sweeps >= 0, src, "solver.multigrid_sweeps", f"{v.multigrid_sweeps}",
          "an integer >= 1, or 0 (auto: 2 for one member above 40,000 dofs, else 4)")
    check(v.check_every >= 0, src, "solver.check_every", f"{v.check_every}",
          "an integer >= 1, or 0 (auto: 1 on the CPU, 4 on a GPU)")
    check_choice(v.preconditioner, PRECONDITIONERS, "solver.preconditioner", src)
    check_choice(v.multigrid_backend, MG_BACKENDS, "solver.multigrid_backend", src)
    check_choice(v.dr_backend, DR_BACKENDS, "solver.dr_backend", src)
    check_choice(v.arch, ARCHS, "solver.arch", src)
    check_choice(v.precision, PRECISIONS, "solver.precision", src)
    check_choice(v.kinematics, KINEMATICS, "solver.kinematics", src)


def read_probes(raw, layers: list[Layer], hy_growth, src) -> Probes:
    """The [probes] table (the paper's seven when absent), each probe on a node depth.

    Parameters
    ----------
    raw : dict
        The merged raw scene.
    layers : list of Layer
        The layers (their thicknesses and cells give the node depths).
    hy_growth : float
        lattice.hy_growth.
    src : str
        The scene's source, named first in a message.

    Returns
    -------
    Probes
    """
    tbl = as_table(raw.get("probes", {}), "probes", src)
    no_unknown(tbl, ("names", "depth_mm"), "probes", src)
    thick = [l.thickness_mm for l in layers]
    if not tbl:
        check(len(layers) >= 4, src, "probes", "missing (the default seven need 4 layers)",
              "names and depth_mm")
        probes = default_probes([l.name for l in layers], thick)
    else:
        for k in ("names", "depth_mm"):
            check(k in tbl, src, f"probes.{k}", "missing", "names and depth_mm given together")
        probes = Probes(coerce(tbl["names"], list[str], "probes.names", src),
                        coerce(tbl["depth_mm"], list[float], "probes.depth_mm", src))
    check(len(probes.names) == len(probes.depth_mm), src, "probes.depth_mm",
          f"{len(probes.depth_mm)} depths for {len(probes.names)} names", "one depth per name")
    for i, n in enumerate(probes.names):
        check(n != "" and probes.names.count(n) == 1, src, f"probes.names[{i}]",
              f"duplicate or empty name {show(n)}", "unique non-empty names")
    nodes = np.array(z_nodes_mm(thick, [l.cells for l in layers], hy_growth))
    for i, d in enumerate(probes.depth_mm):
        near = nodes[np.argsort(np.abs(nodes - d))[:2]]
        check(abs(near[0] - d) <= PROBE_TOL_MM, src, f"probes.depth_mm[{i}]",
              f"{d} mm is not a node depth of the lattice",
              f"node depths, nearest {sorted(float(round(x, 6)) for x in near)} mm")
    return probes


def read_effects(raw, src) -> list[EffectSpec]:
    """The [[effects]] tables as EffectSpecs, every parameter a finite number.

    Parameters
    ----------
    raw : dict
        The merged raw scene.
    src : str
        The scene's source, named first in a message.

    Returns
    -------
    list of EffectSpec
    """
    entries = raw.get("effects", [])
    check(isinstance(entries, list), src, "effects", "expected an array of tables",
          "[[effects]] tables")
    out = []
    for i, e in enumerate(entries):
        key = f"effects[{i}]"
        e = as_table(e, key, src)
        check("kind" in e, src, f"{key}.kind", "missing",
              'a built-in effect name or "file.py:ClassName"')
        kind = _str(e["kind"], f"{key}.kind", src)
        check(kind.strip() != "", src, f"{key}.kind", "empty", "an effect name")
        params = {k: _effect_param(v, f"{key}.{k}", src) for k, v in e.items() if k != "kind"}
        out.append(EffectSpec(kind, params))
    return out


def _effect_param(v, key, src) -> float:
    x = _float(v, key, src)
    check_range(math.isfinite(x), src, key, x, "a finite number within the effect's bounds")
    return x


def check_name(name, src: str) -> str:
    """The scene's name, which names its output folder: a string that is not a path.

    Parameters
    ----------
    name : object
        The raw name (None: missing).
    src : str
        The scene's source, named first in a message.

    Returns
    -------
    str
    """
    check(name is not None, src, "name", "missing", "a scene name")
    name = _str(name, "name", src)
    check(name.strip(". ") != "" and not set("/\\\0") & set(name) and ".." not in name,
          src, "name", f"{show(name)} is a path, not a name (it names the output folder)",
          "a name without /, \\ or .. (outputs.directory or --out choose the folder)")
    return name


def scene_from_dict(raw: dict, source: str | None = None) -> Scene:
    """Validate a merged raw scene dict (no `extends`) and build the Scene.

    Parameters
    ----------
    raw : dict
        The scene as TOML gives it, `extends` resolved.
    source : str, optional
        The file it came from, named in messages ("<dict>" when None).

    Returns
    -------
    Scene
    """
    src = source or "<dict>"
    as_table(raw, "(scene)", src)
    check("extends" not in raw, src, "extends", "not resolved by scene_from_dict",
          "load_scene() resolves extends")
    no_unknown(raw, TOP_KEYS, "", src)
    name = check_name(raw.get("name", Path(source).stem if source else None), src)
    names, size_xy, size_z = read_rev(raw, src)
    _check_layer_names(raw, names, src)
    lattice = lattice_spec(raw, names, size_xy, src)
    geometry = read_geometry(raw, lattice.preset, src)
    layers = _layers(raw, names, lattice.cells_z, src)
    depth_mm = layer_bounds_mm([l.thickness_mm for l in layers])[-1]
    if size_z is not None:
        check(abs(size_z - depth_mm) <= 1e-9 * depth_mm, src, "rev.size_mm[2]",
              f"{size_z} mm but the layers sum to {depth_mm} mm", "the sum, or [x, y] only")
    jet = read_section(raw, "jet", Jet, src)
    check_jet(jet, src)
    schedule = read_section(raw, "schedule", Schedule, src)
    check_schedule(schedule, src)
    outputs = read_section(raw, "outputs", Outputs, src)
    check_outputs(outputs, schedule, src)
    solver = read_section(raw, "solver", Solver, src)
    check_solver(solver, src)
    return Scene(name=name, source=source, size_mm=(size_xy[0], size_xy[1], depth_mm),
                 layers=layers, lattice=lattice, jet=jet, schedule=schedule,
                 probes=read_probes(raw, layers, lattice.hy_growth, src), outputs=outputs,
                 solver=solver, effects=read_effects(raw, src), geometry=geometry)

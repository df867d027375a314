"""Parameter overrides on a Scene already built: dotted keys (`{"layers.HY.E_inf_MPa": 0.003}`,
`--set`, a fit's members) applied to the nested dataclasses, nothing written out as TOML.

A layer's values and the fields of jet, schedule, outputs and solver are replaced one by one
(`dataclasses.replace`); the tables whose values hang together (rev, lattice, probes, effects)
are read again by their section reader from the table a file would hold, the override set in
it. Each value is checked by the same rules, and refused with the same one-line `SceneError`,
as the key would be in a scene file (`scene_checks`); what a change implies is checked again
(a layer's thickness or a new lattice against the probes' node depths, the schedule against
the snapshot times). Keys:

- `name`; `rev.size_mm`, `rev.geometry` (`rev.layers` is the scene's and not overridden);
- `material.X`: X in every layer; `layers.NAME.X`: X in that layer;
- `lattice.K` (and `lattice.cells_z.NAME`): a new `lattice.preset` brings that preset's values
  for every key the scene left at its old preset's (`lattice_presets.preset_departures`), and
  its geometry when the old preset was a named one;
- `jet.K`, `schedule.K`, `outputs.K`, `solver.K`, or a whole table;
- `probes.names`, `probes.depth_mm`; `effects` (a list of tables), `effects.I`, `effects.I.K`.

The value None deletes a key as it would in a file: the field's default, the preset's value, a
missing required value (an error), an effect parameter or table left out. Overrides apply in
their order, a later one winning over an earlier one on the same value.
"""
import copy
import dataclasses

from .lattice_presets import preset_departures
from .scene_checks import (LAYER_KEYS, MATERIAL_KEYS, TOP_KEYS, check_jet, check_name,
                           check_outputs, check_schedule, check_solver, lattice_spec,
                           layer_value, read_effects, read_geometry, read_probes, read_rev)
from .scene_schema import Jet, Outputs, Scene, Schedule, Solver, layer_bounds_mm
from .scene_values import check, coerce, fail, no_unknown, read_section, set_dotted, show

_SECTIONS = {"jet": (Jet, check_jet), "schedule": (Schedule, check_schedule),
             "outputs": (Outputs, None), "solver": (Solver, check_solver)}


def apply_overrides(scene: Scene, overrides: dict | None) -> Scene:
    """The scene with dotted-key overrides applied to its dataclasses.

    Parameters
    ----------
    scene : Scene
        The scene; it is not changed.
    overrides : dict or None
        Dotted keys and their values (the module docstring lists them); `material.X` means X
        in every layer.

    Returns
    -------
    Scene
        `scene` itself when there are no overrides, else a new Scene sharing nothing mutable
        with it; `source` stays the scene's (relative paths of user effects).

    Raises
    ------
    SceneError
        One line naming the key, as for the same key in a scene file.
    """
    if not overrides:
        return scene
    src = scene.source or "<dict>"
    out = copy.deepcopy(scene)
    raw = {}            # tables re-read whole as a file holds them: rev, lattice, probes, effects
    touched = set()     # the top keys overridden
    for dotted, value in overrides.items():
        check(isinstance(dotted, str) and dotted != "", src, f"(override {show(dotted)})",
              "not a dotted key", 'strings like "jet.flux_nl_min"')
        top, *rest = dotted.split(".")
        check(top in TOP_KEYS, src, top, "unknown key", ", ".join(TOP_KEYS))
        if top == "name":
            _check_leaf(rest, dotted, src)
            out.name = check_name(value, src)
        elif top in ("material", "layers"):
            _set_layers(out, top, rest, value, dotted, src)
        elif top in _SECTIONS:
            _set_section(out, top, rest, value, dotted, src)
        else:
            if top not in touched:
                _raw_table(out, raw, top)
            set_dotted(raw, {dotted: value}, src)
        touched.add(top)
    _recheck(out, raw, touched, src)
    return out


def _check_leaf(rest: list[str], dotted: str, src: str):
    """A key that names a value may not go on into a table."""
    if rest:
        fail(src, dotted, f"{dotted[:-len('.'.join(rest)) - 1]} is a value, not a table",
             "a path of table keys")


def _set_layers(out: Scene, top: str, rest: list[str], value, dotted: str, src: str):
    """`material.X` (every layer) or `layers.NAME.X` (one), each value checked as in a file."""
    names = [l.name for l in out.layers]
    if top == "material":
        check(len(rest) == 1, src, dotted, "not a material value", ", ".join(MATERIAL_KEYS))
        no_unknown({rest[0]: value}, MATERIAL_KEYS, "material", src)
        targets, k = names, rest[0]
    else:
        check(len(rest) == 2, src, dotted, "not a layer value",
              "layers.NAME." + ", layers.NAME.".join(LAYER_KEYS))
        check(rest[0] in names, src, f"layers.{rest[0]}", "not in rev.layers", ", ".join(names))
        no_unknown({rest[1]: value}, LAYER_KEYS, f"layers.{rest[0]}", src)
        targets, k = [rest[0]], rest[1]
    for i, layer in enumerate(out.layers):
        if layer.name in targets:
            key = dotted if top == "layers" else f"layers.{layer.name}.{k}"
            check(value is not None or k == "eta_v_MPa_s", src, key, "missing",
                  f"set it in [layers.{layer.name}] or [material]")
            out.layers[i] = dataclasses.replace(layer, **{k: layer_value(k, value, key, src)})


def _set_section(out: Scene, top: str, rest: list[str], value, dotted: str, src: str):
    """One field of jet, schedule, outputs or solver (None: its default), or the whole table."""
    cls = _SECTIONS[top][0]
    if not rest:
        table = {} if value is None else value
        setattr(out, top, read_section({top: table}, top, cls, src))
        return
    _check_leaf(rest[1:], dotted, src)
    k = rest[0]
    spec = {f.name: f for f in dataclasses.fields(cls)}
    no_unknown({k: value}, tuple(spec), top, src)
    f = spec[k]
    if value is None:
        new = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
    else:
        new = coerce(value, f.type, dotted, src)
    setattr(out, top, dataclasses.replace(getattr(out, top), **{k: new}))


def _raw_table(out: Scene, raw: dict, top: str):
    """The table `top` as a scene file would hold it (scene_toml writes the same)."""
    if top == "lattice":
        raw[top] = copy.deepcopy(dict(preset_departures(out.lattice)))
    elif top == "rev":
        raw[top] = {"size_mm": list(out.size_mm[:2]), "layers": [l.name for l in out.layers]}
        if out.lattice.preset == "custom":       # a named preset carries its geometry
            raw[top]["geometry"] = out.geometry
    elif top == "probes":
        raw[top] = {"names": list(out.probes.names), "depth_mm": list(out.probes.depth_mm)}
    else:
        raw[top] = [{"kind": e.kind, **e.params} for e in out.effects]


def _recheck(out: Scene, raw: dict, touched: set, src: str):
    """Re-read the raw tables and check again what the changed values bear on."""
    names, size_z = [l.name for l in out.layers], None
    if touched & {"lattice", "rev"}:
        for top in ("rev", "lattice"):
            if top not in touched:
                _raw_table(out, raw, top)
        given, size_xy, size_z = read_rev(raw, src)
        check(given == names, src, "rev.layers", "not an override (the layers are the "
              "scene's)", "rev.size_mm, rev.geometry")
        out.lattice = lattice_spec(raw, names, size_xy, src)
        out.geometry = read_geometry(raw, out.lattice.preset, src)
        out.layers = [dataclasses.replace(l, cells=out.lattice.cells_z[l.name])
                      for l in out.layers]
        out.size_mm = (size_xy[0], size_xy[1], out.size_mm[2])
    depth = layer_bounds_mm([l.thickness_mm for l in out.layers])[-1]
    if touched & {"lattice", "rev"} and size_z is not None:
        check(abs(size_z - depth) <= 1e-9 * depth, src, "rev.size_mm[2]",
              f"{size_z} mm but the layers sum to {depth} mm", "the sum, or [x, y] only")
    out.size_mm = (out.size_mm[0], out.size_mm[1], depth)
    for top in ("jet", "schedule", "solver"):
        if top in touched:
            _SECTIONS[top][1](getattr(out, top), src)
    if touched & {"outputs", "schedule"}:
        check_outputs(out.outputs, out.schedule, src)
    if touched & {"probes", "layers", "material", "lattice", "rev"}:
        if "probes" not in touched:
            _raw_table(out, raw, "probes")
        out.probes = read_probes(raw, out.layers, out.lattice.hy_growth, src)
    if "effects" in touched:
        out.effects = read_effects(raw, src)

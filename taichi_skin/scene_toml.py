"""Writing a scene as a complete, self-contained TOML file (no extends) that loads back equal."""
import json
import re
from dataclasses import fields

from .lattice_presets import preset_departures, preset_geometry
from .scene_schema import Scene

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


def scene_to_toml(scene: Scene) -> str:
    """The scene as a complete, self-contained TOML file (no extends) that loads back equal.

    The [lattice] table holds only the keys that depart from the preset, so that a later
    `lattice.preset` override brings the new preset's cells.

    Parameters
    ----------
    scene : Scene
        The scene.

    Returns
    -------
    str
        The TOML text.
    """
    s = scene
    lines = [f"# Scene {s.name}: self-contained, written by taichi_skin.scene_toml.scene_to_toml",
             f"name = {_toml_value(s.name)}"]
    rev = [("size_mm", list(s.size_mm[:2])), ("layers", [l.name for l in s.layers])]
    if preset_geometry(s.lattice.preset) is None:   # a named preset carries its geometry
        rev.append(("geometry", s.geometry))
    lines += _toml_table("[rev]", rev)
    for l in s.layers:
        lines += _toml_table(f"[layers.{_toml_key(l.name)}]",
                             [(k, v) for k, v in _dataclass_items(l) if k not in ("name", "cells")])
    lines += _toml_table("[lattice]", preset_departures(s.lattice))
    for header, obj in (("[jet]", s.jet), ("[schedule]", s.schedule), ("[probes]", s.probes),
                        ("[outputs]", s.outputs), ("[solver]", s.solver)):
        lines += _toml_table(header, _dataclass_items(obj))
    for e in s.effects:
        lines += _toml_table("[[effects]]", [("kind", e.kind), *e.params.items()])
    return "\n".join(lines) + "\n"

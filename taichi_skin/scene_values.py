"""The words and typed reads of scene validation: the one-line `SceneError` (`fail`,
`check`, `check_range`), a raw TOML value checked against a dataclass field's type (`coerce`),
a table read into a section dataclass (`read_section`), and dotted keys set in a raw scene
(`set_dotted`). `scene_checks` (the sections' rules) and `scene_overrides` word every problem
through these, so a value is refused with the same line wherever it comes from."""
import copy
import math
import types
import typing
from dataclasses import fields

from .scene_schema import SceneError

NUMBER = "a number (int or float; bool is not a number)"


def fail(src: str, key: str, problem: str, allowed: str):
    """Raise SceneError with the one line `<src>: <key>: <problem>; allowed: <allowed>`.

    Parameters
    ----------
    src : str
        The scene's source, named first in a message.
    key : str
        The dotted key (`layers.HY.E_inf_MPa`, `effects[0].kind`).
    problem, allowed : str
        What is wrong, and what would be allowed.
    """
    msg = f"{src}: {key}: {problem}; allowed: {allowed}"
    raise SceneError(" ".join(msg.split()))  # one line, whatever the values contain


def show(v) -> str:
    """A value as a message shows it: its repr, cut to 60 characters.

    Parameters
    ----------
    v : object
        The value.

    Returns
    -------
    str
    """
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _join(prefix: str, key) -> str:
    return f"{prefix}.{key}" if prefix else str(key)


def check(ok: bool, src: str, key: str, problem: str, allowed: str):
    """`fail` unless ok.

    Parameters
    ----------
    ok : bool
        The condition that must hold.
    src : str
        The scene's source, named first in a message.
    key, problem, allowed : str
        As for `fail`.
    """
    if not ok:
        fail(src, key, problem, allowed)


def check_range(ok: bool, src: str, key: str, value, allowed: str):
    """`fail` with "<value> is out of range" unless ok.

    Parameters
    ----------
    ok : bool
        Whether value lies in its range.
    src : str
        The scene's source, named first in a message.
    key : str
        The dotted key.
    value : object
        The value named in the message.
    allowed : str
        The range allowed.
    """
    check(ok, src, key, f"{value} is out of range", allowed)


def _float(v, key, src) -> float:
    check(isinstance(v, (int, float)) and not isinstance(v, bool), src, key,
          f"expected a number, got {show(v)}", NUMBER)
    check(not math.isnan(v), src, key, "nan is not a value", NUMBER)
    return float(v)


def _int(v, key, src) -> int:
    check(isinstance(v, int) and not isinstance(v, bool), src, key,
          f"expected an integer, got {show(v)}", "an integer")
    return v


def _str(v, key, src) -> str:
    check(isinstance(v, str), src, key, f"expected a string, got {show(v)}", "a string")
    return v


def _bool(v, key, src) -> bool:
    check(isinstance(v, bool), src, key, f"expected true or false, got {show(v)}", "true, false")
    return v


def as_table(v, key, src) -> dict:
    """v, which must be a table.

    Parameters
    ----------
    v : object
        The raw value.
    key, src : str
        The dotted key and the scene's source, named in an error.

    Returns
    -------
    dict
    """
    check(isinstance(v, dict), src, key, f"expected a table, got {show(v)}", "a TOML table")
    return v


def no_unknown(tbl: dict, allowed, prefix: str, src: str):
    """Refuse a key of tbl that is not in allowed, naming it `<prefix>.<key>`.

    Parameters
    ----------
    tbl : dict
        A table of a scene.
    allowed : sequence of str
        Its keys.
    prefix : str
        The table's dotted key ("" at the top).
    src : str
        The scene's source, named first in a message.
    """
    for k in tbl:
        check(k in allowed, src, _join(prefix, k), "unknown key", ", ".join(allowed))


def coerce(v, hint, key, src):
    """Check v against a dataclass field's type hint; ints become floats where floats belong.

    Parameters
    ----------
    v : object
        The raw value.
    hint : type
        The field's hint (float, int, str, bool, list[...], tuple[...], X | None).
    key : str
        The dotted key; list elements are named `key[i]`.
    src : str
        The scene's source, named first in a message.

    Returns
    -------
    object
        The value, of the hinted type.
    """
    if typing.get_origin(hint) in (typing.Union, types.UnionType):  # "X | None": TOML has no null
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (list, tuple):
        check(isinstance(v, (list, tuple)), src, key, f"expected an array, got {show(v)}",
              "an array")
        if origin is tuple:
            check(len(v) == len(args), src, key, f"expected {len(args)} values, got {len(v)}",
                  f"an array of {len(args)} values")
            return tuple(coerce(x, a, f"{key}[{i}]", src) for i, (x, a) in enumerate(zip(v, args)))
        return [coerce(x, args[0], f"{key}[{i}]", src) for i, x in enumerate(v)]
    return {float: _float, int: _int, str: _str, bool: _bool}[hint](v, key, src)


def check_choice(v: str, choices, key, src):
    """Refuse v unless it is one of choices (listed in the message).

    Parameters
    ----------
    v : str
        The value.
    choices : sequence of str
        The allowed values.
    key, src : str
        The dotted key and the scene's source, named in an error.
    """
    check(v in choices, src, key, f"unknown value {show(v)}", ", ".join(choices))


def read_section(raw: dict, key: str, cls, src: str):
    """Build dataclass cls from table raw[key]: defaults for absent keys, no unknown keys.

    Parameters
    ----------
    raw : dict
        The merged raw scene.
    key : str
        The table (jet, schedule, outputs, solver).
    cls : type
        Its dataclass.
    src : str
        The scene's source, named first in a message.

    Returns
    -------
    cls
    """
    tbl = as_table(raw.get(key, {}), key, src)
    hints = {f.name: f.type for f in fields(cls)}
    no_unknown(tbl, tuple(hints), key, src)
    return cls(**{k: coerce(v, hints[k], f"{key}.{k}", src) for k, v in tbl.items()})


def _slot(node, part: str, parts: list[str], i: int, src: str):
    """The (container, key) that dotted part i names inside node."""
    if isinstance(node, dict):
        return node, part
    if isinstance(node, list):
        check(part.isdigit() and int(part) < len(node), src, ".".join(parts[: i + 1]),
              "no such array index", f"0 to {len(node) - 1}")
        return node, int(part)
    fail(src, ".".join(parts), f"{'.'.join(parts[:i])} is a value, not a table",
         "a path of table keys")


def set_dotted(raw: dict, overrides: dict, src: str):
    """Set dotted keys ("layers.HY.E_inf_MPa") in raw; integer parts index arrays; None deletes.

    Parameters
    ----------
    raw : dict
        A raw scene (or part of one), changed in place.
    overrides : dict
        Dotted keys and their values.
    src : str
        The scene's source, named first in a message.
    """
    for dotted, value in overrides.items():
        check(isinstance(dotted, str) and dotted != "", src, f"(override {show(dotted)})",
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

"""The catalogue of effects: the built-in ones and user files, looked up by a scene's
`[[effects]] kind`, and the Effect objects of an ensemble built from its scenes."""
from __future__ import annotations

import importlib.util
import traceback
from pathlib import Path

from . import builtin, laws  # noqa: F401  (fill the registry)
from .base import Effect, registry


def effect_class(kind: str, base_dir: str | Path | None = None) -> type:
    """A built-in effect by name, or "file.py:ClassName" loaded from a user file.

    Parameters
    ----------
    kind : str
        A registered name (`second_maxwell`, ...) or "file.py:ClassName".
    base_dir : path, optional
        Where a relative file lies (the scene file's folder).

    Returns
    -------
    type
        The Effect subclass. ValueError (one line, with what is allowed) for an unknown kind,
        a missing file, a file that fails to import or lacks the class.
    """
    if ":" in kind:
        file, cls_name = kind.rsplit(":", 1)
        path = Path(file)
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        if not path.exists():
            raise ValueError(f"effects.kind: file {path} not found; allowed: a built-in effect "
                             f"({', '.join(sorted(registry))}) or 'file.py:ClassName'")
        mod = _run_user_file(path)
        cls = getattr(mod, cls_name, None)
        if not (isinstance(cls, type) and issubclass(cls, Effect)):
            raise ValueError(f"effects.kind: {kind}: no Effect subclass {cls_name!r} in "
                             f"{path}; allowed: the name of a class deriving from "
                             "taichi_skin.effects.Effect")
        return cls
    if kind not in registry:
        raise ValueError(f"effects.kind: unknown effect {kind!r}; allowed: "
                         f"{', '.join(sorted(registry))} or 'file.py:ClassName'")
    return registry[kind]


def _run_user_file(path: Path):
    """Import a user effect file (it is Python code and runs); its own faults become one line
    naming the file and line, not a traceback."""
    spec = importlib.util.spec_from_file_location(f"taichi_skin_user_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    allowed = "a Python file that runs and defines an Effect subclass"
    try:
        spec.loader.exec_module(mod)
    except SyntaxError as e:
        raise ValueError(f"effects.kind: {path}:{e.lineno}: syntax error: {e.msg}; "
                         f"allowed: {allowed}") from None
    except Exception as e:       # whatever the user's code raises while it is imported
        line = next((f.lineno for f in reversed(traceback.extract_tb(e.__traceback__))
                     if Path(f.filename).resolve() == path.resolve()), None)
        where = f"{path}:{line}" if line else str(path)
        what = " ".join(str(e).split())
        raise ValueError(f"effects.kind: {where}: {type(e).__name__}: {what}; "
                         f"allowed: {allowed}") from None
    return mod


def build_effects(scenes, ctx=None) -> list[Effect]:
    """One Effect object per kind used by any member; absent members get the off values.

    Parameters
    ----------
    scenes : sequence of Scene
        The ensemble members' scenes.
    ctx : EffectContext, optional
        The context of the simulation they join (None: the values only, no kernel terms).

    Returns
    -------
    list of Effect
    """
    kinds: dict[str, type] = {}
    per_member: dict[str, list[dict]] = {}
    for b, s in enumerate(scenes):
        base_dir = Path(s.source).parent if s.source else None
        for i, spec in enumerate(s.effects):
            cls = effect_class(spec.kind, base_dir)
            for k in spec.params:
                if k not in cls.params:
                    raise ValueError(f"effects[{i}].{k}: unknown parameter of {cls.name}; "
                                     f"allowed: {', '.join(cls.params)}")
            kinds[cls.name] = cls
            per_member.setdefault(cls.name, [{} for _ in scenes])[b] = dict(spec.params)
    return [cls(per_member[name], ctx) for name, cls in kinds.items()]


def axisymmetric_problems(scenes) -> list[str]:
    """The effects of the scenes that cannot run on the axisymmetric lattice.

    Parameters
    ----------
    scenes : sequence of Scene
        The ensemble members' scenes.

    Returns
    -------
    list of str
        One line per such effect, naming it and why (empty: all can).
    """
    return [f"{e.name} {why}" for e in build_effects(scenes, None)
            if (why := e.axisymmetric_problem())]

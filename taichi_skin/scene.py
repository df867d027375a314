"""Reading scene files: `load_scene` resolves `extends`, applies dotted overrides to the merged
raw dict, validates it (`scene_checks`) and checks a file's effects.

- `extends = "parent.toml"` or `extends = ["a.toml", "b.toml"]` (merged left to right), paths
  relative to the file, under the top scene's folder or the shipped scenes (`allow_any_path`
  for others). Tables are deep-merged and this file wins; arrays (`effects` included) are
  replaced whole. A bare name (`young_in_vivo`) that is no file names a shipped scene.
- A scene file's effects are resolved when it loads (a user effect file is Python code and
  runs then; it must lie under the scene's folder too) and their parameters checked against
  the effects' `Param` bounds; a dict scene (a fit's member) is checked for finite values only.
- `overrides` (flat dotted keys, `{"layers.HY.E_inf_MPa": 0.003}`) are applied to the merged raw
  dict before validation; the value None deletes a key. A Scene already built takes overrides
  through `scene_overrides.apply_overrides`.

Every problem raises `SceneError` with one line `<source>: <dotted.key>: <problem>; allowed: <...>`.
"""
import copy
import warnings
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from .scene_checks import scene_from_dict
from .scene_schema import Scene, SceneError, Schedule
from .scene_values import check, check_range, fail, set_dotted, show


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
        fail(referrer, "extends", f"{path} is outside the scene's folder",
             f"files under {roots[0]} or the shipped scenes {roots[1]} (--allow-any-path to "
             "read others)")
    if resolved in chain:
        loop = " -> ".join(p.name for p in (*chain[chain.index(resolved):], resolved))
        fail(referrer, "extends", f"cycle {loop}", "a chain of files without cycles")
    if not resolved.is_file():
        if referrer is None:
            fail(str(path), "(file)", "a folder, not a scene file" if path.is_dir() else
                 "no such scene file", "an existing TOML file")
        fail(referrer, "extends", f"no such file {path}", "paths relative to the extending file")
    try:
        raw = tomllib.loads(_read_text(resolved, str(path)))
    except tomllib.TOMLDecodeError as e:
        fail(str(path), "(toml)", str(e), "valid TOML")
    return _resolve_extends(raw, resolved.parent, str(path), (*chain, resolved), roots)


def _read_text(path: Path, src: str) -> str:
    """The file as text (a BOM is dropped); a binary file or a byte that is not UTF-8 is named
    with its line instead of a UnicodeDecodeError traceback."""
    data = path.read_bytes()
    if b"\x00" in data:
        line = data[:data.index(b"\x00")].count(b"\n") + 1
        fail(f"{src}:{line}", "(file)", "a binary file, not text", "a UTF-8 TOML text file")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        fail(f"{src}:{line}", "(file)", f"byte 0x{data[e.start]:02x} is not UTF-8",
             "a UTF-8 text file (save it as UTF-8)")


def _resolve_extends(raw: dict, base_dir: Path, src: str, chain: tuple[Path, ...],
                     roots=None) -> dict:
    parents = raw.pop("extends", [])
    if isinstance(parents, str):
        parents = [parents]
    check(isinstance(parents, list) and all(isinstance(p, str) for p in parents), src,
          "extends", f"{show(parents)} is not a path",
          "a path or an array of paths (merged left to right)")
    merged = {}
    for p in parents:
        merged = _deep_merge(merged, _read_chain(base_dir / p, chain, src, roots))
    return _deep_merge(merged, raw)


def load_scene(path_or_dict, overrides: dict | None = None, allow_any_path: bool = False) -> Scene:
    """Load a scene file (or raw dict, `extends` relative to the cwd), apply overrides, validate.

    Parameters
    ----------
    path_or_dict : str, Path or dict
        A scene file, a bare name (`young_in_vivo`) that is no file and names a shipped scene,
        or a raw scene dict.
    overrides : dict, optional
        Dotted keys set in the merged raw dict before validation; None deletes a key.
    allow_any_path : bool
        Let `extends` and user effect files lie outside the scene's folder (the cwd for a
        dict) and the shipped scenes.

    Returns
    -------
    Scene
        The validated scene; `source` is the file (None for a dict).
    """
    if isinstance(path_or_dict, dict):
        source = None
        roots = None if allow_any_path else (Path.cwd().resolve(), shipped_scenes_dir())
        raw = _resolve_extends(copy.deepcopy(path_or_dict), Path.cwd(), "<dict>", (), roots)
    else:
        path = _scene_file(path_or_dict)
        source = str(path)
        roots = None if allow_any_path else (path.resolve().parent, shipped_scenes_dir())
        raw = _read_chain(path, (), None, roots)
    set_dotted(raw, overrides or {}, source or "<dict>")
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


def _check_effects(scene: Scene, src: str, roots=None):
    """Every effect of a scene file resolves (a user file is Python code: it runs here, at load
    time), once per kind, its parameters within their Param bounds or at the off value."""
    from .effects import effect_class     # effects import numpy only; taichi when a run builds them
    base_dir = Path(src).parent
    first: dict[str, int] = {}
    for i, e in enumerate(scene.effects):
        key = f"effects[{i}]"
        file = base_dir / e.kind.rsplit(":", 1)[0] if ":" in e.kind else None
        check(file is None or _inside(file.resolve(), roots), src, f"{key}.kind",
              f"{file} is outside the scene's folder (a user effect is Python code that runs)",
              f"files under {roots and roots[0]} or the shipped scenes (--allow-any-path to "
              "run others)")
        try:
            cls = effect_class(e.kind, base_dir)
        except ValueError as exc:
            raise SceneError(f"{src}: {key}.kind: {str(exc).removeprefix('effects.kind: ')}") \
                from None
        check(cls.name not in first, src, f"{key}.kind",
              f"a second {cls.name} (the first is effects[{first.get(cls.name)}])",
              "one effect of each kind (put all its parameters in one table)")
        first[cls.name] = i
        for k, v in e.params.items():
            check(k in cls.params, src, f"{key}.{k}", f"unknown parameter of {cls.name}",
                  ", ".join(cls.params))
            p = cls.params[k]
            lo, hi = min(p.lower, p.off), max(p.upper, p.off)
            unit = "" if p.unit == "-" else f" {p.unit}"
            check_range(lo <= v <= hi, src, f"{key}.{k}", v,
                        f"{lo:g} to {hi:g}{unit} ({p.off:g} switches it off)")

"""The cohort manifest: one row per subject (and site, repeat, protocol), defaults in a header.

TOML (docs/cohort.md)::

    name = "forearm_pilot"
    groups = ["age_band", "site"]           # the group columns (free names)
    rows_csv = "rows.csv"                   # optional: the rows as a spreadsheet table

    [defaults]                              # every row key; a row's own value wins
    scene = "../young_in_vivo.toml"         # a scene file (relative to the manifest) or a
    lattice = "axi_converged"               # shipped scene's name; a lattice preset
    set = { "jet.flux_nl_min" = 20.0 }      # scene overrides
    do = ["fit", "diagnose"]                # compare | fit | diagnose | all
    free = ["HY.E_inf_MPa", "all.E1_MPa", "all.eta_d_MPa_s"]
    fit = { max_iter = 20, check_lattice = "none" }
    diagnose = { candidates = ["second_maxwell", "sensor_drift"], confirm = "linear" }

    [[rows]]
    subject = "S01", age_band = "young", site = "forearm", data = ["data/s01.csv"]

A CSV manifest (or `rows_csv`) holds one row per line, the header naming the row keys and
the group columns; `set.KEY`, `fit.KEY` and `diagnose.KEY` columns give single options; lists
are `;`-separated; an empty cell takes the default. A CSV manifest's header table is its
leading `# key = value` lines (TOML values). Every problem raises ManifestError, one line:
`<file>:<line>: <key>: <problem>; allowed: <what is>`.
"""
from __future__ import annotations

import csv
import io
import re
from dataclasses import dataclass, field
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

TASKS = ("compare", "fit", "diagnose")
ROW_KEYS = ("subject", "id", "scene", "lattice", "set", "data", "do", "free", "fit",
            "diagnose")
TOP_KEYS = ("name", "groups", "rows_csv", "defaults", "rows")
FIT_KEYS = ("max_iter", "check_lattice", "jacobian_lattice", "start", "bounds")
DIAGNOSE_KEYS = ("candidates", "top", "confirm", "floor", "max_iter", "jacobian_lattice")
CONFIRM_MODES = ("fit", "linear", "auto", "none")
ROW_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


class ManifestError(ValueError):
    """A manifest that cannot be used as it is (one-line message)."""


@dataclass(frozen=True)
class FitSettings:
    """The options of a row's fit (fit.fit's keyword arguments)."""
    max_iter: int = 20
    check_lattice: str | None = None
    jacobian_lattice: str | None = None
    start: dict = field(default_factory=dict)
    bounds: dict = field(default_factory=dict)     # {name: (lo | None, hi | None)}


@dataclass(frozen=True)
class DiagnoseSettings:
    """The options of a row's diagnosis (diagnose.diagnose's keyword arguments)."""
    candidates: tuple | None = None
    top: int = 3
    confirm: str = "fit"
    floor: bool = True
    max_iter: int = 12
    jacobian_lattice: str | None = None


@dataclass(frozen=True)
class RowSpec:
    """One row of a cohort: who, which scene and data, what to do, with which options."""
    row_id: str
    subject: str
    groups: dict                     # {group column: label}
    scene: str                       # a scene path (absolute) or a shipped scene's name
    overrides: dict                  # scene overrides, the lattice preset included
    data: tuple                      # measurement paths (absolute)
    tasks: tuple                     # a subset of TASKS, in that order
    free: tuple
    fit: FitSettings
    diagnose: DiagnoseSettings
    where: str                       # "<file>:<line>", for messages


@dataclass(frozen=True)
class Manifest:
    """A cohort: its name, its group columns and its rows."""
    name: str
    path: Path
    group_columns: tuple
    rows: tuple


def _fail(where, key, problem, allowed):
    raise ManifestError(f"{where}: {key}: {problem}; allowed: {allowed}")


def _as_list(value, where, key, what="a string or a list of strings") -> list:
    if isinstance(value, str):
        return [v.strip() for v in re.split(r"[;,]", value) if v.strip()]
    if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        return [v.strip() for v in value if v.strip()]
    _fail(where, key, f"{value!r} is not {what}", what)


def _tasks(value, where) -> tuple:
    items = _as_list(value, where, "do")
    if "all" in items:
        items = list(TASKS)
    bad = [t for t in items if t not in TASKS]
    if bad or not items:
        _fail(where, "do", f"{bad[0] if bad else 'nothing'!r} is not a task",
              "compare, fit, diagnose, all (a list or comma-separated)")
    return tuple(t for t in TASKS if t in items)


def _int(value, where, key, low=1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        _fail(where, key, f"{value!r} is not an integer >= {low}", f"an integer >= {low}")
    return value


def _opt_str(value, where, key):
    if value is None or value == "" or value == "none":
        return None
    if not isinstance(value, str):
        _fail(where, key, f"{value!r} is not a string", "a preset name, or none")
    return value


def _fit_settings(table: dict, where) -> FitSettings:
    bad = set(table) - set(FIT_KEYS)
    if bad:
        _fail(where, f"fit.{sorted(bad)[0]}", "unknown option", ", ".join(FIT_KEYS))
    start = table.get("start", {})
    if not isinstance(start, dict) or not all(isinstance(v, (int, float)) for v in start.values()):
        _fail(where, "fit.start", f"{start!r} is not a table of numbers", "{NAME = value}")
    bounds = {}
    for k, v in (table.get("bounds") or {}).items():
        if (not isinstance(v, (list, tuple)) or len(v) != 2
                or not all(x is None or x == "" or isinstance(x, (int, float)) for x in v)):
            _fail(where, f"fit.bounds.{k}", f"{v!r} is not a pair", "[lo, hi] ('' for open)")
        bounds[k] = tuple(None if x == "" or x is None else float(x) for x in v)
    return FitSettings(max_iter=_int(table.get("max_iter", 20), where, "fit.max_iter"),
                       check_lattice=_opt_str(table.get("check_lattice"), where,
                                              "fit.check_lattice"),
                       jacobian_lattice=_opt_str(table.get("jacobian_lattice"), where,
                                                 "fit.jacobian_lattice"),
                       start={k: float(v) for k, v in start.items()}, bounds=bounds)


def _diagnose_settings(table: dict, where) -> DiagnoseSettings:
    bad = set(table) - set(DIAGNOSE_KEYS)
    if bad:
        _fail(where, f"diagnose.{sorted(bad)[0]}", "unknown option", ", ".join(DIAGNOSE_KEYS))
    cands = table.get("candidates")
    confirm = table.get("confirm", "fit")
    if confirm not in CONFIRM_MODES:
        _fail(where, "diagnose.confirm", f"{confirm!r}", ", ".join(CONFIRM_MODES))
    floor = table.get("floor", True)
    if not isinstance(floor, bool):
        _fail(where, "diagnose.floor", f"{floor!r} is not true or false", "true, false")
    return DiagnoseSettings(
        candidates=None if cands in (None, "", []) else tuple(
            _as_list(cands, where, "diagnose.candidates")),
        top=_int(table.get("top", 3), where, "diagnose.top"), confirm=confirm, floor=floor,
        max_iter=_int(table.get("max_iter", 12), where, "diagnose.max_iter"),
        jacobian_lattice=_opt_str(table.get("jacobian_lattice"), where,
                                  "diagnose.jacobian_lattice"))


def _scene_ref(value, base: Path, where) -> str:
    if not isinstance(value, str) or not value:
        _fail(where, "scene", f"{value!r}", "a scene file relative to the manifest, or the "
              "name of a shipped scene")
    p = (base / value)
    if value.endswith(".toml") or p.exists():
        return str(p.resolve())
    return value                       # a shipped scene's name (load_scene resolves it)


def _merge(defaults: dict, row: dict) -> dict:
    """The row over the defaults; the `set`, `fit` and `diagnose` tables merged key by key."""
    out = {**defaults, **row}
    for k in ("set", "fit", "diagnose"):
        if isinstance(defaults.get(k), dict) and isinstance(row.get(k), dict):
            out[k] = {**defaults[k], **row[k]}
    return out


def _row_spec(raw: dict, defaults: dict, groups: tuple, base: Path, where: str) -> RowSpec:
    allowed = ROW_KEYS + groups
    for k in raw:
        if k not in allowed:
            _fail(where, k, "unknown row key (not a declared group column either)",
                  ", ".join(allowed))
    r = _merge(defaults, raw)
    subject = r.get("subject")
    if not isinstance(subject, str) or not subject:
        _fail(where, "subject", "missing or empty", "a non-empty string")
    row_id = r.get("id") if raw.get("id") else subject
    if not isinstance(row_id, str) or not ROW_ID.match(row_id):
        _fail(where, "id", f"{row_id!r} cannot name a folder",
              "letters, digits, '.', '_', '-' (give `id` when the subject has other characters)")
    data = _as_list(r.get("data", []), where, "data")
    if not data:
        _fail(where, "data", "no measurement files", "one or more CSV files (relative to the "
              "manifest)")
    ov = r.get("set", {})
    if not isinstance(ov, dict):
        _fail(where, "set", f"{ov!r} is not a table", "{KEY = value} scene overrides")
    if r.get("lattice"):
        ov = {**ov, "lattice.preset": r["lattice"]}
    tasks = _tasks(r.get("do", "fit"), where)
    free = tuple(_as_list(r.get("free", []), where, "free"))
    if not free and ("fit" in tasks or "diagnose" in tasks):
        _fail(where, "free", "no free parameters for fit or diagnose",
              "names such as HY.E_inf_MPa, all.E1_MPa")
    labels = {}
    for g in groups:
        v = r.get(g, "")
        labels[g] = "" if v is None else str(v)
    return RowSpec(row_id=row_id, subject=subject, groups=labels,
                   scene=_scene_ref(r.get("scene"), base, where), overrides=dict(ov),
                   data=tuple(str((base / d).resolve()) for d in data), tasks=tasks, free=free,
                   fit=_fit_settings(r.get("fit") or {}, where),
                   diagnose=_diagnose_settings(r.get("diagnose") or {}, where), where=where)


def _toml_value(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _csv_cell(row: dict, key: str, cell: str):
    """Put one CSV cell in a row dict: `fit.max_iter` into row["fit"]["max_iter"]."""
    head, _, rest = key.partition(".")
    value = _toml_value(cell)
    if head in ("set", "fit", "diagnose") and rest:
        if head == "fit" and rest.startswith(("start.", "bounds.")):
            sub, _, name = rest.partition(".")
            row.setdefault("fit", {}).setdefault(sub, {})[name] = value
        else:
            row.setdefault(head, {})[rest] = value
    else:
        row[key] = value


def _csv_rows(text: str, path: Path) -> list[tuple[int, dict]]:
    """(line, row dict) of a CSV table; `#` lines and blank lines are skipped."""
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines())
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        _fail(path, "file", "no header line", "a header naming the row keys, then rows")
    header_line, header = lines[0][0], next(csv.reader([lines[0][1]]))
    header = [h.strip() for h in header]
    if "subject" not in header:
        _fail(f"{path}:{header_line}", "column 'subject'", "missing", "subject, data, ... ")
    out = []
    for line, text_line in lines[1:]:
        cells = next(csv.reader(io.StringIO(text_line)))
        if len(cells) != len(header):
            _fail(f"{path}:{line}", "row", f"{len(cells)} fields, the header has {len(header)}",
                  "one field per header column (quote fields with commas)")
        row: dict = {}
        for k, c in zip(header, cells):
            if c.strip():
                _csv_cell(row, k, c.strip())
        out.append((line, row))
    return out


def _rows_lines(text: str, rows: list) -> list:
    """The line of each TOML row (TOML keeps no line numbers): its `[[rows]]` header, or, in
    an inline array of rows, the line that names its subject; '?' when neither is found."""
    lines = text.splitlines()
    heads = [i + 1 for i, ln in enumerate(lines) if ln.strip().startswith("[[rows]]")]
    if len(heads) == len(rows):
        return heads
    out, start = [], 0
    for r in rows:
        pat = re.compile(r"subject\s*=\s*[\"']" + re.escape(str(r.get("subject", ""))) + "[\"']")
        hit = next((i for i in range(start, len(lines)) if pat.search(lines[i])), None)
        out.append("?" if hit is None else hit + 1)
        start = start if hit is None else hit + 1
    return out


def _read_text(path: Path) -> str:
    if not path.is_file():
        _fail(path, "file", "not found", "an existing manifest (.toml or .csv)")
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        _fail(path, "file", f"not UTF-8 ({exc.reason} at byte {exc.start})", "UTF-8 text")


def _header(path: Path, text: str) -> dict:
    if path.suffix == ".csv":
        head = "\n".join(ln.lstrip()[1:] for ln in text.splitlines()
                         if ln.lstrip().startswith("#") and "=" in ln)
    else:
        head = text
    try:
        return tomllib.loads(head)
    except tomllib.TOMLDecodeError as exc:
        _fail(path, "TOML", str(exc), "a TOML table (docs/cohort.md)")


def read_manifest(path) -> Manifest:
    """Read and check a cohort manifest (TOML, or CSV with `# key = value` header lines).

    Parameters
    ----------
    path : str or Path
        The manifest file; relative paths inside it are relative to its folder.

    Returns
    -------
    Manifest
        Its rows as RowSpec, defaults applied.
    """
    path = Path(path)
    text = _read_text(path)
    top = _header(path, text)
    for k in top:
        if k not in TOP_KEYS:
            _fail(path, k, "unknown key", ", ".join(TOP_KEYS))
    groups = tuple(_as_list(top.get("groups", []), path, "groups"))
    clash = [g for g in groups if g in ROW_KEYS]
    if clash:
        _fail(path, "groups", f"{clash[0]!r} is a row key", "names other than "
              + ", ".join(ROW_KEYS))
    defaults = top.get("defaults", {})
    if not isinstance(defaults, dict):
        _fail(path, "defaults", "not a table", "a [defaults] table of row keys")
    for k in defaults:
        if k not in ROW_KEYS + groups:
            hint = (" (a top-level key: write it above [defaults], TOML puts a key below a "
                    "table header in that table)" if k in TOP_KEYS else "")
            _fail(path, f"defaults.{k}", "unknown key" + hint, ", ".join(ROW_KEYS + groups))
    base = path.resolve().parent
    raw: list[tuple[str, dict]] = []
    if path.suffix == ".csv":
        raw = [(f"{path}:{ln}", r) for ln, r in _csv_rows(text, path)]
    else:
        rows_toml = top.get("rows", [])
        if not isinstance(rows_toml, list) or not all(isinstance(r, dict) for r in rows_toml):
            _fail(path, "rows", "not an array of tables", "[[rows]] tables or rows = [{...}]")
        for ln, r in zip(_rows_lines(text, rows_toml), rows_toml):
            raw.append((f"{path}:{ln}", r))
        if top.get("rows_csv"):
            table = base / top["rows_csv"]
            raw += [(f"{table}:{ln}", r) for ln, r in _csv_rows(_read_text(table), table)]
    if not raw:
        _fail(path, "rows", "no rows", "[[rows]] tables, or rows_csv = \"table.csv\"")
    rows, seen = [], {}
    for where, r in raw:
        spec = _row_spec(r, defaults, groups, base, where)
        if spec.row_id in seen:
            _fail(where, "id", f"{spec.row_id!r} repeats the row at {seen[spec.row_id]}",
                  "a unique id per row (give `id` when a subject has several rows)")
        seen[spec.row_id] = where
        rows.append(spec)
    return Manifest(name=str(top.get("name") or path.stem), path=path.resolve(),
                    group_columns=groups, rows=tuple(rows))

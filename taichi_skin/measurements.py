"""Measured deflection-time curves of air-jet creep tests: the types, reading and validating
a measurement file (and its sidecar), writing one.

The format is documented in docs/measurements.md. Every problem raises `MeasurementError`
with a one-line message `<file>:<line>: <what>: <problem>; allowed: <...>`. Nothing is
resampled, shifted or dropped silently: `curves.detect_onset` only reports a shift, the
caller decides whether to apply it; `spikes.screen_spikes`, which the reader calls, leaves
isolated laser spikes out and keeps their times and values on the measurement
(`Measurement.spikes`) for every report.
"""
from __future__ import annotations

import csv
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from .spikes import screen_spikes

# column name -> (stem, unit, factor to SI). Units are part of the name on purpose.
COLUMNS = {
    "time_s": ("time", "s", 1.0),
    "deflection_mm": ("deflection", "mm", 1e-3),
    "flux_nl_min": ("flux", "nl_min", 1.0),
    "pressure_Pa": ("pressure", "Pa", 1.0),
    "sigma_mm": ("sigma", "mm", 1e-3),
}
REQUIRED = ("time_s", "deflection_mm")
META_KEYS = ("subject", "site", "ramp_s", "dwell_s", "return_s", "flux_nl_min", "notes")
_TEXT_KEYS = ("subject", "site", "notes")
_PROTOCOL_KEYS = ("ramp_s", "dwell_s", "return_s")


class MeasurementError(ValueError):
    """A measurement file that cannot be used as it is (one-line message)."""


@dataclass
class Protocol:
    ramp_s: float
    dwell_s: float
    return_s: float
    flux_nl_min: float | None = None

    @property
    def total_s(self) -> float:
        return self.ramp_s + self.dwell_s + self.return_s


@dataclass
class Measurement:
    name: str
    path: str
    time_s: np.ndarray
    deflection_m: np.ndarray
    flux_nl_min: np.ndarray | None = None
    pressure_Pa: np.ndarray | None = None
    sigma_m: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    protocol: Protocol | None = None
    # isolated spikes found by screen_spikes: None (not screened yet) or a dict with their
    # time_s and deflection_m, the threshold_m used and whether they were dropped
    spikes: dict | None = None

    @property
    def load(self) -> tuple[str, np.ndarray] | None:
        """The recorded load history as (column name, values), or None."""
        if self.flux_nl_min is not None:
            return "flux_nl_min", self.flux_nl_min
        if self.pressure_Pa is not None:
            return "pressure_Pa", self.pressure_Pa
        return None


def _fail(path, line, what, problem, allowed):
    where = f"{path}:{line}" if line else f"{path}"
    raise MeasurementError(f"{where}: {what}: {problem}; allowed: {allowed}")


# --------------------------------------------------------------------------- metadata
def _check_meta_value(path, line, key, value):
    """Validate one metadata entry; returns it (floats for the numeric keys)."""
    if key not in META_KEYS:
        _fail(path, line, f"key '{key}'", "unknown metadata key", ", ".join(META_KEYS))
    if key in _TEXT_KEYS:
        if not isinstance(value, str):
            _fail(path, line, f"key '{key}'", f"must be a string, got {value!r}",
                  f'a quoted TOML string, e.g. {key} = "forearm"')
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        _fail(path, line, f"key '{key}'", f"must be a finite number, got {value!r}",
              f"a number, e.g. {key} = 9.1")
    if key == "flux_nl_min" and value < 0:
        _fail(path, line, f"key '{key}'", f"negative flux {value}", "flux_nl_min >= 0")
    if key == "ramp_s" and value <= 0:
        _fail(path, line, f"key '{key}'", f"ramp must be > 0 s, got {value}", "ramp_s > 0")
    if value < 0:
        _fail(path, line, f"key '{key}'", f"negative duration {value}", f"{key} >= 0")
    return float(value)


def _parse_header_meta(path, lineno, text):
    """One `# key = value` line (TOML value) -> (key, value); None for a free comment."""
    body = text.lstrip("#").strip()
    if "=" not in body:
        return None  # free-text comment, carries no data
    key = body.split("=", 1)[0].strip()
    try:
        parsed = tomllib.loads(body)
    except tomllib.TOMLDecodeError as exc:
        _fail(path, lineno, f"key '{key}'", f"not a TOML value ({exc})",
              'key = value with TOML values, strings quoted, e.g. subject = "S01"')
    if len(parsed) != 1 or isinstance(next(iter(parsed.values())), dict):
        _fail(path, lineno, f"key '{key}'", "expected one plain key = value",
              ", ".join(META_KEYS))
    key, value = next(iter(parsed.items()))
    return key, _check_meta_value(path, lineno, key, value)


def sidecar_path(path: Path) -> Path | None:
    """`data.toml` or `data.csv.toml` next to `data.csv` (both at once is ambiguous).

    Parameters
    ----------
    path : Path
        The measurement CSV.

    Returns
    -------
    Path or None
        The sidecar, or None when there is none.
    """
    found = [p for p in (path.with_suffix(".toml"), Path(str(path) + ".toml")) if p.is_file()]
    if len(found) > 1:
        _fail(path, None, "sidecar", f"both {found[0].name} and {found[1].name} exist",
              "one sidecar <name>.toml or <name>.csv.toml")
    return found[0] if found else None


def _read_text(path: Path) -> str:
    """The file as text (a BOM is dropped); a binary file or a byte that is not UTF-8 is named
    with its line instead of a UnicodeDecodeError traceback."""
    data = path.read_bytes()
    if b"\x00" in data:
        line = data[:data.index(b"\x00")].count(b"\n") + 1
        _fail(path, line, "file", "a binary file, not text", "a UTF-8 text file (CSV or TOML)")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        _fail(path, line, "file", f"byte 0x{data[e.start]:02x} is not UTF-8",
              "a UTF-8 text file (save it as UTF-8)")


def _read_sidecar(side: Path) -> dict[str, tuple[int | None, object]]:
    text = _read_text(side)
    try:
        parsed = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        _fail(side, None, "toml", str(exc), "key = value lines with TOML values")
    lines = text.splitlines()
    out = {}
    for key, value in parsed.items():
        # line of the key, for the message only
        line = next((i + 1 for i, s in enumerate(lines) if s.strip().startswith(key)), None)
        if isinstance(value, dict):
            _fail(side, line, f"key '{key}'", "tables are not metadata", ", ".join(META_KEYS))
        out[key] = (line, _check_meta_value(side, line, key, value))
    return out


def _merge_meta(path, header, side, side_file):
    """Header metadata and sidecar may both be given; a key set twice must agree."""
    meta = {k: v for k, (_, v) in header.items()}
    for key, (line, value) in side.items():
        if key in meta and meta[key] != value:
            _fail(side_file, line, f"key '{key}'",
                  f"{value!r} contradicts {meta[key]!r} in the header of {Path(path).name} "
                  f"(line {header[key][0]})", "the same value in both, or the key in one place")
        meta[key] = value
    return meta


def _protocol_from_meta(path, meta, lines) -> Protocol | None:
    given = [k for k in _PROTOCOL_KEYS if k in meta]
    if not given:
        return None
    if len(given) != len(_PROTOCOL_KEYS):
        missing = [k for k in _PROTOCOL_KEYS if k not in meta]
        _fail(path, lines.get(given[0]), f"key '{missing[0]}'",
              f"protocol incomplete: {', '.join(given)} given without {', '.join(missing)}",
              "ramp_s, dwell_s and return_s together, or none of them")
    return Protocol(meta["ramp_s"], meta["dwell_s"], meta["return_s"], meta.get("flux_nl_min"))


# --------------------------------------------------------------------------- data columns
def _check_header(path, lineno, names):
    allowed = ", ".join(COLUMNS)
    if all(_is_number(n) for n in names):
        _fail(path, lineno, f"column '{names[0]}'", "numbers where the header is expected",
              f"a header line first, columns {allowed}")
    if len(names) == 1 and any(sep in names[0] for sep in ";\t"):
        _fail(path, lineno, f"column '{names[0]}'", "fields are not comma-separated",
              f"comma-separated columns {allowed}")
    stems = {stem: col for col, (stem, _, _) in COLUMNS.items()}
    seen = set()
    for name in names:
        if name in seen:
            _fail(path, lineno, f"column '{name}'", "duplicate column", allowed)
        seen.add(name)
        if name in COLUMNS:
            continue
        low = name.lower()
        cased = {c.lower(): c for c in COLUMNS}
        if low in cased:
            _fail(path, lineno, f"column '{name}'",
                  f"wrong case: column names are case-sensitive, use {cased[low]}", allowed)
        if low in stems:
            _fail(path, lineno, f"column '{name}'",
                  f"no unit: units must be in the header, e.g. {stems[low]}", allowed)
        stem = low.split("_", 1)[0]
        if stem in stems:
            _fail(path, lineno, f"column '{name}'", f"unit not accepted, use {stems[stem]}",
                  allowed)
        _fail(path, lineno, f"column '{name}'", "unknown column", allowed)
    for col in REQUIRED:
        if col not in seen:
            _fail(path, lineno, f"column '{col}'", "missing required column",
                  f"required {', '.join(REQUIRED)}; optional flux_nl_min or pressure_Pa, sigma_mm")
    if "flux_nl_min" in seen and "pressure_Pa" in seen:
        _fail(path, lineno, "column 'pressure_Pa'", "both flux_nl_min and pressure_Pa given",
              "at most one load column, flux_nl_min or pressure_Pa")


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _parse_rows(path, names, rows):
    """rows: list of (lineno, fields) -> dict column -> float array, checked value by value."""
    data = {n: np.empty(len(rows)) for n in names}
    for i, (lineno, fields) in enumerate(rows):
        if len(fields) != len(names):
            _fail(path, lineno, "row", f"{len(fields)} fields, header has {len(names)}",
                  f"one value per column: {', '.join(names)}")
        for name, raw in zip(names, fields):
            try:
                value = float(raw)
            except ValueError:
                _fail(path, lineno, f"column '{name}'",
                      f"non-numeric value '{raw}'" if raw else "empty value", "a decimal number")
            if not math.isfinite(value):
                _fail(path, lineno, f"column '{name}'", f"value '{raw}' is not finite",
                      "finite numbers (no NaN/inf); leave the row out when it was not measured")
            data[name][i] = value
    return data


def _check_values(path, data, rows):
    lines = [ln for ln, _ in rows]
    t = data["time_s"]
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        i = bad[0] + 1
        what = "duplicate time" if t[i] == t[i - 1] else "time goes backwards"
        _fail(path, lines[i], "column 'time_s'", f"{what}: {t[i]} after {t[i - 1]}",
              "strictly increasing time")
    checks = (("flux_nl_min", lambda v: v < 0, "negative flux", "flux_nl_min >= 0"),
              ("sigma_mm", lambda v: v <= 0, "sigma must be > 0", "sigma_mm > 0"))
    for col, is_bad, problem, allowed in checks:
        if col in data:
            idx = np.nonzero(is_bad(data[col]))[0]
            if idx.size:
                _fail(path, lines[idx[0]], f"column '{col}'",
                      f"{problem}: {data[col][idx[0]]}", allowed)


PLAUSIBLE_MAX_MM = 20.0     # an air jet on skin deflects it by tenths of a mm, a few at most


def _warn_implausible(path, d_mm):
    """Warn (do not refuse) on values no air-jet test gives: a file in um labelled mm, or a
    deflection of the wrong sign (positive is into the skin)."""
    peak = float(np.max(np.abs(d_mm)))
    if peak > PLAUSIBLE_MAX_MM:
        warnings.warn(f"{path}: column 'deflection_mm': values up to {peak:g} mm, more than "
                      f"{PLAUSIBLE_MAX_MM:g} mm (um labelled mm?); they are kept", stacklevel=3)
    low, high = float(np.min(d_mm)), float(np.max(d_mm))
    if low < 0 and -low > 3 * max(high, 0.0):
        warnings.warn(f"{path}: column 'deflection_mm': mostly negative (down to {low:g} mm); "
                      "deflection is positive into the skin (sign flipped?); they are kept",
                      stacklevel=3)


def _check_protocol(path, protocol, t, line):
    """Protocol longer than the record is an error; a longer record only warns."""
    dt = float(np.median(np.diff(t)))
    tol = dt + 0.01 * protocol.total_s
    if protocol.total_s > t[-1] + tol:
        _fail(path, line, "key 'return_s'",
              f"protocol ramp+dwell+return = {protocol.total_s:g} s ends after the record "
              f"(last time {t[-1]:g} s, tolerance {tol:.3g} s)",
              "a protocol that fits inside the record")
    if t[-1] > protocol.total_s + tol:
        warnings.warn(f"{path}: record goes on to {t[-1]:g} s, after the end of the protocol "
                      f"({protocol.total_s:g} s); the extra samples are kept", stacklevel=3)


# --------------------------------------------------------------------------- reading
def _split_lines(path, text):
    """Header-comment metadata, header (lineno, names), data rows [(lineno, fields)]."""
    meta, header, rows = {}, None, []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            if header is not None:
                _fail(path, lineno, "comment", "metadata after the header",
                      "# key = value lines before the header only")
            item = _parse_header_meta(path, lineno, line)
            if item:
                if item[0] in meta:
                    _fail(path, lineno, f"key '{item[0]}'", "metadata key given twice",
                          "each key once")
                meta[item[0]] = (lineno, item[1])
            continue
        fields = [f.strip() for f in next(csv.reader([line]))]
        if header is None:
            header = (lineno, fields)
        else:
            rows.append((lineno, fields))
    return meta, header, rows


def read_measurement(path, drop_spikes=True) -> Measurement:
    """Read and validate one measurement CSV (plus its optional sidecar .toml), then screen
    it for isolated spikes (screen_spikes: dropped, or only listed with drop_spikes=False).

    Parameters
    ----------
    path : str or Path
        The CSV file.
    drop_spikes : bool
        Leave isolated spikes out.

    Returns
    -------
    Measurement
    """
    path = Path(path)
    if not path.is_file():
        _fail(path, None, "file", "not found", "an existing CSV file")
    text = _read_text(path)
    header_meta, header, rows = _split_lines(path, text)
    if header is None:
        _fail(path, None, "file", "empty: no header and no data rows",
              "a header line time_s,deflection_mm[,...] and data rows")
    hline, names = header
    _check_header(path, hline, names)
    if len(rows) < 2:
        _fail(path, hline, "file", "no data rows after the header" if not rows else
              "only 1 data row after the header", "at least 2 data rows")
    data = _parse_rows(path, names, rows)
    _check_values(path, data, rows)
    _warn_implausible(path, data["deflection_mm"])

    side = sidecar_path(path)
    side_meta = _read_sidecar(side) if side else {}
    meta = _merge_meta(path, header_meta, side_meta, side)
    meta_lines = {k: ln for k, (ln, _) in header_meta.items()}
    protocol = _protocol_from_meta(path, meta, meta_lines)
    if protocol:
        _check_protocol(path, protocol, data["time_s"], meta_lines.get("return_s"))

    def si(col):
        return data[col] * COLUMNS[col][2] if col in data else None

    m = Measurement(name=path.stem, path=str(path), time_s=data["time_s"],
                    deflection_m=si("deflection_mm"), flux_nl_min=si("flux_nl_min"),
                    pressure_Pa=si("pressure_Pa"), sigma_m=si("sigma_mm"),
                    meta=meta, protocol=protocol)
    return screen_spikes(m, drop=drop_spikes)


def read_measurements(paths, drop_spikes=True) -> list[Measurement]:
    """Read several files; a directory stands for the *.csv files in it (sorted).

    Parameters
    ----------
    paths : str, Path or sequence of them
        Files or folders.
    drop_spikes : bool
        Leave isolated spikes out.

    Returns
    -------
    list of Measurement
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    files = []
    for p in map(Path, paths):
        found = sorted(p.glob("*.csv")) if p.is_dir() else [p]
        if not found:
            _fail(p, None, "folder", "no *.csv files in it", "a folder holding measurement "
                  "CSV files, or the files themselves")
        files.extend(found)
    return [read_measurement(p, drop_spikes) for p in files]


# --------------------------------------------------------------------------- writing
def _toml_value(value) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    return repr(float(value))


def write_measurement(path, time_s, deflection_m, meta=None, flux_nl_min=None,
                      pressure_Pa=None, sigma_m=None) -> Path:
    """Write the measurement format (SI arrays in, mm in the file); read back to validate.

    Parameters
    ----------
    path : str or Path
        The CSV file (its folder is created).
    time_s, deflection_m : array_like
        The samples (s, m).
    meta : dict, optional
        Header keys (subject, site, ramp_s, ...).
    flux_nl_min, pressure_Pa, sigma_m : array_like, optional
        Further columns (NL/min, Pa, m).

    Returns
    -------
    Path
        The file written; an invalid one is removed and its MeasurementError raised.
    """
    path = Path(path)
    cols = {"time_s": np.asarray(time_s, float),
            "deflection_mm": np.asarray(deflection_m, float) * 1e3}
    for name, arr, scale in (("flux_nl_min", flux_nl_min, 1.0),
                             ("pressure_Pa", pressure_Pa, 1.0), ("sigma_mm", sigma_m, 1e3)):
        if arr is not None:
            cols[name] = np.asarray(arr, float) * scale
    n = len(cols["time_s"])
    for name, arr in cols.items():
        if arr.shape != (n,):
            raise MeasurementError(f"{path}: column '{name}': shape {arr.shape}, time_s has "
                                   f"{n} values; allowed: 1-D arrays of equal length")
    lines = []
    for key, value in (meta or {}).items():
        _check_meta_value(path, None, key, value)
        lines.append(f"# {key} = {_toml_value(value)}")
    lines.append(",".join(cols))
    table = np.column_stack(list(cols.values()))
    lines.extend(",".join(f"{v:.12g}" for v in row) for row in table)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    try:
        read_measurement(path, drop_spikes=False)  # the file must satisfy the reader
    except MeasurementError:
        path.unlink()  # leave no invalid file behind
        raise
    return path

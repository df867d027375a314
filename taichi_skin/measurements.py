"""Measured deflection-time curves of air-jet creep tests: read, validate, write, synthesise.

The format is documented in docs/measurements.md. Every problem raises `MeasurementError`
with a one-line message `<file>:<line>: <what>: <problem>; allowed: <...>`. Nothing is
resampled, shifted or dropped silently: `detect_onset` only reports a shift, the caller
decides whether to apply it; `screen_spikes` leaves isolated laser spikes out and keeps
their times and values on the measurement (`Measurement.spikes`) for every report.
"""
from __future__ import annotations

import csv
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import curve_fit

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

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
    """`data.toml` or `data.csv.toml` next to `data.csv` (both at once is ambiguous)."""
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
    it for isolated spikes (screen_spikes: dropped, or only listed with drop_spikes=False)."""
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
    """Read several files; a directory stands for the *.csv files in it (sorted)."""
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
    """Write the measurement format (SI arrays in, mm in the file); read back to validate."""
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


# --------------------------------------------------------------------------- onset
def noise_from_second_differences(u) -> float:
    """Robust white-noise level of a smooth signal plus noise.

    Second differences u[i+1] - 2u[i] + u[i-1] cancel a smooth signal up to its curvature
    times dt^2 and turn white noise of std s into values of std s*sqrt(6); the MAD (x1.4826)
    ignores the few samples at jumps such as the load release.
    """
    u = np.asarray(u, float)
    if u.size < 3:
        return 0.0
    d2 = u[2:] - 2.0 * u[1:-1] + u[:-2]
    mad = np.median(np.abs(d2 - np.median(d2)))
    return float(1.4826 * mad / math.sqrt(6.0))


# --------------------------------------------------------------------------- spikes
SPIKE_SIGMAS = 12.0       # a spike stands out of its neighbourhood by this many noise sigmas
SPIKE_RUN = 3             # at most this many consecutive samples (longer: a feature)
SPIKE_SHARE = 0.05        # more than this share of the samples: heavy-tailed noise, kept


def _running_median(u, half):
    pad = np.concatenate([np.full(half, u[0]), u, np.full(half, u[-1])])
    return np.median(np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1), axis=1)


def _stick_out(t, u, k):
    """For every run of k consecutive samples: by how much all of them stand out, on one
    side, of the straight lines through the two samples on either side of the run (the
    smaller of the two, signed by the side; 0 where the sides disagree or the run touches
    an end)."""
    n = u.size
    out = np.zeros(n)
    if n < k + 4:
        return out
    i = np.arange(2, n - k - 1)                       # run i .. i+k-1
    worst = np.full(i.size, np.inf)
    sign = np.zeros(i.size)
    for j in range(k):
        c = i + j
        left = u[i - 1] + (u[i - 1] - u[i - 2]) * (t[c] - t[i - 1]) / (t[i - 1] - t[i - 2])
        right = u[i + k] + (u[i + k] - u[i + k + 1]) * (t[i + k] - t[c]) / (t[i + k + 1] - t[i + k])
        el, er = u[c] - left, u[c] - right
        same = np.sign(el) * np.sign(er) > 0
        s = np.where(same, np.sign(el), 0.0)
        sign = s if j == 0 else np.where(sign == s, sign, 0.0)
        worst = np.minimum(worst, np.where(same, np.minimum(abs(el), abs(er)), 0.0))
    out[i] = np.where(sign != 0, sign * worst, 0.0)
    return out


def _off_chord(t, u, k, side):
    """For every run of k samples (i .. i+k-1): its least excursion, on `side`, off the chord
    through its two neighbours u[i-1] and u[i+k]. A smooth bend lies on one side of the
    lines extrapolated from either side of the run (its tangents) and on the other side of
    the chord; a spike lies on the same side of both, even on a steep slope in the slope's
    direction, where the running median cannot tell it from a monotone piece."""
    n = u.size
    out = np.full(n, -np.inf)
    i = np.arange(1, n - k)
    if i.size == 0:
        return out
    lo = np.full(i.size, np.inf)
    for j in range(k):
        c = i + j
        chord = u[i - 1] + (u[i + k] - u[i - 1]) * (t[c] - t[i - 1]) / (t[i + k] - t[i - 1])
        lo = np.minimum(lo, side[i] * (u[c] - chord))
    out[i] = lo
    return out


def find_spikes(u, t=None, sigmas=SPIKE_SIGMAS, run=SPIKE_RUN) -> tuple[np.ndarray, float]:
    """Isolated spikes of a laser record (speckle, a hair, a lost return): runs of at most
    `run` samples that all stand out, on one side, by more than `sigmas` noise sigmas of the
    straight lines through the two samples on either side of the run (so a slope, a kink,
    the peak at the release and the release jump are not: one of the lines follows them),
    and by half as much of the running median of 2 run + 1 samples (which passes monotone
    pieces unchanged: a sharp but monotone transient, such as a valve-lagged release, is
    not a spike) or of the chord through the run's neighbours (_off_chord: a spike on a
    steep slope, in the slope's direction, is monotone but off the chord). The strongest
    run is taken out and the rest looked at again (a spike next to a spike); runs within 10
    samples of each other that swing up and down two or more times are a feature (a
    ringing), kept. Returns the mask and the threshold (m). The sigma is the white-noise
    level from second differences, at least the record's quantisation step and 1e-6 of its
    peak."""
    u = np.asarray(u, float)
    n = u.size
    t = np.arange(n, dtype=float) if t is None else np.asarray(t, float)
    mask = np.zeros(n, dtype=bool)
    if n < 2 * run + 5:
        return mask, float("inf")
    steps = np.abs(np.diff(u))
    quantum = float(steps[steps > 0].min()) if np.any(steps > 0) else 0.0
    sig = noise_from_second_differences(u)
    thr = sigmas * max(sig, quantum, 1e-6 * float(np.max(np.abs(u))), 1e-15)
    d = u - _running_median(u, run)
    keep = np.arange(n)
    runs = []                                         # (samples, side) of each marked run
    for _ in range(int(SPIKE_SHARE * n) + 1):
        tk, uk, dk = t[keep], u[keep], d[keep]
        best, where = thr, None
        for k in range(1, run + 1):
            so = _stick_out(tk, uk, k)
            side = np.sign(so)
            off = np.full(so.size, np.inf)           # the run's least excursion off the median
            for j in range(k):
                off[:so.size - j] = np.minimum(off[:so.size - j], side[:so.size - j] * dk[j:])
            off = np.maximum(off, _off_chord(tk, uk, k, side))
            so = np.where(off > 0.5 * thr, np.abs(so), 0.0)
            j = int(np.argmax(so))
            if so[j] > best * (1 + 1e-9 * (k - 1)):     # a shorter run wins a tie
                best, where = so[j], (j, k, side[j])
        if where is None:
            break
        j, k, s = where
        runs.append((keep[j:j + k], s))
        keep = np.delete(keep, np.arange(j, j + k))
    for cluster in _clusters(runs, 10):
        if _alternations(cluster) < 2:                 # isolated spikes, even close ones
            for samples, _ in cluster:
                mask[samples] = True
    return mask, thr


def _clusters(runs, gap):
    """Marked runs grouped where one starts within `gap` samples of the last's end."""
    out = []
    for r in sorted(runs, key=lambda r: r[0][0]):
        if out and r[0][0] - out[-1][-1][0][-1] <= gap:
            out[-1].append(r)
        else:
            out.append([r])
    return out


def _alternations(cluster) -> int:
    """Sign changes between consecutive runs of a cluster: a ringing (a feature, kept)
    swings up and down, two or more times within a few samples; spikes, even two next to
    each other, do not."""
    return sum(a[1] != b[1] for a, b in zip(cluster, cluster[1:]))


def _take(m: Measurement, keep) -> dict:
    cut = {}
    for name in ("time_s", "deflection_m", "flux_nl_min", "pressure_Pa", "sigma_m"):
        arr = getattr(m, name)
        cut[name] = None if arr is None else np.asarray(arr)[keep]
    return cut


def screen_spikes(m: Measurement, drop=True, sigmas=SPIKE_SIGMAS) -> Measurement:
    """The measurement with its isolated spikes (find_spikes) left out (drop=False: kept
    and only listed), the spikes' times and values in `spikes`. A record already screened
    is returned as it is; one where more than 5 % of the samples stand out keeps them all
    (heavy-tailed noise, not spikes), said in `spikes["note"]`."""
    if m.spikes is not None:
        return m
    mask, thr = find_spikes(m.deflection_m, m.time_s, sigmas)
    info = {"time_s": m.time_s[mask].copy(), "deflection_m": m.deflection_m[mask].copy(),
            "threshold_m": thr, "sigmas": sigmas, "dropped": False, "note": ""}
    if mask.sum() > SPIKE_SHARE * mask.size:
        info["note"] = (f"{int(mask.sum())} samples stand out by > {sigmas:g} sigma: "
                        "heavy-tailed noise rather than spikes; kept")
    elif drop and mask.any():
        info["dropped"] = True
        return Measurement(m.name, m.path, meta=m.meta, protocol=m.protocol, spikes=info,
                           **_take(m, ~mask))
    out = Measurement(m.name, m.path, m.time_s, m.deflection_m, m.flux_nl_min, m.pressure_Pa,
                      m.sigma_m, m.meta, m.protocol, info)
    return out


def spikes_words(m: Measurement) -> str:
    """One sentence on the spikes of a screened measurement ('' if none)."""
    sp = m.spikes
    if not sp or not len(sp["time_s"]):
        return sp["note"] if sp else ""
    n = len(sp["time_s"])
    at = ", ".join(f"{t:.3g}" for t in sp["time_s"][:6]) + (", ..." if n > 6 else "")
    how = "left out" if sp["dropped"] else "kept (--keep-spikes)"
    what = f"{n} isolated spike{'s' if n > 1 else ''}"
    if sp["note"]:
        return f"{m.name}: {sp['note']}"
    return (f"{m.name}: {what} (> {sp['sigmas']:g} noise sigmas, "
            f"{sp['threshold_m'] * 1e6:.2g} um, off their neighbours) {how}, at t = {at} s")


def _hinge(t, b, c, t0, k):
    return b + c * np.maximum(t - t0, 0.0) ** k


def _onset_fit(t, y, frac):
    """Fit y = b + c*max(t - t0, 0)^k to the baseline and the rise up to `frac` of the peak.

    Returns (t0, k, band, t_band) or raises RuntimeError when there is no clear rise.
    """
    noise = noise_from_second_differences(y)
    head = y[: max(5, len(y) // 50)]
    b0 = float(np.median(head))
    span = float(np.max(y) - b0)
    if span <= 10 * noise or span <= 0:
        raise RuntimeError("no rise above the noise")
    band = max(4.0 * noise, 1e-4 * span)
    above = y - b0 > band
    # first sample that leaves the band and stays out for 5 samples (not a noise spike)
    run = np.convolve(above.astype(int), np.ones(5, int), mode="valid") == 5
    i_band = int(np.argmax(run)) if run.any() else int(np.argmax(above))
    i_stop = i_band + int(np.argmax(y[i_band:] - b0 >= frac * span)) + 1
    ts, ys = t[:i_stop], y[:i_stop]
    p0 = (b0, (ys[-1] - b0) / max(ts[-1] - t[i_band], 1e-9) ** 1.5, t[i_band], 1.5)
    lo = (-np.inf, 0.0, t[0] - (t[-1] - t[0]), 0.8)
    hi = (np.inf, np.inf, ts[-1], 4.0)
    popt, _ = curve_fit(_hinge, ts, ys, p0=p0, bounds=(lo, hi), maxfev=5000)
    return float(popt[2]), float(popt[3]), band, float(t[i_band])


def detect_onset(m: Measurement) -> tuple[float, str]:
    """Start of the load ramp, in the record's time; returns (shift_s, sentence). Not applied.

    From the load column when there is one (it leaves zero at the ramp start), else from the
    deflection leaving its initial noise band. In both cases a hinge b + c*(t - t0)^k is
    fitted to the baseline and the early rise, so the onset is not biased late by the band.
    """
    load = m.load
    if load is not None:
        source, y, frac = f"the {load[0]} column", load[1], 0.5
    else:
        source, y, frac = "the deflection", m.deflection_m, 0.2
    try:
        t0, k, band, t_band = _onset_fit(m.time_s, np.asarray(y, float), frac)
    except (RuntimeError, ValueError) as exc:
        return 0.0, f"{m.name}: no ramp onset found from {source} ({exc}); no shift suggested."
    unit = {"flux_nl_min": "NL/min", "pressure_Pa": "Pa"}.get(load[0] if load else "", "um")
    scale = 1e6 if load is None else 1.0
    sentence = (f"{m.name}: ramp onset at t = {t0:.3f} s from {source} (leaves its initial "
                f"noise band (+{band * scale:.3g} {unit}) at {t_band:.3f} s; a fit "
                f"b + c (t - t0)^{k:.2f} to the rise up to {frac:.0%} of the peak gives t0); "
                f"subtract {t0:.3f} s from time_s to align the record with the protocol "
                f"(not applied).")
    return t0, sentence


# --------------------------------------------------------------------------- synthesis
def check_noise_corr(corr, what="noise correlation"):
    """The lag-1 correlation of AR(1) noise must lie in [0, 1) (0: white)."""
    if not 0.0 <= corr < 1.0:
        raise ValueError(f"{what} {corr:g}; allowed 0 <= corr < 1 (the lag-1 correlation "
                         "of AR(1) noise; 0: white)")


def synth_noise(deflection_m, time_s, noise_um, drift_um_per_s=0.0, seed=0,
                corr=0.0) -> np.ndarray:
    """Add Gaussian laser noise (std noise_um) and a linear drift from the first time. corr:
    the lag-1 correlation of AR(1) noise, e_i = corr e_i-1 + w_i (a sensor that filters
    internally), stationary from the first sample; 0: white."""
    u = np.asarray(deflection_m, float)
    t = np.asarray(time_s, float)
    check_noise_corr(corr)
    rng = np.random.default_rng(seed)
    e = rng.standard_normal(u.shape)
    if corr > 0.0:
        from scipy.signal import lfilter
        b0 = math.sqrt(1.0 - corr ** 2)              # the first sample keeps std 1
        e = lfilter([b0], [1.0, -corr], e, zi=[(1.0 - b0) * e[0]])[0]
    return u + 1e-6 * (noise_um * e + drift_um_per_s * (t - t[0]))


def smooth_segments(phase) -> list[tuple[int, int]]:
    """Index ranges [i0, i1] (inclusive) of the model steps over which the curve is smooth:
    one per phase. The end of the ramp is a kink (the load rate stops), a knot shared by the
    ramp and the dwell; the release is a jump, so the interval before the first return step
    belongs to no segment (linear there), as does anything before the ramp."""
    cuts, start = [], 0
    for i in range(1, len(phase)):
        if phase[i] != phase[i - 1]:
            cuts.append((start, i - 1))
            start = i - 1 if (phase[i - 1], phase[i]) == ("ramp", "dwell") else i
    cuts.append((start, len(phase) - 1))
    return [(a, b) for a, b in cuts if b > a and phase[b] in ("ramp", "dwell", "return")]


def resample_model(model_t, model_u, data_t, phase=None) -> np.ndarray:
    """Model curve at the measured times (it must cover them). Given the phase of each model
    step, a monotone cubic (PCHIP) through the steps of each smooth segment, so that long
    adaptive steps are not read with the dt^2 u''/8 error of a straight line (at tau = 0.15 s
    and dt = 0.05 s ~1 % of the relaxing part, above laser noise); unlike a spline it does
    not overshoot beside a fast transient. Without phases, and between segments: linear."""
    mt, mu, dt = (np.asarray(a, float) for a in (model_t, model_u, data_t))
    if mt.shape != mu.shape or mt.ndim != 1 or mt.size < 2:
        raise ValueError(f"model curve: time {mt.shape} and values {mu.shape} must be 1-D, "
                         "equal length, >= 2 points")
    if np.any(np.diff(mt) <= 0):
        raise ValueError("model curve: time must be strictly increasing")
    eps = 1e-9 * max(mt[-1] - mt[0], 1.0)
    if dt.min() < mt[0] - eps or dt.max() > mt[-1] + eps:
        raise ValueError(f"model curve covers {mt[0]:g}..{mt[-1]:g} s but the data span "
                         f"{dt.min():g}..{dt.max():g} s; run the model over the whole record "
                         "(no extrapolation)")
    out = np.interp(dt, mt, mu)
    if phase is None:
        return out
    if len(phase) != mt.size:
        raise ValueError(f"model curve: {len(phase)} phases for {mt.size} times")
    from scipy.interpolate import PchipInterpolator
    for i0, i1 in smooth_segments(phase):
        sel = (dt >= mt[i0]) & (dt <= mt[i1])
        if i1 - i0 >= 2 and sel.any():
            out[sel] = PchipInterpolator(mt[i0:i1 + 1], mu[i0:i1 + 1])(dt[sel])
    return out

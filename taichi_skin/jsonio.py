"""Strict JSON for every file the project writes (summary.json, metrics.json, fit.json, ...)."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np


def clean(obj: Any) -> Any:
    """obj with numpy scalars and arrays as Python numbers and lists, NaN and inf as None,
    dataclass instances as dicts of their fields, keys and Paths as str (anything else too):
    what `json.dumps` writes as strict JSON (RFC 8259 has no NaN).

    Parameters
    ----------
    obj : Any
        The value to convert (nested containers are converted throughout).

    Returns
    -------
    Any
        dicts, lists, str, int, float, bool and None only.
    """
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return clean(obj.tolist())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return clean({f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, (int, str)) or obj is None:
        return obj
    return str(obj)


def dumps(obj: Any, indent: int | None = 2) -> str:
    """The strict JSON text of clean(obj).

    Parameters
    ----------
    obj : Any
        The value to write (see clean).
    indent : int or None
        Indentation of json.dumps; None: one line.

    Returns
    -------
    str
        The JSON text.
    """
    return json.dumps(clean(obj), indent=indent)


def write(path: str | Path, obj: Any, indent: int | None = 2) -> Path:
    """Write clean(obj) to path as UTF-8 JSON with a final newline; returns the path.

    Parameters
    ----------
    path : str or Path
        The file to write (replaced).
    obj : Any
        The value to write (see clean).
    indent : int or None
        Indentation of json.dumps; None: one line.

    Returns
    -------
    Path
        `path`.
    """
    path = Path(path)
    path.write_text(dumps(obj, indent) + "\n", encoding="utf-8")
    return path

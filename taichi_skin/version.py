"""The one version source: pyproject.toml's `version` (a checkout), else the installed metadata."""
from __future__ import annotations

import re
from importlib import metadata
from pathlib import Path


def _version() -> str:
    """pyproject.toml beside the package wins: an editable install's metadata can be stale."""
    path = Path(__file__).resolve().parents[1] / "pyproject.toml"
    if path.is_file():
        m = re.search(r'^version\s*=\s*"([^"]+)"', path.read_text(encoding="utf-8"), re.M)
        if m:
            return m.group(1)
    try:
        return metadata.version("taichi-skin")
    except metadata.PackageNotFoundError:
        return "unknown"


__version__ = _version()

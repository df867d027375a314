"""The one version source: pyproject.toml's `version` (a checkout), else the installed metadata."""
from __future__ import annotations

import re
from importlib import metadata
from pathlib import Path


def _version() -> str:
    """pyproject.toml beside the package wins: an editable install's metadata can be stale."""
    path = Path(__file__).resolve().parents[1] / "pyproject.toml"
    text = path.read_text(encoding="utf-8") if path.is_file() else ""
    m = re.search(r'^version\s*=\s*"([^"]+)"', text, re.M)
    if m and re.search(r'^name\s*=\s*"taichi-skin"', text, re.M):     # our own pyproject
        return m.group(1)
    try:
        return metadata.version("taichi-skin")
    except metadata.PackageNotFoundError:
        return "unknown"


__version__ = _version()

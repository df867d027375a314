"""What an installed package needs: Python 3.10 (tomllib with the tomli fallback), the shipped
scenes as package data, one version."""
from __future__ import annotations

import ast
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib


def _tomllib_imports(tree):
    """(line, guarded) of every `import tomllib`: guarded when a try falls back to tomli."""
    guarded = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try):
            names = {a.name for h in node.handlers for n in ast.walk(h)
                     if isinstance(n, ast.Import) for a in n.names}
            if "tomli" in names:
                guarded |= {id(n) for b in node.body for n in ast.walk(b)}
    return [(n.lineno, id(n) in guarded) for n in ast.walk(tree) if isinstance(n, ast.Import)
            and any(a.name == "tomllib" for a in n.names)]


def test_tomllib_has_the_tomli_fallback_everywhere():
    """requires-python >= 3.10: tomllib is 3.11+, so every import of it falls back to tomli."""
    bare = [f"{p.relative_to(ROOT)}:{line}" for p in [*ROOT.glob("taichi_skin/**/*.py"),
                                                      *ROOT.glob("tests/*.py")]
            for line, ok in _tomllib_imports(ast.parse(p.read_text())) if not ok]
    assert not bare, bare
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["requires-python"] == ">=3.10"
    assert "tomli>=2.0; python_version < '3.11'" in meta["dependencies"]


def test_every_shipped_scene_is_package_data():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert cfg["package-dir"]["taichi_skin.scenes"] == "scenes"
    assert "taichi_skin.scenes" in cfg["packages"]
    globs = cfg["package-data"]["taichi_skin.scenes"]
    shipped = {p for g in globs for p in (ROOT / "scenes").glob(g)}
    assert shipped == set((ROOT / "scenes").rglob("*.toml"))
    # every package of the checkout is listed (the list is explicit)
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in
             ROOT.glob("taichi_skin/**/__init__.py")}
    assert found <= set(cfg["packages"])


@pytest.mark.slow
def test_installed_wheel_runs_a_shipped_scene_by_name(tmp_path):
    """pip wheel, install into a folder outside the checkout, load young_in_vivo by name."""
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "-q", "-w",
                    str(tmp_path / "w")], check=True, timeout=300)
    wheel = next((tmp_path / "w").glob("*.whl"))
    assert "taichi_skin/scenes/presets/young.toml" in zipfile.ZipFile(wheel).namelist()
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target",
                    str(tmp_path / "site"), str(wheel)], check=True, timeout=300)
    code = ("import taichi_skin; from taichi_skin.scene import load_scene; "
            "s = load_scene('young_in_vivo'); print(taichi_skin.__file__, s.source)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, env={"PYTHONPATH": str(tmp_path / "site"), "PATH": ""},
                         check=True, timeout=120).stdout.split()
    assert out[0].startswith(str(tmp_path / "site"))
    assert out[1] == str((tmp_path / "site" / "taichi_skin" / "scenes" / "young_in_vivo.toml"))

"""The package's import graph: no import circles, and no module importing another module's
private names (a leading underscore), so that any module can be refactored behind its public
names. Read from the source (ast), nothing imported."""
from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "taichi_skin"


def _modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        parts = p.relative_to(PKG.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def _imports(name: str, path: Path, mods: dict) -> list[tuple[str, str, int]]:
    """(module imported, name imported or '', line) of every package-internal import."""
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for a in node.names:
                if f"{mod}.{a.name}" in mods:          # `from . import records`
                    out.append((f"{mod}.{a.name}", "", node.lineno))
                elif mod in mods:
                    out.append((mod, a.name, node.lineno))
        elif isinstance(node, ast.Import):
            out += [(a.name, "", node.lineno) for a in node.names if a.name in mods]
    return out


def _cycles(graph: dict[str, set]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_no_import_circles():
    mods = _modules()
    graph = {n: set() for n in mods}
    for n, p in mods.items():
        for mod, _, _ in _imports(n, p, mods):
            # a package's own __init__ importing its submodules is not a circle
            if mod != n and not mod.startswith(n + ".") and not n.startswith(mod + "."):
                graph[n].add(mod)
    assert _cycles(graph) == []


def test_the_circle_finder_finds_one():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _module_aliases(path: Path, mods: dict, name: str) -> set[str]:
    """Local names bound to package modules (`from . import compare as cmp` -> cmp)."""
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            out |= {a.asname or a.name for a in node.names if f"{mod}.{a.name}" in mods}
    return out


def test_no_module_uses_another_ones_private_names():
    mods = _modules()
    bad = [f"{p.relative_to(PKG.parent)}:{line}: {name} from {mod}"
           for n, p in mods.items() for mod, name, line in _imports(n, p, mods)
           if _private(name)]
    for n, p in mods.items():
        aliases = _module_aliases(p, mods, n)
        bad += [f"{p.relative_to(PKG.parent)}:{node.lineno}: {node.value.id}.{node.attr}"
                for node in ast.walk(ast.parse(p.read_text(encoding="utf-8")))
                if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in aliases and _private(node.attr)]
    assert bad == []


# --- sizes: what a reader can hold at once ---------------------------------------------------
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80
MAX_PUBLIC_PARAMS = 8
# public functions with more parameters, and why that is the right choice
WIDE_SIGNATURES = {
    "taichi_skin.fit.core.fit": "start_models: the caller's solved start curves, not an option",
    "taichi_skin.diagnose.refit.refit": "context, candidate, its ranking row and six keyword-"
                                        "only choices of where one refit starts",
}


def _functions(tree):
    """(qualified name, node) of every function and method, nested ones included."""
    out = []

    def walk(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                out.append((prefix + child.name, child))
                walk(child, prefix + child.name + ".")
            elif isinstance(child, ast.ClassDef):
                walk(child, prefix + child.name + ".")
    walk(tree, "")
    return out


def test_no_module_is_too_long():
    long = {n: len(p.read_text(encoding="utf-8").splitlines()) for n, p in _modules().items()}
    assert {n: k for n, k in long.items() if k > MAX_MODULE_LINES} == {}


def _own_lines(f) -> int:
    """A function's lines less its docstring and the functions and classes defined in it (a
    class factory is as long as its own statements; its methods are measured on their own)."""
    nested = sum(c.end_lineno - c.lineno + 1 for c in f.body
                 if isinstance(c, (ast.FunctionDef, ast.ClassDef)))
    doc = f.body[0] if (f.body and isinstance(f.body[0], ast.Expr)
                        and isinstance(f.body[0].value, ast.Constant)
                        and isinstance(f.body[0].value.value, str)) else None
    nested += doc.end_lineno - doc.lineno + 1 if doc is not None else 0
    return f.end_lineno - f.lineno + 1 - nested


def test_no_function_is_too_long():
    bad = {}
    for n, p in _modules().items():
        for q, f in _functions(ast.parse(p.read_text(encoding="utf-8"))):
            if _own_lines(f) > MAX_FUNCTION_LINES:
                bad[f"{n}.{q}"] = _own_lines(f)
    assert bad == {}


def _is_kernel(f) -> bool:
    """@ti.kernel: its parameters are the arrays it reads and writes (Taichi passes no
    Python objects into a kernel), so it is exempt from the parameter count."""
    return any(isinstance(d, ast.Attribute) and d.attr == "kernel" for d in f.decorator_list)


def test_public_functions_take_few_parameters():
    bad = {}
    for n, p in _modules().items():
        for q, f in _functions(ast.parse(p.read_text(encoding="utf-8"))):
            if any(_private(part) for part in q.split(".")) or _is_kernel(f):
                continue
            a = f.args
            names = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs]
            k = len([x for x in names if x not in ("self", "cls")])
            if k > MAX_PUBLIC_PARAMS and f"{n}.{q}" not in WIDE_SIGNATURES:
                bad[f"{n}.{q}"] = k
    assert bad == {}


def test_tests_patch_no_private_names():
    """Tests go through public interfaces: a monkeypatched private name pins the structure."""
    bad = []
    for p in sorted(PKG.parent.joinpath("tests").glob("test_*.py")):
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr in ("setattr", "delattr") and len(node.args) >= 2
                    and isinstance(node.args[1], ast.Constant)
                    and isinstance(node.args[1].value, str) and _private(node.args[1].value)):
                bad.append(f"{p.name}:{node.lineno}: {node.args[1].value}")
    assert bad == []

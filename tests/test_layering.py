"""The shape of the code: the areas import in one direction and no files import each other in a circle.

Read from the source (every import statement, at the top of a file or inside a function; those under
``if TYPE_CHECKING:`` only name types and are left out). The order is the data flow of docs/contracts.md:
a module may import its own area and the areas below it, never one above.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "robobert"

# area -> level; an area may import only areas of a lower or equal level (equal: the three consumers of
# data, which are independent of each other: checked separately below)
LEVELS = {
    "config": 0, "_lazy": 0, "_optional": 0, "files": 0, "task_model": 0, "ranks": 0, "runtime": 0,
    "policy": 1,
    "data": 2,
    "sim": 3, "train": 3, "serve": 3, "client": 3,
    "evaluate": 4,
    "ablation": 5, "quickstart": 5,
    "cli": 6,
}
INDEPENDENT = {"sim", "train", "serve"}  # none of these imports another of them


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, module: str, known: set[str]) -> set[str]:
    """The project modules ``module`` imports (``from a.b import c`` counts a.b, and a.b.c if a module)."""
    tree = ast.parse(path.read_text())
    skip = set()
    for node in ast.walk(tree):  # leave out `if TYPE_CHECKING:` blocks
        if isinstance(node, ast.If) and getattr(node.test, "id", getattr(node.test, "attr", None)) == "TYPE_CHECKING":
            skip.update(id(n) for child in node.body for n in ast.walk(child))
    out: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.update(t for t in [target, *(f"{target}.{a.name}" for a in node.names)] if t in known)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name in known)
    out.discard(module)
    return out


def _graph() -> dict[str, set[str]]:
    files = {_module_name(p): p for p in SRC.rglob("*.py")}
    return {m: _imports(p, m, set(files)) for m, p in files.items()}


def _area(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "robobert"


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_no_module_imports_itself_through_others():
    assert _cycles(_graph()) == []


def test_areas_import_only_downwards():
    up = []
    for module, targets in sorted(_graph().items()):
        a = _area(module)
        if a == "robobert":
            continue
        assert a in LEVELS, f"{module}: area {a!r} has no level in this test; give it one"
        for t in sorted(targets):
            b = _area(t)
            if b == "robobert" or b == a:
                continue
            if LEVELS[b] > LEVELS[a] or (a in INDEPENDENT and b in INDEPENDENT):
                up.append(f"{module} -> {t}")
    assert up == []


def test_the_checker_sees_imports_inside_functions(tmp_path):
    mod = tmp_path / "m.py"
    mod.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import a.t\n"
                   "def f():\n    from a.b import c\n    import a.d\n")
    assert _imports(mod, "m", {"a.b", "a.b.c", "a.d", "a.t"}) == {"a.b", "a.b.c", "a.d"}
    assert _cycles({"x": {"y"}, "y": {"x"}, "z": {"x"}}) == [["x", "y"]]

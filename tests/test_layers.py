"""One-way layers: the package's import graph has no cycle, and no module
uses another module's private (leading-underscore) names.

Both are read from the source with :mod:`ast`: module-level and
function-level imports alike (a function-level import is still a
dependency, only a later one), relative imports resolved against the
importing module's package.
"""

from __future__ import annotations

import ast
from pathlib import Path

import magfilter

ROOT = Path(magfilter.__file__).parent
PACKAGE = "magfilter"


def module_names() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the package."""
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join([PACKAGE, *parts])] = path
    return out


def _package_of(name: str, path: Path) -> str:
    return name if path.name == "__init__.py" else name.rsplit(".", 1)[0]


def _resolve(node: ast.ImportFrom, name: str, path: Path) -> str:
    """The absolute module an ``ImportFrom`` names."""
    if node.level == 0:
        return node.module or ""
    base = _package_of(name, path).split(".")
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports(modules: dict[str, Path]) -> dict[str, list[tuple[str, str, int]]]:
    """Module -> [(imported package module, names used from it or "", line)].

    ``from .x import y`` counts as an import of ``x.y`` when that is a
    module, else of ``x`` with the name ``y``; ``import a.b`` and
    attribute use ``b._z`` of a module alias are recorded too.
    """
    out: dict[str, list[tuple[str, str, int]]] = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        edges: list[tuple[str, str, int]] = []
        aliases: dict[str, str] = {}            # local name -> package module it is bound to
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] == PACKAGE and a.name in modules:
                        edges.append((a.name, "", node.lineno))
                        if a.asname:
                            aliases[a.asname] = a.name
            elif isinstance(node, ast.ImportFrom):
                target = _resolve(node, name, path)
                if target.split(".")[0] != PACKAGE:
                    continue
                for a in node.names:
                    sub = f"{target}.{a.name}"
                    if sub in modules:
                        edges.append((sub, "", node.lineno))
                        aliases[a.asname or a.name] = sub
                    elif target in modules:
                        edges.append((target, a.name, node.lineno))
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in aliases and node.attr.startswith("_")
                    and not node.attr.startswith("__")):
                edges.append((aliases[node.value.id], node.attr, node.lineno))
        out[name] = edges
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (or a
    module importing itself): Tarjan's algorithm."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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
            if len(comp) > 1 or v in graph.get(v, ()):
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _path(graph: dict[str, set[str]], comp: list[str]) -> list[str]:
    """One cycle through a component, for the message: a -> b -> ... -> a."""
    members = set(comp)
    start = comp[0]
    prev = {start: None}
    todo = [start]
    while todo:                              # breadth-first back to start
        v = todo.pop(0)
        for w in sorted(graph[v] & members):
            if w == start:
                out = [v]
                while prev[out[-1]] is not None:
                    out.append(prev[out[-1]])
                return [start, *reversed(out[:-1]), start] if len(out) > 1 else [start, v, start]
            if w not in prev:
                prev[w] = v
                todo.append(w)
    return comp


def import_graph() -> dict[str, set[str]]:
    mods = module_names()
    return {m: {t for t, _, _ in e if t != m} for m, e in imports(mods).items()}


def test_the_import_graph_is_read():
    """The reader sees the imports it must (so the tests below can fail)."""
    g = import_graph()
    assert "magfilter.estimators.common" in g["magfilter.estimators.pointwise"]
    assert "magfilter.data" in g["magfilter.estimators.common"]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _path({"a": {"b"}, "b": {"c"}, "c": {"a"}}, ["a", "b", "c"]) == ["a", "b", "c", "a"]


def test_no_import_cycle():
    g = import_graph()
    found = cycles(g)
    assert not found, "import cycles in the package: " + "; ".join(" -> ".join(_path(g, c)) for c in found)


def test_no_private_names_across_modules():
    mods = module_names()
    bad = [f"{name.removeprefix('magfilter.')}:{line} uses {target.removeprefix('magfilter.')}.{used}"
           for name, edges in imports(mods).items() for target, used, line in edges
           if used.startswith("_") and not used.startswith("__") and target != name]
    assert not bad, "private names used across modules: " + "; ".join(sorted(bad))

"""The house stays in order: no import cycles between the modules of ``uniffield``.

The graph is built from the source with :mod:`ast` (nothing is imported): an edge ``a -> b`` for
every ``import`` / ``from ... import`` in ``a`` that names module ``b`` of the package, at module
level or inside a function (a lazy import is still a dependency; a cycle through one is a cycle
that only happens to run late). ``from pkg import name`` is an edge to ``pkg.name`` when that is a
module, else to ``pkg``. Cycles are the strongly connected components with more than one module
(Tarjan), and a module importing itself.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from .conftest import REPO


def module_names(root: Path) -> dict[str, tuple[Path, bool]]:
    """``dotted name -> (file, is_package)`` for every module under the package folder ``root``."""
    mods = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        mods[".".join(parts)] = (path, is_pkg)
    return mods


def import_graph(root: Path) -> dict[str, set[str]]:
    """``module -> modules of the same package it imports`` (see the module docstring)."""
    mods = module_names(root)
    top = root.name
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, (path, is_pkg) in mods.items():
        here = name if is_pkg else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = here.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                targets = [
                    f"{mod}.{a.name}" if f"{mod}.{a.name}" in mods else mod for a in node.names
                ]
            for t in targets:
                while t and t not in mods:  # a name inside a module: the module
                    t = t.rpartition(".")[0]
                if t and t.split(".")[0] == top:
                    graph[name].add(t)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles: strongly connected components of more than one module (iterative
    Tarjan), and self-imports; each sorted, the list sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1 or v in graph[v]:
                        found.append(sorted(comp))
    return sorted(found)


def describe(cycle: list[str], graph: dict[str, set[str]]) -> str:
    """One path around ``cycle``: ``a -> b -> ... -> a``."""
    members = set(cycle)
    path = [cycle[0]]
    while True:
        nxt = sorted(graph[path[-1]] & members)
        step = next((n for n in nxt if n not in path), None)
        if step is None:
            back = next(n for n in nxt if n in path)
            return " -> ".join(path[path.index(back) :] + [back])
        path.append(step)


def test_uniffield_has_no_import_cycles() -> None:
    graph = import_graph(REPO / "uniffield")
    assert len(graph) > 50 and "uniffield.field" in graph and "uniffield.commands.fuse" in graph
    found = cycles(graph)
    assert not found, "import cycles: " + "; ".join(describe(c, graph) for c in found)


def _write(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return root / next(iter(files)).split("/")[0]


def test_a_cycle_added_on_purpose_is_found_and_named(tmp_path: Path) -> None:
    """A tiny package: ``a -> b`` at module level, ``b -> c`` relative, and ``c -> a`` only in a
    function; ``d`` imports ``a`` (outside the cycle); ``e`` imports itself."""
    pkg = _write(
        tmp_path,
        {
            "tiny/__init__.py": '"""tiny."""\n',
            "tiny/a.py": "from tiny import b\n",
            "tiny/b.py": "from .sub.c import thing\n",
            "tiny/sub/__init__.py": "",
            "tiny/sub/c.py": "def thing():\n    import tiny.a\n    return tiny.a\n",
            "tiny/d.py": "import tiny.a\nimport os\n",
            "tiny/e.py": "from tiny import e\n",
        },
    )
    graph = import_graph(pkg)
    assert graph["tiny.a"] == {"tiny.b"} and graph["tiny.b"] == {"tiny.sub.c"}
    assert graph["tiny.sub.c"] == {"tiny.a"} and graph["tiny.d"] == {"tiny.a"}
    found = cycles(graph)
    assert found == [["tiny.a", "tiny.b", "tiny.sub.c"], ["tiny.e"]]
    assert describe(found[0], graph) == "tiny.a -> tiny.b -> tiny.sub.c -> tiny.a"
    with pytest.raises(AssertionError, match="tiny.a -> tiny.b"):
        assert not found, "import cycles: " + "; ".join(describe(c, graph) for c in found)


def test_an_acyclic_package_passes(tmp_path: Path) -> None:
    pkg = _write(
        tmp_path,
        {
            "flat/__init__.py": "from flat.a import x\n",
            "flat/a.py": "x = 1\n",
            "flat/b.py": "from . import a\nfrom flat import a as again\n",
        },
    )
    graph = import_graph(pkg)
    assert graph["flat.b"] == {"flat.a"} and graph["flat"] == {"flat.a"}
    assert cycles(graph) == []

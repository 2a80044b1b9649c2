"""The import graph of the library, the services and the benchmarks: every arrow points one way."""

from __future__ import annotations

import ast
from pathlib import Path

from support import ROOT

PACKAGES = {"tikf": ROOT / "shared" / "tikf", "tikf_services": ROOT / "services" / "tikf_services",
            "benchmarks": ROOT / "benchmarks"}


def modules() -> dict[str, Path]:
    """Every module of :data:`PACKAGES` by dotted name (a package by its own name)."""
    out = {}
    for name, folder in PACKAGES.items():
        for f in folder.rglob("*.py"):
            parts = [name, *f.relative_to(folder).with_suffix("").parts]
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def _known(name: str, mods) -> str | None:
    """``name`` or its longest prefix that is one of ``mods`` (``a.b.func`` → ``a.b``)."""
    while name and name not in mods:
        name = name.rpartition(".")[0]
    return name or None


def import_graph() -> dict[str, set[str]]:
    """Module → the modules of ours it imports anywhere in its source (module level, in functions, under
    ``TYPE_CHECKING``): ``from a import b`` is an arrow to ``a.b`` when that is a module, else to ``a``."""
    mods = modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [_known(a.name, mods) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")[:len(package.split(".")) - node.level + 1]
                    base = ".".join([*parts, base] if base else parts)
                targets = [_known(f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base, mods)
                           for a in node.names]
            else:
                continue
            graph[mod] |= {t for t in targets if t and t != mod}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as ``[a, b, …, a]``, or None (a depth-first search, iterative)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    for root in sorted(graph):
        if root in state:
            continue
        path, stack = [root], [iter(sorted(graph[root]))]
        state[root] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            elif nxt not in state:
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph.get(nxt, ()))))
    return None


def test_the_cycle_finder_finds_a_cycle_and_only_one():
    """find_cycle reports a planted three-module cycle as its path and passes over a graph without one."""
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_the_graph_sees_function_level_and_relative_imports():
    """The graph holds the arrows that a plain module-level scan misses: the CLI's import inside a function."""
    graph = import_graph()
    assert "tikf_services.tools.offline" in graph["tikf_services.cli"]  # imported in build_parser()
    assert "tikf.errors" in graph["tikf_services.config"]
    assert len(graph) > 80


def test_no_import_cycle_between_modules():
    """No module of tikf, tikf_services or benchmarks reaches itself through imports (the cycle is named)."""
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_package_never_imports_the_benchmarks():
    """Neither tikf nor tikf_services imports benchmarks/ (not installed; `tikf bench` runs it as a program)."""
    wrong = {(m, t) for m, ts in import_graph().items() if not m.startswith("benchmarks") for t in ts
             if t.startswith("benchmarks")}
    assert not wrong

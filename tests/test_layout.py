"""The package layout: no import circle among the project's modules, counting imports inside functions too (a
lazy import hides a circle from Python, not from a reader)."""

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("flexlog", "station", "planning", "experiments")


def _modules() -> dict[str, Path]:
    mods = {}
    for package in PACKAGES:
        for file in (ROOT / package).rglob("*.py"):
            name = ".".join(file.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = file
    return mods


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports anywhere in its body. An import of one's own parent package (or
    of a name from it) is left out: Python initialises a module's parent packages before the module itself."""
    mods = _modules()
    graph = defaultdict(set)
    for name, file in mods.items():
        for node in ast.walk(ast.parse(file.read_text())):
            targets = []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                subs = [f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in mods]
                targets = subs + [node.module]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            graph[name] |= {t for t in targets if t in mods and t != name and not name.startswith(t + ".")}
    return graph


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    cycles, state, stack = [], {}, []

    def visit(u):
        state[u] = "open"
        stack.append(u)
        for v in sorted(graph.get(u, ())):
            if state.get(v) == "open":
                cycles.append(stack[stack.index(v):] + [v])
            elif v not in state:
                visit(v)
        stack.pop()
        state[u] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module)
    return cycles


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle():
    graph = import_graph()
    assert "station.clutter" in graph and "station.environment" in graph["station.clutter"]
    assert find_cycles(graph) == []


def test_the_core_detector_knows_nothing_of_the_simulator():
    """flexlog's detection core imports neither station nor planning (only flexlog.data, which renders scenes,
    does), and only flexlog.system and the config loader import pydrake."""
    graph = import_graph()
    for module, imported in graph.items():
        if module.startswith("flexlog") and not module.startswith("flexlog.data"):
            assert not {m for m in imported if m.startswith(("station", "planning", "experiments"))}, module
    for module, file in _modules().items():
        if module.startswith("flexlog") and not module.startswith("flexlog.data"):
            imported = {n.module for n in ast.walk(ast.parse(file.read_text())) if isinstance(n, ast.ImportFrom)}
            uses_drake = any(m and m.startswith("pydrake") for m in imported)
            assert not uses_drake or module in ("flexlog.system", "flexlog.config", "flexlog.train"), module

"""The package's shape: no import cycles, the CLI on top, one deadline rule for every engine."""

from __future__ import annotations

import ast
import dataclasses
import math
from pathlib import Path

import pytest

from cosim import scenario
from cosim.engine import EngineError, check, run
from cosim.spec import _link_spec, loop_spec, resolve_deadline

PKG = Path(__file__).resolve().parents[1] / "cosim"
TABLE1 = str(Path(__file__).resolve().parents[1] / "scenarios" / "paper-table1.toml")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the cosim modules it imports anywhere (top level, functions, TYPE_CHECKING).

    ``from a.b import c`` is an edge to ``a.b.c`` when that is a module, else to
    ``a.b``; relative imports are resolved. A package's ``__init__`` is not
    counted as imported by its submodules (that is how packages load, not a
    dependency of the design).
    """
    files = {_module_name(p): p for p in PKG.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        is_pkg = path.name == "__init__.py"
        edges: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                edges |= {a.name for a in node.names if a.name.split(".")[0] == "cosim"}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name.split(".") if is_pkg else name.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                if mod.split(".")[0] != "cosim":
                    continue
                for a in node.names:
                    sub = f"{mod}.{a.name}"
                    edges.add(sub if sub in files else mod)
        graph[name] = {e for e in edges if e in files and e != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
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
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(g) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_package_has_no_import_cycle():
    graph = import_graph()
    assert "cosim.engine.loop" in graph and "cosim.spec" in graph["cosim.engine.loop"]
    assert cycles(graph) == []


def test_nothing_but_the_entry_point_imports_the_command_line():
    graph = import_graph()
    users = sorted(m for m, edges in graph.items()
                   if any(e == "cosim.cli" or e.startswith("cosim.cli.") for e in edges)
                   and not (m == "cosim.cli" or m.startswith("cosim.cli.")))
    assert users == ["cosim.__main__"]


def _leaves(graph: dict[str, set[str]]) -> set[str]:
    """Modules that import nothing of cosim (errors, names, version, ...)."""
    return {m for m, edges in graph.items() if not edges}


@pytest.mark.parametrize("layer, may_not_import", [
    ("cosim.theory", ("cosim.",)),  # the bottom: nothing but itself and leaf modules
    ("cosim.network", ("cosim.engine", "cosim.spec", "cosim.control", "cosim.log",
                       "cosim.montecarlo", "cosim.report", "cosim.cli", "cosim.runner")),
    ("cosim.log", ("cosim.engine", "cosim.network", "cosim.control", "cosim.montecarlo",
                   "cosim.report", "cosim.cli", "cosim.runner")),
    ("cosim.control", ("cosim.engine", "cosim.network", "cosim.log", "cosim.montecarlo",
                       "cosim.report", "cosim.cli", "cosim.runner")),
    ("cosim.engine", ("cosim.montecarlo", "cosim.report", "cosim.cli", "cosim.runner")),
])
def test_layers_import_only_downwards(layer, may_not_import):
    graph = import_graph()
    leaves = _leaves(graph)
    for m, edges in graph.items():
        if m == layer or m.startswith(layer + "."):
            bad = sorted(e for e in edges - leaves if not e.startswith(layer)
                         and any(e == p.rstrip(".") or e.startswith(p) for p in may_not_import))
            assert bad == [], f"{m} imports {bad}"


def test_long_modules_say_why_they_are_one_concept():
    for path in PKG.rglob("*.py"):
        text = path.read_text()
        if text.count("\n") > 450:
            doc = ast.get_docstring(ast.parse(text)) or ""
            assert "one concept" in doc.lower(), f"{path}: {text.count(chr(10))} lines"


@pytest.mark.parametrize("explicit, d_max, expected", [
    (None, 0.05, 0.05), (0.02, 0.05, 0.02), (None, math.nan, math.inf),
    (None, math.inf, math.inf), (None, 0.0, 0.0), (None, -0.01, 0.0), (math.inf, 0.05, math.inf),
])
def test_one_deadline_rule(explicit, d_max, expected):
    assert resolve_deadline(explicit, d_max) == expected


def test_a_non_positive_d_max_drops_everything_alike_in_both_engines():
    sc = scenario.load(TABLE1, ["run.mode=open-loop", "run.duration=2.0"])
    spec = loop_spec(sc)
    # the spec's own rule, applied to an allocation whose D_u,max is negative
    uplink = _link_spec(sc, spec.seed, "uplink", spec.alloc.W_u, -0.004)
    assert uplink.deadline == 0.0
    spec = dataclasses.replace(spec, uplink=uplink)
    a = run(spec, "simpy").summary()
    b = run(spec, "vector").summary()
    for s in (a, b):
        s.pop("wall_seconds")
    assert a == b
    up = a["links"]["uplink"]
    assert up["delivered"] == 0 and up["dropped"] == up["arrived"] - up["queued"] > 0
    assert a["loss_rate"] == 1.0


def test_engines_refuse_alike():
    closed = loop_spec(scenario.load(TABLE1, []))
    with pytest.raises(EngineError, match="run.mode"):
        check(closed, "vector")
    with pytest.raises(EngineError, match="--out"):
        check(loop_spec(scenario.load(TABLE1, ["run.mode=open-loop"])), "vector", log=True)
    with pytest.raises(EngineError, match="--engine"):
        check(closed, "warp")
    check(closed, "simpy", log=True)

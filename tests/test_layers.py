"""The house's layering (issue 16): no import circles, and no import from a lower layer into a
higher one. Read from the source (module-level and function-local imports alike; ``if TYPE_CHECKING:``
imports, which only name types for annotations, aside), not from what happens to be imported
at run time.

Layers, lowest first: ``services`` (the science and the shared core: imports none of the
others), ``capture_agent`` (the rig PC: talks to the server only over HTTP, so it may use
``services`` but not ``api`` or ``workers``), ``workers`` (may use ``services``), ``api`` (may
use ``services`` and the producer side of ``workers``: ``workers.dispatch``, ``workers.app``),
``microgeo`` (the CLI, benchmarks and demo: may use everything).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("services", "capture_agent", "workers", "api", "microgeo")
ALLOWED = {
    "services": {"services"},
    "capture_agent": {"capture_agent", "services"},
    "workers": {"workers", "services"},
    "api": {"api", "services", "workers.dispatch", "workers.app"},
    "microgeo": set(PACKAGES),
}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (REPO / pkg).rglob("*.py"):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The repository modules ``name`` imports (``from a.b import c``: ``a.b.c`` when that is a
    module, else ``a.b``)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()
    typing_only = {  # ``if TYPE_CHECKING:`` imports name types for annotations, never run
        id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
        and getattr(node.test, "id", getattr(node.test, "attr", None)) == "TYPE_CHECKING"
        for stmt in node.body for n in ast.walk(stmt)
    }
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                here = name.split(".") if is_pkg else name.split(".")[:-1]
                up = here[: len(here) - (node.level - 1)]
                base = ".".join([*up, base] if base else up)
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in modules:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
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
            if len(comp) > 1:
                out.append(sorted(comp))

    import sys

    sys.setrecursionlimit(max(10000, sys.getrecursionlimit()))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circles(graph):
    cycles = _cycles(graph)
    assert not cycles, "import circles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_no_import_from_a_higher_layer(graph):
    bad = []
    for mod, deps in sorted(graph.items()):
        layer = mod.split(".")[0]
        for dep in sorted(deps):
            if not any(dep == ok or dep.startswith(ok + ".") for ok in ALLOWED[layer]):
                bad.append(f"{mod} imports {dep}")
    assert not bad, "\n".join(bad)


def test_the_checker_sees_circles_and_layers():
    """The checker itself: a circle and an upward import in a made-up graph are found."""
    g = {"a.x": {"a.y"}, "a.y": {"a.z"}, "a.z": {"a.x"}, "a.w": {"a.x"}}
    assert _cycles(g) == [["a.x", "a.y", "a.z"]]
    modules = {"services.m": Path("m"), "api.deps": Path("d")}
    src = "def f():\n    from api.deps import thing\n"
    tmp = REPO / "tests" / ".layers_probe.py"
    tmp.write_text(src)
    try:
        assert _imports("services.m", tmp, modules) == {"api.deps"}
    finally:
        tmp.unlink()

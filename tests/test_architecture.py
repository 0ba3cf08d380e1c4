"""The product's import graph: no circles (function-level imports included), the one-way dependencies the README
lays out between the five packages and between collect/'s rooms, and no private module used from outside its
package."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("collect", "retarget", "dataset", "policy", "viewer")
NS = "dp3_toolkit"


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([NS, *parts])] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The product module an imported name lives in (a module, or a package's __init__)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str, path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")
                base = ".".join(up[: len(up) - node.level + 1] + ([base] if base else []))
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for n in names:
            if n.startswith(NS + "."):
                target = _resolve(n)
                if target and target != module:
                    found.add(target)
    return found


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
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
        for w in graph.get(v, ()):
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


def test_the_graph_sees_every_module_and_lazy_imports():
    assert len(MODULES) > 80
    # a function-level import counts: the trainer's evaluation imports the workcell lazily
    assert any(t.startswith(f"{NS}.collect.sim") for t in GRAPH[f"{NS}.policy.evaluate"])


def test_a_circle_would_be_found():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_circles():
    assert _cycles(GRAPH) == []


def _room(module: str) -> str:
    parts = module.split(".")
    if parts[1] != "collect":
        return parts[1]
    if len(parts) > 2 and parts[2] in ("sim", "hardware"):
        return f"collect.{parts[2]}"
    if len(parts) > 2 and parts[2] in ("errors", "rotations"):
        return "collect.shared"
    return "collect"


#: What each part may import besides itself (the README's architecture section).
ALLOWED = {
    "dataset": set(),
    "retarget": set(),
    "collect.shared": {"dataset"},
    "collect.hardware": {"dataset", "collect.shared"},
    "collect.sim": {"dataset", "collect.shared", "collect.hardware"},
    "collect": {"dataset", "retarget", "collect.shared", "collect.hardware", "collect.sim"},
    "policy": {"dataset", "collect", "collect.shared", "collect.hardware", "collect.sim"},
    "viewer": {"dataset", "collect", "collect.shared", "collect.hardware", "collect.sim", "policy"},
}


def test_dependencies_run_one_way():
    bad = []
    for m, targets in GRAPH.items():
        src = _room(m)
        for t in targets:
            dst = _room(t)
            if dst != src and dst not in ALLOWED[src]:
                bad.append(f"{m} -> {t}")
    assert bad == []


def test_no_private_module_is_imported_from_outside_its_package():
    bad = []
    for m, targets in GRAPH.items():
        for t in targets:
            parts = t.split(".")
            for i, p in enumerate(parts):
                if p.startswith("_"):
                    owner = ".".join(parts[:i])
                    if not m.startswith(owner + ".") and m != owner:
                        bad.append(f"{m} -> {t}")
    assert bad == []

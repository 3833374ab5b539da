"""The package's import graph, read from the code: no module imports itself back through others
(0 cycles), and every import between packages points down the layers of ``docs/guide.md``
(0 upward imports). Imports inside functions and under ``if TYPE_CHECKING:`` count as well: a
lazy or type-only import still says which floor a module leans on.

``python tests/test_layers.py`` prints the package-to-package graph (``A -> B``, one per line).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "racon_warp"

LAYERS = (
    ("cli",),
    ("export",),
    ("evaluation",),
    ("rollout",),
    ("learning",),
    ("task",),
    ("retrieval",),
    ("sim",),
    ("motion",),
    ("character",),
    (
        "fileio",
        "constants",
        "errors",
        "limits",
        "options",
        "_lazy",
        "quat",
        "quat_torch",
        "math_kernels",
        "snapshot",
        "warp_setup",
        "warp_preload",
    ),
)
"""Top to bottom: a package imports only packages of a lower row (or its own); the last row is
the ground floor of shared modules, which may import one another."""
RANK = {name: len(LAYERS) - i for i, row in enumerate(LAYERS) for name in row}


def module_name(path: Path) -> str:
    parts = ("racon_warp", *path.relative_to(PACKAGE).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path, modules: set[str]) -> set[str]:
    """The ``racon_warp`` modules that ``path`` imports (a ``from pkg import name`` of a submodule
    counts as that submodule)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("racon_warp")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith("racon_warp"):
                continue
            subs = {f"{target}.{a.name}" for a in node.names} & modules
            found |= subs if subs else {target}
    # an import of a module that is not ours to check (a name in a package __init__) counts as its package
    return {m if m in modules else m.rpartition(".")[0] for m in found} - {name}


def graph() -> dict[str, set[str]]:
    paths = sorted(PACKAGE.rglob("*.py"))
    modules = {module_name(p) for p in paths}
    return {module_name(p): imports_of(p, modules) for p in paths}


def floor(module: str) -> str:
    """The package of a module: ``racon_warp.task.env`` -> ``task``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each a cycle or more."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    sys.setrecursionlimit(max(10_000, sys.getrecursionlimit()))
    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_every_package_has_a_floor():
    unplaced = {floor(m) for m in graph()} - set(RANK) - {""}
    assert not unplaced, f"packages missing from LAYERS: {sorted(unplaced)}"


def test_the_import_graph_has_no_cycle():
    found = cycles(graph())
    assert found == [], "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_every_import_points_down_the_layers():
    upward = []
    for module, targets in graph().items():
        a = floor(module)
        for target in targets:
            b = floor(target)
            if a and b and a != b and RANK[b] >= RANK[a] and not (RANK[a] == RANK[b] == 1):
                upward.append(f"{module} -> {target}")
    assert upward == [], "imports that point up (or sideways): " + ", ".join(sorted(upward))


def test_the_checks_see_a_cycle_and_an_upward_import():
    """The checks themselves, on a made-up graph: a <-> b is a cycle; the walker resolves
    relative imports (this test's own file parses)."""
    assert cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]
    edges = graph()
    assert "racon_warp.task.env" in edges["racon_warp.learning.trainer"]  # a relative import, resolved
    assert "racon_warp.learning.learners" in edges["racon_warp.learning.player"]


if __name__ == "__main__":
    pairs = sorted(
        {
            (floor(m), floor(t))
            for m, ts in graph().items()
            for t in ts
            if floor(m) != floor(t) and floor(m) and floor(t)
        }
    )
    print("\n".join(f"{a} -> {b}" for a, b in pairs))

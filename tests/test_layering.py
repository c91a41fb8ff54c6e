"""The architecture's import rules, read from the source with ``ast`` (docs/architecture.md).

Every import counts: top level, inside functions, and under ``if TYPE_CHECKING:``, because a
type-checking import is still a dependency a reader has to follow, and a cycle through one
still makes the modules impossible to understand apart.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("planner", "drivers", "server", "web")
#: What drivers/ may take from planner/: value types (poses, geometry, parameters, errors) and
#: the strict JSON text reader every file format shares. Never the control law, the plan
#: builder or calibration.
PLANNER_VALUE_TYPES = frozenset({"errors", "state", "geometry", "params", "json_text"})
#: web/ talks to the console through its own service Protocol only.
WEB_FORBIDDEN = ("omniball.server", "omniball.drivers", "fastapi", "starlette", "uvicorn")


@dataclass(frozen=True)
class Import:
    """One import statement's target, as an absolute dotted name, and where it is written."""

    importer: str
    target: str
    line: int


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(["omniball", *parts])


def source_files() -> list[Path]:
    return sorted(p for folder in FOLDERS for p in (ROOT / folder).rglob("*.py"))


def imports_of(path: Path) -> Iterator[Import]:
    """Every import in ``path``, relative ones resolved, ``from a import b`` as ``a.b`` too."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield Import(name, alias.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            yield Import(name, base, node.lineno)
            for alias in node.names:
                yield Import(name, f"{base}.{alias.name}", node.lineno)


ALL_IMPORTS = [imp for path in source_files() for imp in imports_of(path)]
INTERNAL_MODULES = {module_name(p) for p in source_files()}


def top(name: str) -> str:
    return name.split(".")[0]


def test_the_tree_is_read() -> None:
    # A guard against a scan that finds nothing and so passes every rule below.
    assert len(INTERNAL_MODULES) > 100
    assert any(i.target.startswith("omniball.planner") for i in ALL_IMPORTS)


def test_planner_imports_only_stdlib_and_numpy() -> None:
    allowed = set(sys.stdlib_module_names) | {"numpy", "__future__"}
    bad = [
        i for i in ALL_IMPORTS
        if i.importer.startswith("omniball.planner")
        and not i.target.startswith("omniball.planner")
        and top(i.target) not in allowed
    ]  # fmt: skip
    assert not bad, "\n".join(f"{i.importer}:{i.line} imports {i.target}" for i in bad)


def test_drivers_take_only_value_types_from_planner() -> None:
    bad = []
    for i in ALL_IMPORTS:
        if not i.importer.startswith("omniball.drivers"):
            continue
        if i.target.startswith(("omniball.server", "omniball.web")):
            bad.append(i)
        elif i.target.startswith("omniball.planner"):
            parts = i.target.split(".")
            if len(parts) < 3 or parts[2] not in PLANNER_VALUE_TYPES:
                # "from omniball.planner import x" names a module x: judged by its own entry.
                if len(parts) == 2:
                    continue
                bad.append(i)
    assert not bad, "\n".join(f"{i.importer}:{i.line} imports {i.target}" for i in bad)


def test_web_imports_neither_server_drivers_nor_fastapi() -> None:
    bad = [
        i for i in ALL_IMPORTS
        if i.importer.startswith("omniball.web") and i.target.startswith(WEB_FORBIDDEN)
    ]  # fmt: skip
    assert not bad, "\n".join(f"{i.importer}:{i.line} imports {i.target}" for i in bad)


def internal_graph() -> dict[str, set[str]]:
    """Module -> the internal modules it imports (a package's ``__init__`` counts as a module)."""
    graph: dict[str, set[str]] = {m: set() for m in INTERNAL_MODULES}
    for i in ALL_IMPORTS:
        if i.target in INTERNAL_MODULES and i.target != i.importer:
            graph[i.importer].add(i.target)
    return graph


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's algorithm, iterative; returns the components with more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work: list[tuple[str, Iterator[str]]] = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
            elif child not in index:
                index[child] = low[child] = counter
                counter += 1
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(graph[child]))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])
    return found


def test_cycle_finder_finds_a_known_cycle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert strongly_connected(graph) == [["a", "b", "c"]]


def package_of(module: str) -> str:
    return module.rpartition(".")[0]


def test_no_import_cycles_between_modules() -> None:
    graph = internal_graph()
    # A package's __init__ that re-exports its own submodules is not a cycle a reader has to
    # untangle; an import of a module by its own package __init__ is dropped for that reason.
    for module, targets in graph.items():
        targets -= {t for t in targets if package_of(t) == module}
    cycles = strongly_connected(graph)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


@pytest.mark.parametrize("folder", FOLDERS)
def test_every_module_is_named_under_omniball(folder: str) -> None:
    # Code imports the installed names only; a bare "planner." import works from the tree's
    # root by accident and fails from the wheel.
    bad = [i for i in ALL_IMPORTS if i.importer.startswith(f"omniball.{folder}") and top(i.target) in FOLDERS]
    assert not bad, "\n".join(f"{i.importer}:{i.line} imports {i.target}" for i in bad)

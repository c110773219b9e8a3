"""The package's import graph has no circles.

The graph is read from the source (``ast``), with imports inside functions counted too: a lazy
import that closes a circle is the same design knot, only hidden until run time.
"""

from __future__ import annotations

import ast
from pathlib import Path

import networkx as nx  # a torch dependency
from helpers import REPO_ROOT

#: The sub-packages of ``dogmflow`` and the folders that hold them (pyproject's package-dir).
PACKAGES = ("datasets", "dogm_filter", "lss_seg", "pipeline", "model", "configs")


def module_files() -> dict[str, Path]:
    """``dogmflow.<dotted name>`` -> its source file, for every module of the package."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((REPO_ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(REPO_ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(["dogmflow", *parts])] = path
    return out


def imported_modules(name: str, path: Path, known: set[str]) -> set[str]:
    """The package's own modules that ``name`` imports anywhere in its file. ``from X import a``
    counts as an import of ``X.a`` when that is a module, else of ``X``."""
    is_package = path.name == "__init__.py"
    deps = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            deps.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                deps.add(sub if sub in known else target)
    return (deps & known) - {name}


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module, each sorted."""
    g = nx.DiGraph([(a, b) for a, deps in graph.items() for b in deps])
    g.add_nodes_from(graph)
    return sorted(sorted(c) for c in nx.strongly_connected_components(g) if len(c) > 1)


def test_the_package_has_no_import_circles() -> None:
    files = module_files()
    known = set(files)
    graph = {name: imported_modules(name, path, known) for name, path in files.items()}
    assert len(graph) > 80 and sum(map(len, graph.values())) > 150  # the scan does see the imports
    assert graph["dogmflow.pipeline.cli"] >= {"dogmflow.pipeline.cli.orchestrate"}
    assert circles(graph) == []

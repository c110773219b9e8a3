"""The package's layout: the command line alone parses arguments, module names say what a module
does, and the benchmarks import the installed package.

Only ``pipeline/cli/`` imports ``argparse`` among the five packages (a package's ``__main__.py``
is its own front-end and may too); a stage, a writer or a model is called with typed arguments.
"""

from __future__ import annotations

import ast
from pathlib import Path

from helpers import REPO_ROOT

PACKAGES = ("datasets", "dogm_filter", "lss_seg", "model", "pipeline")


def _modules(folders: tuple[str, ...]) -> list[Path]:
    return sorted(p for f in folders for p in (REPO_ROOT / f).rglob("*.py") if "__pycache__" not in p.parts)


def _imports(path: Path) -> set[str]:
    """The top-level names of every module ``path`` imports, at any depth (lazy imports too)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module.split(".")[0])
    return names


def test_only_the_command_line_imports_argparse() -> None:
    cli = REPO_ROOT / "pipeline" / "cli"
    parsers = [path for path in _modules(PACKAGES) if "argparse" in _imports(path)]
    assert cli / "__init__.py" in parsers, "the scan must see the command line's own argparse"
    found = [
        path.relative_to(REPO_ROOT).as_posix()
        for path in parsers
        if cli not in path.parents and path.name != "__main__.py"
    ]
    assert found == []


def test_no_module_is_named_run() -> None:
    """``run`` says nothing about what a module does: the executor runs units, the orchestrator
    runs every stage, ``dogm_filter.filter_scene`` filters one scene."""
    stems = {p.stem for p in _modules(PACKAGES)}
    assert {"executor", "orchestrate", "filter_scene"} <= stems  # the scan sees the packages
    assert [p.relative_to(REPO_ROOT).as_posix() for p in _modules(PACKAGES) if p.stem == "run"] == []


def _sys_path_edits(source: str) -> list[int]:
    """Lines of ``source`` that call ``sys.path.insert`` or ``sys.path.append``."""
    return [
        node.lineno
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.Call)
        and isinstance(node.func, ast.Attribute)
        and node.func.attr in ("insert", "append")
        and ast.unparse(node.func.value) == "sys.path"
    ]


def test_the_benchmarks_import_the_installed_package() -> None:
    assert _sys_path_edits("import sys\nx = 1\nsys.path.insert(0, '.')\n") == [3]  # what it catches
    benchmarks = _modules(("bench",))
    assert REPO_ROOT / "bench" / "model.py" in benchmarks
    found = [
        f"{path.relative_to(REPO_ROOT)}:{line}"
        for path in benchmarks
        for line in _sys_path_edits(path.read_text())
    ]
    assert found == []

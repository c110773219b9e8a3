"""The distribution installs exactly one top-level package, ``dogmflow``.

The five stage folders sit at the top of the repository (the user's layout) and install as
``dogmflow.datasets``, ``dogmflow.model``, ... so that nothing overwrites Hugging Face's
``datasets`` or another project's ``model`` in a user's environment.
"""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from helpers import REPO_ROOT

STAGE_FOLDERS = ("datasets", "dogm_filter", "lss_seg", "pipeline", "model")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "wheel",
        "--no-deps",
        "--no-build-isolation",
        "-q",
        "-w",
        str(out),
        ".",
    ]
    subprocess.run(cmd, cwd=REPO_ROOT, check=True, capture_output=True)
    (path,) = out.glob("dogmflow-*.whl")
    return path


def _source_packages() -> set[str]:
    """Every folder with an ``__init__.py`` under the stage folders, as its installed dotted name."""
    found = set()
    for top in STAGE_FOLDERS:
        for folder, dirs, files in os.walk(REPO_ROOT / top):
            dirs[:] = [d for d in dirs if d != "__pycache__"]
            if "__init__.py" in files:
                rel = Path(folder).relative_to(REPO_ROOT)
                found.add("dogmflow." + ".".join(rel.parts))
    return found


@pytest.mark.slow
def test_the_wheel_has_one_top_level_package_and_every_subpackage(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names} == {"dogmflow", wheel.name.split("-py3")[0] + ".dist-info"}
    in_wheel = {os.path.dirname(n).replace("/", ".") for n in names if n.endswith("/__init__.py")}
    assert _source_packages() == in_wheel, "pyproject.toml's package list and the source folders differ"
    configs = {n.split("/")[-1] for n in names if n.startswith("dogmflow/configs/")}
    assert configs == {p.name for p in (REPO_ROOT / "configs").glob("*.json")}
    entry_points = zipfile.ZipFile(wheel).read(wheel.name.split("-py3")[0] + ".dist-info/entry_points.txt")
    assert b"dogmflow = dogmflow.pipeline.cli:main" in entry_points


@pytest.mark.slow
def test_the_installed_wheel_runs_outside_the_source_tree(wheel: Path, tmp_path: Path) -> None:
    target = tmp_path / "site"
    cmd = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)]
    subprocess.run(cmd, check=True, capture_output=True)
    code = (
        "import dogmflow.pipeline.cli as c; from dogmflow.datasets.settings import config_path; "
        "print(c.__file__); print(config_path('paper')); c.main(['--help'])"
    )
    env = dict(os.environ, PYTHONPATH=str(target))
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, check=False
    )
    lines = out.stdout.splitlines()
    assert lines[0].startswith(str(target)) and lines[1].startswith(str(target)), out.stdout + out.stderr
    assert "usage: dogmflow" in out.stdout

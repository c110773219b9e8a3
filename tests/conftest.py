"""Shared pytest fixtures.

``shared/`` (design notes, real-data slices) lies beside the repository: ``<repo>/../shared``, in
CI (a fresh clone in some folder, shared/ next to it) as on a workstation. The environment
variable ``DOGMFLOW_SHARED`` is the fallback when it is not there.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The ``shared/`` folder; fails (does not skip) when it cannot be found."""
    candidates = [REPO_ROOT.parent / "shared"]
    if os.environ.get("DOGMFLOW_SHARED"):
        candidates.append(Path(os.environ["DOGMFLOW_SHARED"]))
    for path in candidates:
        if (path / "realdata").is_dir():
            return path
    pytest.fail(f"shared/ not found (looked in {[str(p) for p in candidates]}); set DOGMFLOW_SHARED")

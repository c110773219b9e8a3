"""Where a result came from: the code's commit and the inputs it read, recorded beside it."""

from __future__ import annotations

import os
import subprocess
from datetime import datetime, timezone


def code_version() -> str:
    """``git describe --always --dirty`` of the checkout if there is one, else the package version."""
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        return subprocess.run(
            ["git", "describe", "--always", "--dirty"],
            cwd=here,
            capture_output=True,
            text=True,
            check=True,
            timeout=5,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        from importlib.metadata import version

        return version("dogmflow")


def provenance(**inputs) -> dict:
    """``{"commit", "made_utc", **inputs}``: the code that made a result, when, and from what."""
    return {
        "commit": code_version(),
        "made_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        **inputs,
    }

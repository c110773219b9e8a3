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


def moving_car_samples(n: int, seed: int = 0):
    """Schema-valid samples with a known answer: a 4 x 2 m car driving +x at 2 m/s (1 m per 0.5 s
    step = 4 cells up the grid), a static wall, and a DOGM that agrees with both."""
    import numpy as np

    from dogmflow.datasets.shards import array_specs

    rng = np.random.default_rng(seed)
    out = {name: np.zeros((n,) + shape, dtype) for name, (shape, dtype) in array_specs().items()}
    for i in range(n):
        r0, c0 = 130 + int(rng.integers(-20, 20)), 100 + int(rng.integers(-40, 40))
        unk = np.full((240, 240), 0.2, np.float32)
        for slot in range(8):  # 3 past frames, 5 futures; the car is 16 x 8 cells
            r = r0 - 4 * (slot - 2)
            stat = np.zeros((240, 240), np.float32)
            stat[20:24, :] = 0.9  # the wall across the road ahead
            dyn = np.zeros((240, 240), np.float32)
            dyn[r : r + 16, c0 : c0 + 8] = 0.9
            if slot < 3:
                out["inputs"][i, slot, 0], out["inputs"][i, slot, 1], out["inputs"][i, slot, 2] = (
                    unk,
                    stat,
                    dyn,
                )
                out["inputs"][i, slot, 3, r : r + 16, c0 : c0 + 8] = 2.0  # vx, m/s
                out["inputs"][i, slot, 5, r : r + 16, c0 : c0 + 8] = 1.0  # S
                if slot == 2:
                    out["det"][i, :, r : r + 16, c0 : c0 + 8] = 1
                continue
            f = slot - 3
            out["fut_veh"][i, f, r : r + 16, c0 : c0 + 8] = 1
            out["fut_flow"][i, f, 0, r : r + 16, c0 : c0 + 8] = -1.0  # origin 1 m behind (-x)
            out["fut_ogm"][i, f] = np.stack([unk, stat, dyn])
        out["meta"][i] = (i, 1_000_000 * i, i)
    return out


@pytest.fixture(scope="session")
def forecast_store(tmp_path_factory) -> str:
    """A small sample store of moving-car scenes: 4 training and 2 validation samples."""
    from dogmflow.pipeline.shards import create_store, write_scene

    path = str(tmp_path_factory.mktemp("forecast") / "store.zarr")
    create_store(path, dataset="synthetic", config={"test": "moving car"})
    write_scene(path, "train", "scene-a", moving_car_samples(4, seed=0))
    write_scene(path, "val", "scene-b", moving_car_samples(2, seed=1))
    return path

"""Shared pytest fixtures.

The real-data slices the tests read (one nuScenes keyframe, one Woven Planet / Lyft sample's
tables) live in the repository, ``tests/data/realdata/``, with their README, provenance and
licence (CC BY-NC-SA 4.0): a bare clone runs every test.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs two test processes on the machine's two cores (pytest-xdist): one thread
    # each, or torch's and Numba's thread pools oversubscribe the cores. Set before either is imported.
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

#: The files started first, in this order (`make test` passes --no-loadscope-reorder, so that
#: pytest-xdist keeps it): the longest ones (seconds of one worker on the 2-core machine, warm),
#: so that two workers (`--dist loadfile`) finish together. Those that need the Numba kernels (N)
#: go to one worker and those that need only torch (T) to the other at first: on a fresh clone the
#: first worker compiles the kernels (about 80 s, then cached on disk for every later process)
#: while the second trains. The rest keep their order.
FIRST_FILES = [
    "test_online.py",  # N 90
    "test_model.py",  # T 63
    "test_baselines.py",  # T 32
    "test_evaluate.py",  # T 26
    "test_shards.py",  # N 85
    "test_run_command.py",  # N 40
    "test_dogm_filter.py",  # N 30
    "test_synthetic_world.py",  # N 23
    "test_model_gpu_check.py",  # T 21
]


def pytest_collection_modifyitems(config, items) -> None:
    rank = {name: i for i, name in enumerate(FIRST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


REPO_ROOT = Path(__file__).resolve().parents[1]
REALDATA = REPO_ROOT / "tests" / "data" / "realdata"


@pytest.fixture(scope="session")
def realdata_dir() -> Path:
    """``tests/data/realdata``: ``nuscenes-scene0061-kf0/`` and ``lyft-tables-1sample/``."""
    assert (REALDATA / "nuscenes-scene0061-kf0").is_dir(), f"real-data fixtures missing under {REALDATA}"
    return REALDATA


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
            unk_now = np.minimum(unk, 1.0 - stat - dyn)  # probabilities: the store verifies them
            if slot < 3:
                out["inputs"][i, slot, 0], out["inputs"][i, slot, 1], out["inputs"][i, slot, 2] = (
                    unk_now,
                    stat,
                    dyn,
                )
                out["inputs"][i, slot, 3, r : r + 16, c0 : c0 + 8] = 2.0  # vx, m/s
                out["inputs"][i, slot, 5, r : r + 16, c0 : c0 + 8] = 1.0  # S
                if slot == 2:
                    out["det"][i, :, r : r + 16, c0 : c0 + 8] = 1
                    out["det_dyn_class"][i, 0, r : r + 16, c0 : c0 + 8] = 1  # a moving vehicle
                continue
            f = slot - 3
            out["fut_veh"][i, f, r : r + 16, c0 : c0 + 8] = 1
            out["fut_veh_dyn"][i, f, r : r + 16, c0 : c0 + 8] = 1  # 2 m/s: dynamic
            out["fut_flow_valid"][i, f, r : r + 16, c0 : c0 + 8] = 1  # seen at every step
            out["fut_flow"][i, f, 0, r : r + 16, c0 : c0 + 8] = -1.0  # origin 1 m behind (-x)
            out["fut_ogm"][i, f] = np.stack([unk_now, stat, dyn])
        out["meta"][i] = (i, 1_000_000 * i, i)
    return out


@pytest.fixture(scope="session")
def forecast_store(tmp_path_factory) -> str:
    """A small sample store of moving-car scenes: 4 training and 2 validation samples."""
    from dogmflow.pipeline.sample_store import create_store, write_scene

    path = str(tmp_path_factory.mktemp("forecast") / "store.zarr")
    create_store(
        path,
        dataset="synthetic",
        config={"test": "moving car"},
        manifest={"train/scene-a": 4, "val/scene-b": 2},  # complete: readers accept it
    )
    write_scene(path, "train", "scene-a", moving_car_samples(4, seed=0))
    write_scene(path, "val", "scene-b", moving_car_samples(2, seed=1))
    return path


class Recording:
    """A Rerun recording read back with Rerun's own reader (``rerun.dataframe``), for assertions."""

    def __init__(self, path: str) -> None:
        import rerun.dataframe as rd

        self._recording = rd.load_recording(path)
        self.schema = self._recording.schema()

    @property
    def entities(self) -> set[str]:
        """Every entity path that holds a component, without the leading ``/``."""
        return {c.entity_path.lstrip("/") for c in self.schema.component_columns()}

    def components(self, entity: str) -> set[str]:
        """The component names of ``entity`` (e.g. ``'rerun.components.Position3D'``)."""
        return {c.component_name for c in self.schema.component_columns() if c.entity_path == "/" + entity}

    def column(self, entity: str, component: str, index: str = "frame") -> tuple[list, list]:
        """(index values, the component's rows: None where the entity was not logged at that time)."""
        view = self._recording.view(index=index, contents={"/" + entity: [component]})
        table = view.select().read_all()
        name = f"/{entity}:{component}"
        values = table.column(name).to_pylist() if name in table.schema.names else [None] * table.num_rows
        return [_index_value(v) for v in table.column(index).to_pylist()], values


def _index_value(v):
    import datetime

    if isinstance(v, datetime.datetime):  # a timestamp timeline reads back as a datetime: to microseconds
        return int(round(v.replace(tzinfo=datetime.timezone.utc).timestamp() * 1e6))
    return v


@pytest.fixture(scope="session")
def read_recording():
    """``read_recording(path) -> Recording``."""
    return Recording

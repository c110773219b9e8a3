"""Shared pytest fixtures, and the order in which ``make test`` starts the test files.

The tests mirror the source tree: ``tests/<package>/`` holds the tests of ``<package>/``
(``datasets``, ``dogm_filter``, ``lss_seg``, ``model``, ``pipeline``), one file per module or
subject, so that the tests of a module are found where the module is. What tests no single
package goes to ``tests/integration/``: the command line and the demo run end to end, bad input
through every stage, the config story, the GPU check script, and the repository's own rules
(packaging, import graph, layout, one owner per contract). A test file imports nothing from another
test file: fixtures that several folders use are here, helper functions and constants in
``tests/helpers.py``.

The test folders are not packages (no ``__init__.py``) and pytest imports in its default
``prepend`` mode, so a test file's module name is its basename: two test files may not share
one (pytest refuses to collect the second).

The real-data slices the tests read (one nuScenes keyframe, one Woven Planet / Lyft sample's
tables) live in the repository, ``tests/data/realdata/``, with their README, provenance and
licence (CC BY-NC-SA 4.0): a bare clone runs every test.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs two test processes on the machine's two cores (pytest-xdist): one thread
    # each, or torch's and Numba's thread pools oversubscribe the cores. Set before either is
    # imported (so helpers.py, which imports both, is imported inside the fixtures below).
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

TESTS = Path(__file__).resolve().parent
#: The files started first, in this order (paths under tests/; `make test` passes
#: --no-loadscope-reorder, so that pytest-xdist keeps it): the longest ones (seconds of one worker
#: on the 2-core machine, warm), so that two workers (`--dist loadfile`) finish together. Those that
#: need the Numba kernels (N) go to one worker and those that need only torch (T) to the other at
#: first: on a fresh clone the first worker waits for the kernels to compile (pytest_configure,
#: about 60 s, then cached on disk for every later process) while the second trains. The rest
#: keep their order.
FIRST_FILES = [
    "pipeline/test_online.py",  # N 90
    "model/test_model.py",  # T 63
    "model/test_baselines.py",  # T 32
    "model/test_evaluate.py",  # T 26
    "pipeline/test_shards.py",  # N 85
    "integration/test_run_command.py",  # N 40
    "dogm_filter/test_dogm_filter.py",  # N 30
    "datasets/test_synthetic_world.py",  # N 23
    "integration/test_model_gpu_check.py",  # T 21
]


#: Compiles every Numba kernel into the on-disk cache: a tiny world (the synthetic world's own
#: kernels), then ``dogm_filter.warmup.compile_kernels`` (the filter's). Run by the xdist controller
#: in a child process of its own (see pytest_configure).
WARM_NUMBA = """
import tempfile
from dogmflow.datasets.synthetic import SynthConfig, generate_world
from dogmflow.dogm_filter.warmup import compile_kernels
with tempfile.TemporaryDirectory() as tmp:
    generate_world(tmp, n_scenes=1, seed=0, cfg=SynthConfig.small(scene_duration_s=0.2), workers=1)
compile_kernels()
"""
#: The folders whose tests never run a Numba kernel: they need not wait for the warm-up.
NO_NUMBA = ("model", "lss_seg")
_WARM_PID, _WARM_MARK = "DOGMFLOW_TEST_WARMUP_PID", "DOGMFLOW_TEST_WARMUP_PENDING"


def _kernels_look_cached() -> bool:
    """Whether Numba would load every kernel file's kernels from its cache: an index of the file
    (``__pycache__/<file>.<kernel>-<line>.py311.nbi``: Numba's version, then the sha256 of the
    source it was compiled from, then the compiled versions) written by this Numba from the file
    as it is now. False on a fresh clone and after an edit; any doubt is False (the warm-up runs)."""
    import hashlib

    import numba

    root = TESTS.parent
    for source in (p for folder in ("datasets", "dogm_filter") for p in (root / folder).rglob("*.py")):
        text = source.read_bytes()
        if b"nb.njit(" not in text:
            continue
        fresh = (numba.__version__, hashlib.sha256(text).digest())
        if not any(
            _index_stamp(p) == fresh for p in (source.parent / "__pycache__").glob(f"{source.stem}.*.nbi")
        ):
            return False
    return True


def _index_stamp(path: Path) -> tuple | None:
    """(Numba's version, the source's sha256) that a Numba cache index records; None if unreadable."""
    import pickle

    try:
        with open(path, "rb") as f:
            version = pickle.load(f)
            return version, pickle.loads(f.read())[0]
    except Exception:  # another Numba's format, a partial write: not fresh
        return None


def pytest_configure(config) -> None:
    """Under pytest-xdist, the controller starts compiling the Numba kernels into their on-disk
    cache at once, in a child process, and the workers' tests that run kernels wait for it
    (pytest_runtest_setup): on a fresh clone every process that calls a kernel before it is
    cached compiles it again (about 60 s of a core each time), and several did, side by side:
    the two workers, a CLI subprocess, a stage's pool workers, Ray's workers. The tests that need
    only torch run meanwhile."""
    if os.environ.get("PYTEST_XDIST_WORKER") or not getattr(config.option, "numprocesses", None):
        return
    if _kernels_look_cached():  # the edit-test loop: no process to start
        return
    mark = Path(tempfile.mkdtemp(prefix="dogmflow-warm-")) / "pending"
    mark.touch()
    script = WARM_NUMBA + f"\nimport os\nos.remove({str(mark)!r})\n"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}  # a failure only costs time
    child = subprocess.Popen([sys.executable, "-c", script], **quiet)
    os.environ[_WARM_PID], os.environ[_WARM_MARK] = str(child.pid), str(mark)  # the workers inherit it
    config._dogmflow_warmup = (child, mark.parent)


def pytest_unconfigure(config) -> None:
    import shutil

    child, folder = getattr(config, "_dogmflow_warmup", (None, None))
    if child is not None:
        child.wait()
        shutil.rmtree(folder, ignore_errors=True)


#: The longest a test waits for the warm-up (it compiles what it calls itself after that).
WARM_UP_WAIT_S = 300.0


def _wait_for_the_warm_up() -> None:
    """Until the controller's warm-up has finished (its mark removed) or died (a zombie child
    of the controller still answers a signal: /proc tells its state)."""
    mark, pid = os.environ.pop(_WARM_MARK, None), os.environ.get(_WARM_PID, "")
    deadline = time.monotonic() + WARM_UP_WAIT_S
    while mark and os.path.exists(mark) and time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{int(pid)}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, ValueError, IndexError):  # no /proc, or gone without finishing
            return
        if state == "Z":
            return
        time.sleep(0.2)


def pytest_runtest_setup(item) -> None:
    folder = Path(item.path).parent.name
    if os.environ.get(_WARM_MARK) and folder not in NO_NUMBA:
        _wait_for_the_warm_up()


def pytest_collection_modifyitems(config, items) -> None:
    missing = [name for name in FIRST_FILES if not (TESTS / name).is_file()]
    if missing:  # a moved or renamed file would silently lose its place in the order
        raise pytest.UsageError(f"tests/conftest.py FIRST_FILES names no such file: {', '.join(missing)}")
    rank = {name: i for i, name in enumerate(FIRST_FILES)}

    def key(item) -> int:
        path = Path(item.path)
        name = path.relative_to(TESTS).as_posix() if TESTS in path.parents else path.name
        return rank.get(name, len(rank))

    items.sort(key=key)


@pytest.fixture(scope="session")
def realdata_dir() -> Path:
    """``tests/data/realdata``: ``nuscenes-scene0061-kf0/`` and ``lyft-tables-1sample/``."""
    from helpers import REALDATA

    assert (REALDATA / "nuscenes-scene0061-kf0").is_dir(), f"real-data fixtures missing under {REALDATA}"
    return REALDATA


#: The shared small world: ``SynthConfig.small()`` scenes of 6 s (61 sweeps, 13 keyframes each).
SMALL_WORLD_SCENES, SMALL_WORLD_SEED = 3, 11


@pytest.fixture(scope="session")
def small_world(tmp_path_factory) -> Path:
    """Three small synthetic scenes (``SynthConfig.small()``, seed 11, nuScenes format, version
    ``v1.0-synthetic``), written once for the whole run: under pytest-xdist the first worker to
    ask writes them into the run's shared temporary folder while the other waits on a file lock.
    Read only: a test that changes the world copies it first (``shutil.copytree``)."""
    from filelock import FileLock

    from dogmflow.datasets.synthetic import SynthConfig, generate_world

    shared = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = shared.parent  # every worker's base temp lies in the run's one folder
    world = shared / "small-world"
    with FileLock(str(shared / "small-world.lock")):
        if not (world / "synth_config.json").is_file():  # generate_world's last file
            generate_world(
                str(world),
                n_scenes=SMALL_WORLD_SCENES,
                seed=SMALL_WORLD_SEED,
                cfg=SynthConfig.small(),
                workers=1,
            )
    return world


@pytest.fixture(scope="session")
def forecast_store(tmp_path_factory) -> str:
    """A small sample store of moving-car scenes: 4 training and 2 validation samples."""
    from helpers import moving_car_samples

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

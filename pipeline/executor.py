"""The stage executor: a stage's scenes are independent units, run here or on Ray by worker
processes; a bad scene never stops the others, and each scene's output appears only when complete
(see :mod:`pipeline.stages.frames`, :mod:`pipeline.stages.shards`).

Hooks: ``on_result(result)`` is called in the calling process after each unit has finished (its
output published), in completion order. ``DOGMFLOW_KILL_AFTER_UNITS=N`` in the environment makes
the calling process SIGKILL itself right after the N-th unit has finished: a kill at a known point,
for the tests of resumption (no polling, no race with later units).

Backends:

- ``local``: a spawn-context process pool (spawn, not fork: a forked child of a process whose
  Numba threads ran dies), one thread per worker;
- ``ray``: one Ray task per scene, one CPU each, on the cluster at ``address`` (``"auto"``: the
  running one; ``None``: a local instance started here). Outputs go to a path every node sees.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import sys
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any

from tqdm import tqdm

log = logging.getLogger(__name__)
KILL_AFTER_ENV = "DOGMFLOW_KILL_AFTER_UNITS"


@dataclass(frozen=True)
class UnitResult:
    name: str
    ok: bool
    detail: str  # what it produced, or why it failed
    value: Any = None  # the job's return value


def _guarded(func: Callable, name: str, args: tuple) -> UnitResult:
    try:
        value = func(*args)
        return UnitResult(name, True, str(value), value)
    except Exception as exc:  # reported per unit; the others go on
        log.debug("%s failed:\n%s", name, traceback.format_exc())
        return UnitResult(name, False, f"{type(exc).__name__}: {exc}")


def _one_thread_per_worker() -> None:
    """N workers on N cores, not N x (Numba's, OpenCV's and torch's own threads). torch is not
    imported here (1.4 s a worker; the frames stage's float16 casts import it): it starts with
    OpenMP's thread count, which must be set before that import."""
    import cv2
    import numba

    numba.set_num_threads(1)
    cv2.setNumThreads(1)
    os.environ["OMP_NUM_THREADS"] = "1"
    if "torch" in sys.modules:  # a reused worker (Ray's) may hold it already
        sys.modules["torch"].set_num_threads(1)


def _die_with(parent_pid: int) -> None:
    """On Linux, have the kernel kill this worker when the stage's process dies (a ``kill -9``):
    an orphan would go on writing scenes beside the next run, which would take it for a second
    writer. Elsewhere a worker ends when it finds its pool gone."""
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL)
    if os.getppid() != parent_pid:  # it died before prctl took effect
        os._exit(1)


def _local_worker(parent_pid: int) -> None:
    """Initializer of the local pool's workers."""
    _die_with(parent_pid)
    _one_thread_per_worker()


def _ray_unit(func: Callable, name: str, args: tuple) -> UnitResult:
    _one_thread_per_worker()
    return _guarded(func, name, args)


def run_units(
    func: Callable,
    units: Sequence[tuple[str, tuple]],
    workers: int = 1,
    desc: str = "scenes",
    backend: str = "local",
    address: str | None = None,
    on_result: Callable[[UnitResult], None] | None = None,
) -> list[UnitResult]:
    """Run ``func(*args)`` for every ``(name, args)``; returns one result per unit, in input order.

    :param on_result: called with each result as soon as its unit has finished.
    """
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    results: dict[str, UnitResult] = {}
    kill_after = int(os.environ.get(KILL_AFTER_ENV, "0") or 0)

    def finished(result: UnitResult) -> None:
        results[result.name] = result
        bar.update()
        if on_result is not None:
            on_result(result)
        if kill_after and len(results) >= kill_after:
            log.warning("%s=%d: killing this process after unit %s", KILL_AFTER_ENV, kill_after, result.name)
            os.kill(os.getpid(), signal.SIGKILL)

    with tqdm(total=len(units), desc=desc, unit="scene") as bar:
        if backend == "ray":
            import ray

            started = not ray.is_initialized()
            if started:
                ray.init(
                    address=address,
                    num_cpus=None if address else workers,
                    include_dashboard=False,
                    log_to_driver=False,
                )
            try:
                remote = ray.remote(num_cpus=1, max_retries=0)(_ray_unit)
                pending = {remote.remote(func, name, args): name for name, args in units}
                while pending:
                    done, _ = ray.wait(list(pending), num_returns=1)
                    name = pending.pop(done[0])
                    try:
                        result = ray.get(done[0])
                    except Exception as exc:  # a worker died: that scene alone fails
                        result = UnitResult(name, False, f"{type(exc).__name__}: {exc}")
                    finished(result)
            finally:
                if started:
                    ray.shutdown()
        elif workers <= 1 or len(units) <= 1:
            for name, args in units:
                finished(_guarded(func, name, args))
        else:
            with ProcessPoolExecutor(
                max_workers=workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_local_worker,
                initargs=(os.getpid(),),
            ) as pool:
                futures = {pool.submit(_guarded, func, name, args): name for name, args in units}
                for future in as_completed(futures):
                    try:
                        result = future.result()
                    except Exception as exc:  # the worker process died (BrokenProcessPool): that unit fails
                        result = UnitResult(futures[future], False, f"{type(exc).__name__}: {exc}")
                    finished(result)
    for r in results.values():
        if not r.ok:
            log.warning("%s failed: %s", r.name, r.detail)
    return [results[name] for name, _ in units]

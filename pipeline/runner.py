"""The stage runner: scenes are independent units, run by worker processes; a bad scene never
stops the others, and each scene's output appears only when complete (see frames.py, shards.py).

Backends:

- ``local``: a spawn-context process pool (spawn, not fork: a forked child of a process whose
  Numba threads ran dies), one thread per worker;
- ``ray``: one Ray task per scene, one CPU each, on the cluster at ``address`` (``"auto"``: the
  running one; ``None``: a local instance started here). Outputs go to a path every node sees.
"""

from __future__ import annotations

import logging
import multiprocessing
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any

from tqdm import tqdm

log = logging.getLogger(__name__)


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
    """Worker initializer: N workers on N cores, not N x (Numba's and OpenCV's own threads)."""
    import cv2
    import numba

    numba.set_num_threads(1)
    cv2.setNumThreads(1)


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
) -> list[UnitResult]:
    """Run ``func(*args)`` for every ``(name, args)``; returns one result per unit, in input order."""
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    results: dict[str, UnitResult] = {}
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
                        results[name] = ray.get(done[0])
                    except Exception as exc:  # a worker died: that scene alone fails
                        results[name] = UnitResult(name, False, f"{type(exc).__name__}: {exc}")
                    bar.update()
            finally:
                if started:
                    ray.shutdown()
        elif workers <= 1 or len(units) <= 1:
            for name, args in units:
                results[name] = _guarded(func, name, args)
                bar.update()
        else:
            with ProcessPoolExecutor(
                max_workers=workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_one_thread_per_worker,
            ) as pool:
                futures = {pool.submit(_guarded, func, name, args): name for name, args in units}
                for future in as_completed(futures):
                    results[futures[future]] = future.result()
                    bar.update()
    for r in results.values():
        if not r.ok:
            log.warning("%s failed: %s", r.name, r.detail)
    return [results[name] for name, _ in units]

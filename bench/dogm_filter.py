"""Benchmark of the DOGM filter: Numba against the plain-NumPy reference, in one run.

The case: nuScenes-like sweeps of ~35 k points (the synthetic world's HDL-32E model,
34,688 rays), 1000 x 1000 cells at 0.1 m, 10^6 particles and 10^5 births per sweep.

Prints the per-step breakdown and, as its last line, one JSON object:

- ``ms_per_sweep``: median wall time of one whole cycle (measurement grid + filter), Numba,
  after warm-up; ``numpy_ms_per_sweep``: the same with the NumPy reference filter steps (the
  measurement grid is shared); ``speedup`` = numpy / numba;
- ``compile_s``: JIT compile time of every kernel, measured in a fresh process with an empty
  Numba cache (one cycle on a small grid); ``first_cycle_s``: the first full-size cycle's extra
  time here (cache load, first touch of memory, the 10^6 births of a fresh start);
- ``particle_speedup``: the same ratio over the particle steps alone (predict ... resample), the
  part the NumPy reference re-implements (measurement grid and states are shared code);
- ``peak_rss_mb``: peak resident memory after the Numba run (before the NumPy one);
- ``floor_ms``: bytes the cycle must move (per-particle and per-cell traffic of each step,
  counted below) over the machine's peak large-copy rate, measured here
  (:func:`memory_bandwidth_gbs`, ``bandwidth_gbs``);
- ``particles``, ``cells``, ``points``.

Usage: ``python bench/dogm_filter.py [--quick]`` (``--quick``: fewer sweeps, < 2 min).
"""

from __future__ import annotations

import argparse
import json
import mmap
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import numba as nb
import numpy as np

from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.datasets.synthetic import SynthConfig, generate_world
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.filter import DogmFilter
from dogmflow.dogm_filter.measurement import measurement_grid

# Bytes each step reads + writes, per particle and per cell (float32 state, float64 weights,
# int32 cells, starts, order and draws), counted from the kernels in dogm_filter/particles.py and states.py.
BYTES_PER_PARTICLE = {
    "predict": 16 + 8 + 1 + 16 + 8 + 1 + 4,  # state, w, age read and written; the cell written
    "sort": 4 + 4 + 4,  # the cell read twice (histogram, scatter); the order written
    "update": 4 + 8 + 4 + 8 + 8 + 8 + 1,  # order and w (sum), order, w (rewritten), v, age
    # the weights gathered (order, w) and written, summed, walked; the draw's index written; 25 B
    # read a copy (the index, order, state, age) and 25 written (state, age, weight)
    "resample": 4 + 8 + 8 + 8 + 8 + 4 + 25 + 25,
}
BYTES_PER_CELL = {
    "sort": 4 * 2 * 2 + 4,  # two chunks' int32 counts, counted then turned to offsets; starts
    "warp_free": 4 + 4,
    # z_occ, z_free, free_prev, starts; P, V, cov; rho_b; rho_p, fast, aged
    "update": 4 + 4 + 4 + 4 + 4 * 9 + 8 + 4 * 3,
    "states": 4 + 1 + 1 + 4 + 4 + 4,  # P[1] read, masks, labels, the m_occ copy
    "births": 8,
    "measurement": 4 * 4,
}


@nb.njit(parallel=True)
def _stream_copy(src, dst):  # pragma: no cover - compiled
    for i in nb.prange(src.shape[0]):
        dst[i] = src[i]


def memory_bandwidth_gbs() -> float:
    """The machine's peak large-copy rate (bytes read + written), GB/s: 256 MB arrays, the best of
    glibc's memcpy and a copy on the kernels' threads, median of 5 each.

    The buffers are mapped afresh, page-aligned, so the figure does not move with the allocator's
    state: from the heap blocks the filter keeps (``filter._keep_freed_memory``), the two arrays'
    offsets within a page differ by a few bytes, and memcpy then runs at a third of its speed (8
    against 25-29 GB/s here), which once made the floor three times too high.
    """
    n = 32 * 1024 * 1024
    src, dst = (np.frombuffer(mmap.mmap(-1, 8 * n), dtype=np.float64) for _ in range(2))
    src[:] = 1.0
    dst[:] = 0.0  # fault both in before timing
    rates = []
    for copy in (lambda: np.copyto(dst, src), lambda: _stream_copy(src, dst)):
        copy()  # compile, warm
        times = []
        for _ in range(5):
            start = time.perf_counter()
            copy()
            times.append(time.perf_counter() - start)
        rates.append(2 * src.nbytes / statistics.median(times) / 1e9)
    return max(rates)


COMPILE_PROBE = "from dogmflow.dogm_filter.warmup import compile_kernels; print(compile_kernels())"


def compile_seconds() -> float:
    """Seconds to compile every kernel, in a fresh interpreter with an empty Numba cache."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=root)
        out = subprocess.run(
            [sys.executable, "-c", COMPILE_PROBE], env=env, capture_output=True, text=True, check=True
        )
    return float(out.stdout.strip().splitlines()[-1])


def run(backend: str, frames, cfg: DogmConfig) -> tuple[list[float], dict[str, float]]:
    """Cycle times (s) of every frame, and the per-step seconds summed over all but the first."""
    flt = DogmFilter(cfg, backend=backend)
    times, meas = [], 0.0
    for i, frame in enumerate(frames):
        sweep = frame.load_lidar()
        start = time.perf_counter()
        z = measurement_grid(sweep, cfg)
        t_meas = time.perf_counter()
        flt.update(z.occ, z.free, frame.global_from_ego, frame.timestamp_us, z.top_surface, z.top_occ)
        times.append(time.perf_counter() - start)
        if i == 0:  # compile / first touch: reported apart
            flt.timings.clear()
        else:
            meas += t_meas - start
    breakdown = dict(measurement=meas, **flt.timings)
    return times, breakdown


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer sweeps (< 2 min)")
    args = parser.parse_args()
    n_numba, n_numpy = (8, 3) if args.quick else (30, 6)
    cfg = DogmConfig()
    with tempfile.TemporaryDirectory() as tmp:
        synth = SynthConfig(scene_duration_s=(n_numba + 1) / 10.0)
        generate_world(tmp, n_scenes=1, seed=0, cfg=synth, workers=1)
        frames = NuScenesAdapter(tmp, synth.version).load_scene("scene-0001").frames
        points = int(np.median([f.load_lidar().points.shape[1] for f in frames]))
        numba_times, numba_steps = run("numba", frames[: n_numba + 1], cfg)
        rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        numpy_times, numpy_steps = run("numpy", frames[: n_numpy + 1], cfg)
    compile_s = compile_seconds()

    steady = numba_times[1:]
    ms = 1e3 * statistics.median(steady)
    numpy_ms = 1e3 * statistics.median(numpy_times[1:])
    cells = cfg.rows * cfg.cols
    moved = cfg.n_particles * sum(BYTES_PER_PARTICLE.values()) + cells * sum(BYTES_PER_CELL.values())
    bandwidth = memory_bandwidth_gbs()
    print(f"{'step':>12} {'numba ms':>9} {'numpy ms':>9}   (mean per sweep after the first)")
    for step in numba_steps:
        print(
            f"{step:>12} {1e3 * numba_steps[step] / len(steady):9.1f} "
            f"{1e3 * numpy_steps.get(step, 0) / (len(numpy_times) - 1):9.1f}"
        )
    particle_steps = ("predict", "sort", "warp_free", "update", "births", "resample")
    particle_ratio = (sum(numpy_steps[k] for k in particle_steps) / (len(numpy_times) - 1)) / (
        sum(numba_steps[k] for k in particle_steps) / len(steady)
    )
    figures = {
        "ms_per_sweep": round(ms, 1),
        "numpy_ms_per_sweep": round(numpy_ms, 1),
        "speedup": round(numpy_ms / ms, 1),
        "particle_speedup": round(particle_ratio, 1),
        "compile_s": round(compile_s, 1),
        "first_cycle_s": round(numba_times[0] - statistics.median(steady), 2),
        "peak_rss_mb": round(rss_mb, 0),
        "floor_ms": round(1e3 * moved / (bandwidth * 1e9), 1),
        "bandwidth_gbs": round(bandwidth, 1),
        "particles": cfg.n_particles,
        "births": cfg.n_births,
        "cells": cells,
        "points": points,
        "sweeps": len(steady),
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()

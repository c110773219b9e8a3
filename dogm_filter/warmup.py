"""Compile the DOGM kernels into Numba's on-disk cache before the first scene needs them.

On a fresh install every process that calls a kernel before it is cached compiles it (about a
minute of one core for all of them); once cached, a process loads them in about half a second.
:func:`compile_kernels` runs one small filter cycle, which compiles the kernels a sweep calls: on
random returns, the same 46 kernels that two sweeps of the synthetic world compile. ``dogmflow
demo`` runs it in a process of its own while it writes the synthetic world;
``bench/dogm_filter.py`` times it with an empty cache.
"""

from __future__ import annotations

import time

import numpy as np

from dogmflow.datasets.records import LidarSweep

from .config import DogmConfig
from .filter import DogmFilter
from .measurement import measurement_grid


def compile_kernels() -> float:
    """Two cycles of the filter (measurement grid, particles, states) on a 64 x 64 grid with 2000
    particles, over 500 random returns in a 40 m cube.

    :return: seconds taken (the compile time where the cache was empty).
    """
    cfg = DogmConfig(rows=64, cols=64, n_particles=2000, n_births=200)
    rs = np.random.default_rng(0)
    sweep = LidarSweep(
        points=rs.uniform(-20, 20, (3, 500)).astype(np.float32),
        intensity=np.zeros(500, np.float32),
        origin=np.array([0.9, 0.0, 1.8]),
    )
    start = time.perf_counter()
    flt = DogmFilter(cfg)
    for k in range(2):
        z = measurement_grid(sweep, cfg)
        flt.update(z.occ, z.free, np.eye(4), 1 + k * 100_000, z.top_surface, z.top_occ)
    return time.perf_counter() - start

"""Polar coordinates about the sensor, the frame of the ground model and of the polar scan (Numba).

Angles run counter-clockwise from +x of the ego frame, in [0, 2 pi); sector (or beam) s spans
[s, s + 1) * 2 pi / n. Any finite or non-finite point is safe: nothing here forms an index.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def wrap_index(i, n):  # pragma: no cover - compiled
    """``i % n`` for -n <= i < 2 n (a neighbour of a sector or beam, the angle wrapping): Python's
    ``%`` on a run-time ``n`` compiles to an integer division, costly in the loops over
    neighbouring sectors and beams. (Kernels of other files that inline it are not recompiled
    when it changes.)"""
    return i + n if i < 0 else (i - n if i >= n else i)


@nb.njit(cache=True)
def polar_of(x, y, ox, oy, n_sec, dtheta):  # pragma: no cover - compiled
    """(fractional sector coordinate in [0, n_sec), range) of a point about (ox, oy)."""
    dx, dy = x - ox, y - oy
    theta = np.arctan2(dy, dx)
    if theta < 0.0:
        theta += 2.0 * np.pi
    return min(theta / dtheta, n_sec - 1e-9), np.sqrt(dx * dx + dy * dy)


@nb.njit(parallel=True, cache=True)
def polar_coords(x, y, ox, oy, n_sec):  # pragma: no cover - compiled
    """(fractional sector <np.float64: n> in [0, n_sec), range <np.float64: n>, metres) of the
    points x, y <np.float64: n> about (ox, oy), all in the ego frame."""
    n = x.shape[0]
    dtheta = 2.0 * np.pi / n_sec
    fs = np.empty(n)
    rng = np.empty(n)
    for i in nb.prange(n):
        fs[i], rng[i] = polar_of(x[i], y[i], ox, oy, n_sec, dtheta)
    return fs, rng

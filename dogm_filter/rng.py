"""A counter-based random generator shared by the Numba filter and its NumPy reference.

Draw ``i`` of stream ``s`` at sweep ``k`` is a pure function of (seed, k, s, i): splitmix64 of a
per-(seed, k, s) key plus ``i``. So the parallel Numba kernels need no per-thread state and stay
bit-identical whatever the thread count, and the NumPy reference reproduces every draw exactly
(integer arithmetic; the normals then agree to float rounding). Set-up costs nothing, however
many particles (the pitfall of per-particle RNG states).

The compiled twins live in :mod:`dogm_filter.particles`, beside the kernels that inline them:
Numba's on-disk cache only notices edits to a kernel's own file.
"""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TO_UNIT = 1.0 / 9007199254740992.0  # 2**-53
_SQRT3 = float(np.sqrt(3.0))

# Streams: one per use, so that adding a use never shifts the others. Process noise takes one
# stream per axis (near-normals), a Box-Muller pair two streams.
POS, VEL = 0, 2
BIRTH_X, BIRTH_Y, BIRTH_VEL = 8, 9, 10
BIRTH_OFFSET, RESAMPLE_OFFSET = 14, 15


def _splitmix_np(z: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        z = z + _GOLDEN
        z = (z ^ (z >> _S30)) * _M1
        z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def stream_key(seed: int, step: int, stream: int) -> np.uint64:
    """The key of one stream at one sweep; pass it to the kernels."""
    k = _splitmix_np(np.array([seed], dtype=np.uint64))
    k = _splitmix_np(k ^ np.array([step * 64 + stream], dtype=np.uint64))
    return np.uint64(k[0])


def uniform_np(key: np.uint64, index: np.ndarray) -> np.ndarray:
    """<np.float64: n> uniforms in [0, 1) for draw indices ``index``."""
    return (_splitmix_np(np.uint64(key) + index.astype(np.uint64)) >> _S11).astype(np.float64) * _TO_UNIT


def near_normal_np(key: np.uint64, index: np.ndarray) -> np.ndarray:
    """<np.float64: n> unit-variance near-normals: a sum of 4 uniforms (Irwin-Hall), centred and
    scaled. The four uniforms are the 16-bit lanes of one splitmix64 draw, each (lane + 0.5) /
    2^16: a quarter of the hashing of four draws (the predict step's largest cost), and steps of
    2.6e-5 sigma, far below any use. Tails stop at 3.46 sigma, which process noise does not miss;
    and unlike Box-Muller it needs no log and no trigonometry."""
    z = _splitmix_np(np.uint64(key) + index.astype(np.uint64))
    total = sum(((z >> np.uint64(16 * j)) & np.uint64(0xFFFF)).astype(np.float64) for j in range(4))
    return ((total + 2.0) * (1.0 / 65536.0) - 2.0) * _SQRT3


def normal_pair_np(key_a: np.uint64, key_b: np.uint64, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two independent <np.float64: n> standard normals (both halves of Box-Muller)."""
    radius = np.sqrt(-2.0 * np.log(1.0 - uniform_np(key_a, index)))
    angle = 2.0 * np.pi * uniform_np(key_b, index)
    return radius * np.cos(angle), radius * np.sin(angle)

"""float32 <-> float16 casts of large grids, bit for bit those of NumPy's ``astype``, 10-25x faster.

NumPy (1.26) converts half floats one element at a time, through a slow branch for values that
are subnormal in float16 (|x| < 6.1e-5), and a DOGM is full of them: the tiny masses of cells
far from any return. A keyframe's P (4 x 1000 x 1000) took about 70 ms each way. torch's CPU
cast is vectorised and rounds the same way (to nearest, ties to even; NaN stays NaN, overflow
goes to inf), which ``tests/datasets/test_half.py`` checks over every float16 value and the
float32 values around each rounding boundary.

The cast runs on torch's intra-op threads: a process that runs one worker per core keeps torch
at one thread (``pipeline.executor`` does for its workers).
"""

from __future__ import annotations

import numpy as np


def to_float16(values: np.ndarray) -> np.ndarray:
    """<np.float32: any> -> <np.float16: same shape>, as ``values.astype(np.float16)``."""
    import torch

    a = np.ascontiguousarray(values, dtype=np.float32)
    return torch.from_numpy(a).to(torch.float16).numpy()


def to_float32(values: np.ndarray) -> np.ndarray:
    """<any float: any> -> <np.float32: same shape>, as ``values.astype(np.float32)``: float16
    through torch (exact), any other dtype through NumPy (a float32 file is read as it is)."""
    if values.dtype != np.float16:
        return values.astype(np.float32)
    import torch

    return torch.from_numpy(np.ascontiguousarray(values)).to(torch.float32).numpy()

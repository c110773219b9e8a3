"""float32 <-> float16 casts of large grids, bit for bit those of NumPy's ``astype``, 4-25x faster.

NumPy (1.26) converts half floats one element at a time, through a slow branch for values that
are subnormal in float16 (|x| < 6.1e-5), and a DOGM is full of them: the tiny masses of cells
far from any return. A keyframe's P (4 x 1000 x 1000) took about 70 ms each way.

- Narrowing goes through torch's CPU cast, which is vectorised and rounds the same way (to
  nearest, ties to even; NaN stays NaN, overflow goes to inf). It runs on torch's intra-op
  threads: the pool workers start with ``OMP_NUM_THREADS=1`` (``pipeline.executor``).
- Widening is a look-up in the 65,536 float32 values NumPy gives the float16 bit patterns: exact
  by construction, and no torch import in a process that only reads (the shards' workers).

``tests/datasets/test_half.py`` checks both over every float16 value and the float32 values
around each rounding boundary.
"""

from __future__ import annotations

import numpy as np


def to_float16(values: np.ndarray) -> np.ndarray:
    """<np.float32: any> -> <np.float16: same shape>, as ``values.astype(np.float16)``."""
    import torch

    a = np.ascontiguousarray(values, dtype=np.float32)
    return torch.from_numpy(a).to(torch.float16).numpy()


#: The float32 value of every float16 bit pattern, as NumPy widens it.
_WIDE = np.arange(2**16, dtype=np.uint32).astype(np.uint16).view(np.float16).astype(np.float32)


def to_float32(values: np.ndarray) -> np.ndarray:
    """<any float: any> -> <np.float32: same shape>, as ``values.astype(np.float32)``: float16
    by look-up, any other dtype through NumPy (a float32 file is read as it is)."""
    if values.dtype != np.float16:
        return values.astype(np.float32)
    return _WIDE[np.ascontiguousarray(values).view(np.uint16)]

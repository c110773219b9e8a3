"""Backward flow on the BEV grid (docs/design.md): ``W_tau(p) = W_{tau-1}(p + flow_tau(p))``.

Flow is in metres, as (x, y) components of the grid's frame; it is converted to cells through
the :class:`~datasets.grid.GridSpec`, never by hand. This NumPy/OpenCV warp is the reference
that the model's differentiable ``grid_sample`` warp is checked against.
"""

from __future__ import annotations

import cv2
import numpy as np

from .grid import GridSpec


def backward_warp(previous: np.ndarray, flow: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Pull each cell's value from where its occupancy was one step earlier (bilinear, 0 outside).

    :param previous: <np.float32: H, W> grid at tau - 1.
    :param flow: <np.float32: 2, H, W> backward flow at tau, metres (x, y).
    :return: <np.float32: H, W> the warped grid at tau.
    """
    if previous.shape != grid.shape or flow.shape != (2,) + grid.shape:
        raise ValueError(
            f"expected grid {grid.shape} and flow {(2,) + grid.shape}, got {previous.shape} and {flow.shape}"
        )
    x, y = grid.cell_centres()
    r_src, c_src = grid.cell_from_metres(x + flow[0], y + flow[1])
    return cv2.remap(
        np.ascontiguousarray(previous, dtype=np.float32),
        c_src.astype(np.float32),
        r_src.astype(np.float32),
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.0,
    )

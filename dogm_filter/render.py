"""Pictures of a DOGM: R = unknown, G = dynamic, B = static, black = free, with velocity arrows.

Row 0 is the farthest ahead, as everywhere (datasets/grid.py): the ego drives up the picture.
"""

from __future__ import annotations

import cv2
import numpy as np

from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.pictures import GIF_SIDE, dogm_rgb, fit_side, write_gif  # noqa: F401 (re-exported)


def draw_dogm(
    P: np.ndarray,
    V: np.ndarray,
    grid: GridSpec,
    arrow_every_m: float = 2.0,
    arrow_s: float = 0.5,
    min_dyn: float = 0.3,
    title: str = "",
) -> np.ndarray:
    """RGB picture with an arrow per ``arrow_every_m`` block that is mostly dynamic.

    An arrow starts at the block's most dynamic cell and shows ``arrow_s`` seconds of its mean
    velocity ``V`` <np.float32: 2, H, W> (m/s, ego frame).
    :return: <np.uint8: H, W, 3> RGB.
    """
    image = dogm_rgb(P)
    step = max(1, int(round(arrow_every_m / grid.resolution)))
    dyn = P[2]
    H, W = grid.shape
    for r0 in range(0, H, step):
        for c0 in range(0, W, step):
            block = dyn[r0 : r0 + step, c0 : c0 + step]
            if block.max() < min_dyn:
                continue
            dr, dc = np.unravel_index(int(block.argmax()), block.shape)
            r, c = r0 + dr, c0 + dc
            x, y = grid.metres_from_cell(r, c)
            tip = np.array([[float(x) + arrow_s * V[0, r, c]], [float(y) + arrow_s * V[1, r, c]]])
            u, v = grid.pixel_from_metres(tip)[0]
            cv2.arrowedLine(
                image,
                (int(c), int(r)),
                (int(round(u)), int(round(v))),
                (255, 255, 255),
                1,
                cv2.LINE_AA,
                tipLength=0.3,
            )
    ego = np.round(grid.pixel_from_metres(np.array([[0.0], [0.0]]))[0]).astype(int)
    cv2.circle(image, tuple(int(v) for v in ego), 3, (255, 255, 0), -1)
    if title:
        cv2.putText(image, title, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return image

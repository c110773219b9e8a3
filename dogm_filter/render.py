"""Pictures of a DOGM: R = unknown, G = dynamic, B = static, black = free, with velocity arrows.

Row 0 is the farthest ahead, as everywhere (datasets/grid.py): the ego drives up the picture.
"""

from __future__ import annotations

import cv2
import numpy as np

from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.pictures import GIF_SIDE, block_peaks, dogm_rgb, fit_side, write_gif  # noqa: F401 (re-exported)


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
    rows, cols = block_peaks(P[2], max(1, int(round(arrow_every_m / grid.resolution))), min_dyn)
    x, y = grid.metres_from_cell(rows, cols)
    tips = grid.pixel_from_metres(np.stack([x + arrow_s * V[0, rows, cols], y + arrow_s * V[1, rows, cols]]))
    for r, c, (u, v) in zip(rows, cols, tips):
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

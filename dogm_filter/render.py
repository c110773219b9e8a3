"""Pictures of a DOGM: R = unknown, G = dynamic, B = static, black = free, with velocity arrows.

Row 0 is the farthest ahead, as everywhere (datasets/grid.py): the ego drives up the picture.
"""
from __future__ import annotations

import cv2
import numpy as np

from datasets.grid import GridSpec


def dogm_rgb(P: np.ndarray) -> np.ndarray:
    """<np.uint8: H, W, 3> RGB of P = [free, stat, dyn, unk] <np.float32: 4, H, W>."""
    rgb = np.stack([P[3], P[2], P[1]], axis=-1)
    return np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)


def draw_dogm(P: np.ndarray, V: np.ndarray, grid: GridSpec, arrow_every_m: float = 2.0, arrow_s: float = 0.5,
              min_dyn: float = 0.3, title: str = "") -> np.ndarray:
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
            block = dyn[r0:r0 + step, c0:c0 + step]
            if block.max() < min_dyn:
                continue
            dr, dc = np.unravel_index(int(block.argmax()), block.shape)
            r, c = r0 + dr, c0 + dc
            x, y = grid.metres_from_cell(r, c)
            tip = np.array([[float(x) + arrow_s * V[0, r, c]], [float(y) + arrow_s * V[1, r, c]]])
            u, v = grid.pixel_from_metres(tip)[0]
            cv2.arrowedLine(image, (int(c), int(r)), (int(round(u)), int(round(v))), (255, 255, 255), 1, cv2.LINE_AA, tipLength=0.3)
    ego = np.round(grid.pixel_from_metres(np.array([[0.0], [0.0]]))[0]).astype(int)
    cv2.circle(image, tuple(int(v) for v in ego), 3, (255, 255, 0), -1)
    if title:
        cv2.putText(image, title, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return image


#: Longer side of GIF frames, pixels.
GIF_SIDE = 500


def fit_side(image: np.ndarray, max_side: int) -> np.ndarray:
    """``image`` downscaled (area-averaged) so that its longer side is at most ``max_side``."""
    h, w = image.shape[:2]
    scale = min(1.0, max_side / max(h, w))
    if scale == 1.0:
        return image
    return cv2.resize(image, (int(round(w * scale)), int(round(h * scale))), interpolation=cv2.INTER_AREA)


def write_gif(path: str, frames_rgb: list[np.ndarray], fps: float = 10.0, max_side: int = GIF_SIDE) -> None:
    """An animated GIF of RGB frames, downscaled so that the longer side is ``max_side``."""
    from PIL import Image

    if not frames_rgb:
        raise ValueError("no frames for the GIF")
    images = [Image.fromarray(fit_side(f, max_side)) for f in frames_rgb]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0)

"""Picture helpers shared by every stage: the DOGM colour code and GIF writing.

DOGM as RGB (the paper's Fig. 2 and the project's convention): R = unknown, G = dynamic,
B = static, black = free. Arrays are RGB; convert to BGR only when handing them to cv2.imwrite.
"""

from __future__ import annotations

import cv2
import numpy as np


def dogm_rgb(P: np.ndarray) -> np.ndarray:
    """<np.uint8: H, W, 3> RGB of P = [free, stat, dyn, unk] <np.float32: 4, H, W>."""
    rgb = np.stack([P[3], P[2], P[1]], axis=-1)
    return np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)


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


def ogm_rgb(O: np.ndarray) -> np.ndarray:
    """<np.uint8: H, W, 3> RGB of O = [O_unk, O_stat, O_dyn] <np.float32: 3, H, W> (the model's order)."""
    rgb = np.stack([O[0], O[2], O[1]], axis=-1)
    return np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)

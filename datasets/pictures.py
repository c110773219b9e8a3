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


def block_peaks(weight: np.ndarray, step: int, min_weight: float) -> tuple[np.ndarray, np.ndarray]:
    """The cell of largest ``weight`` in each ``step`` x ``step`` block whose peak reaches ``min_weight``.

    Where the arrows of a velocity or flow field start: one per block keeps a picture readable at
    any grid resolution. A tie goes to the first cell in row-major order within its block.

    :param weight: <np.float: H, W>, e.g. P_dyn or the flow's length.
    :param step: block edge, cells (>= 1).
    :return: (rows <np.int64: k>, cols <np.int64: k>), blocks in row-major order.
    """
    if step < 1:
        raise ValueError(f"block step must be >= 1 cell, got {step}")
    H, W = weight.shape
    Hb, Wb = -(-H // step), -(-W // step)
    padded = np.full((Hb * step, Wb * step), -np.inf, np.float64)
    padded[:H, :W] = weight
    blocks = padded.reshape(Hb, step, Wb, step).transpose(0, 2, 1, 3).reshape(Hb, Wb, step * step)
    best = blocks.argmax(axis=2)
    keep = np.take_along_axis(blocks, best[..., None], axis=2)[..., 0] >= min_weight
    br, bc = np.nonzero(keep)
    dr, dc = np.divmod(best[br, bc], step)
    return (br * step + dr).astype(np.int64), (bc * step + dc).astype(np.int64)

"""Drivable-area rasters in the devkit's MapMask layout: row 0 is the largest y, 255 = drivable."""

from __future__ import annotations

import os

import cv2
import numpy as np

from .layout import WORLD_OFFSET

MAP_RESOLUTION = 0.1  # m/px, nuScenes' MapMask default


def write_drivable_map(out: str, rel: str, areas: list[tuple[np.ndarray, list[np.ndarray]]]) -> str:
    """Write ``out/rel``: the union of ``areas`` (exterior <np.float64: 2, k> and its holes, layout
    frame, metres) on the square world raster. Returns ``rel``."""
    side_px = int(round(2 * WORLD_OFFSET[0] / MAP_RESOLUTION))
    mask = np.zeros((side_px, side_px), dtype=np.uint8)

    def pixels(ring: np.ndarray) -> np.ndarray:
        x = (ring[0] + WORLD_OFFSET[0]) / MAP_RESOLUTION
        y = side_px - (ring[1] + WORLD_OFFSET[1]) / MAP_RESOLUTION
        return np.round(np.stack([x, y], axis=1)).astype(np.int32)

    for exterior, holes in areas:
        cv2.fillPoly(mask, [pixels(exterior)], 255)
        for hole in holes:
            cv2.fillPoly(mask, [pixels(hole)], 0)
    os.makedirs(os.path.dirname(os.path.join(out, rel)), exist_ok=True)
    cv2.imwrite(os.path.join(out, rel), mask)
    return rel

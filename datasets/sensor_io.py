"""Reading sensor files with errors that name the file and the scene.

The nuScenes and Woven Planet LiDAR format is the same: a headerless ``.pcd.bin`` / ``.bin`` of
float32 records ``(x, y, z, intensity, ring)`` in the LiDAR frame, metres.
"""

from __future__ import annotations

import logging
import os

import cv2
import numpy as np

from .errors import DatasetError

log = logging.getLogger(__name__)

#: float32 values per LiDAR point in nuScenes / Lyft ``.bin`` files.
POINT_DIMS = 5


def read_lidar_bin(path: str, scene: str | None = None, nonfinite: str = "drop") -> tuple[np.ndarray, int]:
    """Read a LiDAR sweep.

    :param path: the ``.pcd.bin`` / ``.bin`` file.
    :param scene: scene name, for error messages.
    :param nonfinite: what to do with points holding NaN or inf: ``"drop"`` them (counted and
        logged) or ``"raise"`` a :class:`DatasetError`.
    :return: (points <np.float32: 5, n> in the LiDAR frame (a transposed view of the file's rows),
        number of non-finite points dropped).
        An empty file is a valid empty sweep (n = 0).
    """
    if nonfinite not in ("drop", "raise"):
        raise ValueError(f"nonfinite must be 'drop' or 'raise', got {nonfinite!r}")
    if not os.path.isfile(path):
        raise DatasetError("LiDAR file is missing", path=path, scene=scene)
    size = os.path.getsize(path)
    record = 4 * POINT_DIMS
    if size % record:
        raise DatasetError(
            f"LiDAR file is truncated or not float32x{POINT_DIMS}: "
            f"{size} bytes is not a multiple of {record}",
            path=path,
            scene=scene,
        )
    points = np.fromfile(path, dtype=np.float32).reshape(-1, POINT_DIMS).T
    finite = np.isfinite(points).all(axis=0)
    n_bad = int(points.shape[1] - finite.sum())
    if n_bad:
        if nonfinite == "raise":
            raise DatasetError(
                f"{n_bad} of {points.shape[1]} LiDAR points hold NaN or inf", path=path, scene=scene
            )
        log.warning(
            "scene %r: %s: dropped %d of %d LiDAR points holding NaN or inf",
            scene,
            path,
            n_bad,
            points.shape[1],
        )
        points = points[:, finite]
    return points, n_bad


def read_image_rgb(path: str, scene: str | None = None) -> np.ndarray:
    """Read a camera image as <np.uint8: H, W, 3> RGB; a missing or undecodable file is a DatasetError."""
    if not os.path.isfile(path):
        raise DatasetError("camera image is missing", path=path, scene=scene)
    if path.lower().endswith((".jpg", ".jpeg")) and not _jpeg_complete(path):
        # OpenCV decodes a cut-off JPEG with only a console warning: grey rows, silently.
        raise DatasetError("camera image is truncated (no JPEG end-of-image marker)", path=path, scene=scene)
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError("camera image cannot be decoded (corrupt or not an image)", path=path, scene=scene)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _jpeg_complete(path: str) -> bool:
    """True if the file ends with JPEG's end-of-image marker (allowing trailing padding)."""
    with open(path, "rb") as f:
        f.seek(max(0, os.path.getsize(path) - 64))
        tail = f.read().rstrip(b"\x00\r\n ")
    return tail.endswith(b"\xff\xd9")

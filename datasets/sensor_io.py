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


#: Points farther than this from the sensor (metres) are no measurement: dropped and counted.
#: A real LiDAR reaches a few hundred metres; 1e37 m values come from corrupt files.
MAX_POINT_RANGE_M = 1e4

#: The most points a sweep file may hold. A 128-beam LiDAR gives about 260 000 a sweep; a larger
#: file (a sparse 2 GB one is 100 M points) is refused by its size, before any byte is read.
MAX_LIDAR_POINTS = 2_000_000

#: A sweep whose every point lies this close to the sensor (metres) is logged as degenerate.
ORIGIN_ATOL_M = 1e-3


def read_lidar_bin(
    path: str,
    scene: str | None = None,
    nonfinite: str = "drop",
    max_range_m: float = MAX_POINT_RANGE_M,
    max_points: int = MAX_LIDAR_POINTS,
) -> tuple[np.ndarray, int]:
    """Read a LiDAR sweep.

    :param path: the ``.pcd.bin`` / ``.bin`` file.
    :param scene: scene name, for error messages.
    :param nonfinite: what to do with points holding NaN or inf: ``"drop"`` them (counted and
        logged) or ``"raise"`` a :class:`DatasetError`.
    :param max_range_m: points farther than this from the sensor (Euclidean, metres) are
        dropped, counted and logged whatever ``nonfinite`` says: no kernel downstream then sees
        a coordinate that overflows an index.
    :param max_points: a file of more points than this is a :class:`DatasetError` (its size is
        checked before reading: the file is never read whole into memory).
    :return: (points <np.float32: 5, n> in the LiDAR frame, number of points dropped: non-finite
        or beyond ``max_range_m``). A 0-byte file is a valid empty sweep (n = 0), and a sweep
        whose points all sit at the sensor is kept; both are logged as a warning naming the file.
    """
    if nonfinite not in ("drop", "raise"):
        raise ValueError(f"nonfinite must be 'drop' or 'raise', got {nonfinite!r}")
    if not max_range_m > 0:
        raise ValueError(f"max_range_m must be > 0, got {max_range_m!r}")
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
    if size // record > max_points:
        raise DatasetError(
            f"LiDAR file holds {size // record} points ({size} bytes), more than the {max_points} a sweep "
            "may hold: not a sweep, or a corrupt one",
            path=path,
            scene=scene,
        )
    points = np.fromfile(path, dtype=np.float32).reshape(-1, POINT_DIMS).T
    n_read = points.shape[1]
    if n_read == 0:
        log.warning("scene %r: %s: the LiDAR file is empty (0 bytes): an empty sweep", scene, path)
        return points, 0
    finite = np.isfinite(points).all(axis=0)
    n_bad = int(n_read - finite.sum())
    if n_bad:
        if nonfinite == "raise":
            raise DatasetError(f"{n_bad} of {n_read} LiDAR points hold NaN or inf", path=path, scene=scene)
        log.warning(
            "scene %r: %s: dropped %d of %d LiDAR points holding NaN or inf", scene, path, n_bad, n_read
        )
    # float64: the squares of float32 coordinates near 3e38 overflow float32
    xyz = points[:3].astype(np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        dist = np.sqrt((xyz * xyz).sum(axis=0))
    near = finite & (dist <= max_range_m)
    n_far = int(finite.sum() - near.sum())
    if n_far:
        log.warning(
            "scene %r: %s: dropped %d of %d LiDAR points farther than %g m from the sensor",
            scene,
            path,
            n_far,
            n_read,
            max_range_m,
        )
    if n_bad or n_far:
        points = points[:, near]
    if points.shape[1] == 0:
        log.warning("scene %r: %s: no LiDAR point of %d is left: an empty sweep", scene, path, n_read)
    elif float(dist[near].max()) <= ORIGIN_ATOL_M:
        log.warning(
            "scene %r: %s: all %d LiDAR points lie at the sensor origin (within %g m): a degenerate sweep",
            scene,
            path,
            points.shape[1],
            ORIGIN_ATOL_M,
        )
    return points, n_bad + n_far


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

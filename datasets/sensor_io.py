"""Reading sensor files with errors that name the file and the scene.

The nuScenes and Woven Planet LiDAR format is the same: a headerless ``.pcd.bin`` / ``.bin`` of
float32 records ``(x, y, z, intensity, ring)`` in the LiDAR frame, metres.
"""

from __future__ import annotations

import logging
import os
import sys
import threading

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


#: The most pixels a camera image may have (nuScenes: 1.4 M, Woven Planet: 2.1 M); a larger one is
#: refused from its header, before it is decoded (a 30000 x 30000 JPEG decodes to 2.7 GB).
MAX_IMAGE_PIXELS = 50_000_000


def read_image_rgb(path: str, scene: str | None = None) -> np.ndarray:
    """Read a camera image as <np.uint8: H, W, 3> RGB.

    Its header is read first: an image past ``MAX_IMAGE_PIXELS`` is refused undecoded. A JPEG
    must end in its end-of-image marker, and decode without a libjpeg warning (a stream cut short
    and closed with the marker decodes to grey rows, with only a line on stderr). A missing,
    oversized, truncated or undecodable file is a :class:`DatasetError` naming it.
    """
    from PIL import Image, UnidentifiedImageError

    if not os.path.isfile(path):
        raise DatasetError("camera image is missing", path=path, scene=scene)
    try:
        with Image.open(path) as header:  # reads the header only
            kind, (width, height) = header.format, header.size
    except Image.DecompressionBombError as exc:  # PIL's own bound, far above ours
        raise DatasetError(
            f"camera image has more than the {MAX_IMAGE_PIXELS} pixels a camera may have ({exc})",
            path=path,
            scene=scene,
        ) from exc
    except (UnidentifiedImageError, OSError) as exc:
        raise DatasetError(
            f"camera image cannot be decoded (corrupt or not an image: {exc})", path=path, scene=scene
        ) from exc
    if width * height > MAX_IMAGE_PIXELS:
        raise DatasetError(
            f"camera image is {width} x {height}: more than the {MAX_IMAGE_PIXELS} pixels a camera may have",
            path=path,
            scene=scene,
        )
    if kind == "JPEG" and not _jpeg_complete(path):
        # OpenCV decodes a cut-off JPEG with only a console warning: grey rows, silently.
        raise DatasetError("camera image is truncated (no JPEG end-of-image marker)", path=path, scene=scene)
    if kind != "JPEG" and path.lower().endswith((".jpg", ".jpeg")):
        log.warning(
            "scene %r: %s: the camera image is a %s file, not the JPEG its name says", scene, path, kind
        )
    bgr, warning = _decode_catching_stderr(path)
    if bgr is None:
        raise DatasetError("camera image cannot be decoded (corrupt or not an image)", path=path, scene=scene)
    if kind == "JPEG" and "premature end" in warning.lower():  # libjpeg's word for a stream cut short
        raise DatasetError(f"camera image is corrupt: libjpeg says {warning!r}", path=path, scene=scene)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


_STDERR_LOCK = threading.Lock()


def _decode_catching_stderr(path: str) -> tuple[np.ndarray | None, str]:
    """``cv2.imread`` and what the decoder wrote to stderr meanwhile: libjpeg reports corrupt
    data there (file descriptor 2), not to Python."""
    import tempfile

    with _STDERR_LOCK, tempfile.TemporaryFile() as caught:  # one redirect of fd 2 at a time
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(caught.fileno(), 2)
        try:
            bgr = cv2.imread(path, cv2.IMREAD_COLOR)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        caught.seek(0)
        text = caught.read().decode(errors="replace").strip()
    if text and "premature end" not in text.lower():
        sys.stderr.write(text + "\n")  # what was not the decoder's: another thread's line, given back
    return bgr, text.splitlines()[0] if text else ""


def _jpeg_complete(path: str) -> bool:
    """True if the file ends with JPEG's end-of-image marker (allowing trailing padding)."""
    with open(path, "rb") as f:
        f.seek(max(0, os.path.getsize(path) - 64))
        tail = f.read().rstrip(b"\x00\r\n ")
    return tail.endswith(b"\xff\xd9")

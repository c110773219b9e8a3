"""Pinhole projection of ego-frame points into a :class:`~datasets.records.Camera`.

Points of a LiDAR frame live in the ego frame at the LiDAR's time; the camera fired at another
time, from another ego pose (tens of ms apart at up to ~15 m/s: decimetres). So the chain is
ego(t_lidar) -> global -> ego(t_cam) -> camera, never ego -> camera directly.
"""

from __future__ import annotations

import numpy as np

from . import geometry
from .records import Camera


def camera_from_ego(global_from_ego_lidar: np.ndarray, camera: Camera) -> np.ndarray:
    """<np.float64: 4, 4> map from the ego frame at the LiDAR's time to ``camera``'s frame.

    :param global_from_ego_lidar: <np.float64: 4, 4> the LiDAR frame's ego pose (pass the
        identity to project global-frame points).
    """
    return (
        geometry.invert(camera.ego_from_camera)
        @ geometry.invert(camera.global_from_ego)
        @ np.asarray(global_from_ego_lidar, dtype=np.float64)
    )


def project_points_to_camera(
    points_ego: np.ndarray,
    global_from_ego_lidar: np.ndarray,
    camera: Camera,
    min_depth: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project points into the image of ``camera``.

    :param points_ego: <np.float: 3, n> points in the ego frame of ``global_from_ego_lidar``, metres.
    :param global_from_ego_lidar: <np.float64: 4, 4> pose of that ego frame.
    :param camera: the target camera (intrinsics, mounting, its own ego pose, image size).
    :param min_depth: points at depth <= this (metres along the optical axis) are not ``inside``.
    :return: (uv <np.float64: 2, n> pixel coordinates (u = column, v = row; NaN for points at or
        behind the camera plane), depth <np.float64: n> metres along the optical axis,
        inside <np.bool_: n> depth > min_depth and 0 <= u < width and 0 <= v < height).
    """
    points_cam = geometry.transform_points(camera_from_ego(global_from_ego_lidar, camera), points_ego)
    depth = points_cam[2].copy()
    in_front = depth > 1e-9
    pix = camera.intrinsics @ points_cam
    uv = np.full((2, points_cam.shape[1]), np.nan)
    uv[:, in_front] = pix[:2, in_front] / pix[2, in_front]
    with np.errstate(invalid="ignore"):  # NaN comparisons are False, as wanted
        inside = (
            (depth > min_depth)
            & in_front
            & (uv[0] >= 0.0)
            & (uv[0] < camera.width)
            & (uv[1] >= 0.0)
            & (uv[1] < camera.height)
        )
    return uv, depth, inside

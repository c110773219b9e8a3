"""Rigid transforms. The one module that writes rotations: every other module calls these.

Conventions (docs/design.md):
- A transform is a 4x4 homogeneous float64 matrix named ``a_from_b``: it maps coordinates in
  frame b to frame a, ``p_a = a_from_b @ p_b``. Compose explicitly:
  ``ego_t_from_ego_s = invert(global_from_ego_t) @ global_from_ego_s``.
- Quaternions are w-first ``[w, x, y, z]`` (pyquaternion, nuScenes tables).
- Ego frame: x forward, y left, z up, metres. Yaw is about +z, counter-clockwise, radians.
- Point arrays are column-major like nuscenes-devkit: ``<np.float: 3, n>``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pyquaternion import Quaternion


def _check_transform(a_from_b: np.ndarray, name: str = "transform") -> np.ndarray:
    a_from_b = np.asarray(a_from_b, dtype=np.float64)
    if a_from_b.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 homogeneous matrix, got shape {a_from_b.shape}")
    return a_from_b


def transform_from_quaternion(rotation_wxyz: Sequence[float], translation: Sequence[float]) -> np.ndarray:
    """Build ``a_from_b`` from a nuScenes-style record.

    :param rotation_wxyz: <4> unit quaternion, w first (normalised here).
    :param translation: <3> translation of b's origin in frame a, metres.
    :return: <np.float64: 4, 4>.
    """
    if len(rotation_wxyz) != 4 or len(translation) != 3:
        raise ValueError(
            f"expected a 4-quaternion and a 3-translation, got {len(rotation_wxyz)} and {len(translation)}"
        )
    q = np.asarray(rotation_wxyz, dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"rotation quaternion must be finite and non-zero, got {list(q)}")
    a_from_b = np.eye(4)
    a_from_b[:3, :3] = Quaternion(q / norm).rotation_matrix
    a_from_b[:3, 3] = np.asarray(translation, dtype=np.float64)
    return a_from_b


def transform_from_yaw(yaw: float, translation: Sequence[float]) -> np.ndarray:
    """``a_from_b`` for a rotation about +z by ``yaw`` (rad) and a translation <2 or 3> (m)."""
    t = np.zeros(3)
    t[: len(translation)] = translation
    a_from_b = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    a_from_b[:2, :2] = [[c, -s], [s, c]]
    a_from_b[:3, 3] = t
    return a_from_b


def quaternion_from_yaw(yaw: float) -> list[float]:
    """Unit quaternion ``[w, x, y, z]`` of a rotation about +z by ``yaw`` radians."""
    return [float(np.cos(yaw / 2.0)), 0.0, 0.0, float(np.sin(yaw / 2.0))]


def quaternion_from_rotation(rotation: np.ndarray) -> list[float]:
    """Unit quaternion ``[w, x, y, z]`` of a 3x3 rotation (or the rotation part of a 4x4)."""
    rotation = np.asarray(rotation, dtype=np.float64)[:3, :3]
    q = Quaternion(matrix=rotation, atol=1e-6, rtol=1e-6)
    if q.w < 0:  # one canonical sign, so that tables are reproducible
        q = -q
    return [float(v) for v in q.elements]


def yaw_from_quaternion(rotation_wxyz: Sequence[float]) -> float:
    """Heading (rad, about +z) of the rotated x axis, as nuScenes' ``quaternion_yaw``."""
    return yaw_from_transform(transform_from_quaternion(rotation_wxyz, (0.0, 0.0, 0.0)))


def yaw_from_transform(a_from_b: np.ndarray) -> float:
    """Heading (rad) in frame a of frame b's x axis, projected onto a's xy plane."""
    a_from_b = _check_transform(a_from_b)
    return float(np.arctan2(a_from_b[1, 0], a_from_b[0, 0]))


def invert(a_from_b: np.ndarray) -> np.ndarray:
    """``b_from_a`` of a rigid ``a_from_b``, exact (transpose), not a general inverse."""
    a_from_b = _check_transform(a_from_b)
    b_from_a = np.eye(4)
    rot_t = a_from_b[:3, :3].T
    b_from_a[:3, :3] = rot_t
    b_from_a[:3, 3] = -rot_t @ a_from_b[:3, 3]
    return b_from_a


def transform_points(a_from_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map points from frame b to frame a.

    :param a_from_b: <np.float64: 4, 4>.
    :param points_b: <np.float: 3, n> (extra rows, e.g. intensity, are refused: slice first).
    :return: <3, n>, float32 for float32 input (the precision LiDAR sweeps are stored in),
        float64 otherwise. The arithmetic is float64 either way: a global pose's translation is
        thousands of metres, where float32 steps are 0.5 mm and more.
    """
    a_from_b = _check_transform(a_from_b)
    points_b = np.asarray(points_b)
    if points_b.ndim != 2 or points_b.shape[0] != 3:
        raise ValueError(f"points must be <3, n>, got shape {points_b.shape}")
    out = a_from_b[:3, :3] @ points_b + a_from_b[:3, 3:4]
    return out.astype(np.float32) if points_b.dtype == np.float32 else out


def rotate_vectors(a_from_b: np.ndarray, vectors_b: np.ndarray) -> np.ndarray:
    """Rotate free vectors (velocities, flows) from frame b to frame a; translation ignored.

    :param vectors_b: <np.float: 2, n> planar (x, y) vectors or <np.float: 3, n>.
    :return: the same shape, float64. Planar vectors use the yaw part of the rotation only.
    """
    a_from_b = _check_transform(a_from_b)
    vectors_b = np.asarray(vectors_b, dtype=np.float64)
    dim = vectors_b.shape[0]
    if vectors_b.ndim != 2 or dim not in (2, 3):
        raise ValueError(f"vectors must be <2, n> or <3, n>, got shape {vectors_b.shape}")
    if dim == 3:
        return a_from_b[:3, :3] @ vectors_b
    return se2_from_transform(a_from_b)[:2, :2] @ vectors_b


def se2_from_transform(a_from_b: np.ndarray) -> np.ndarray:
    """Planar part of a 3-D rigid transform: <np.float64: 3, 3> acting on (x, y, 1).

    Yaw comes from the rotated x axis, translation from the x, y of the translation; roll and
    pitch are dropped, which is what a BEV grid needs.
    """
    a_from_b = _check_transform(a_from_b)
    yaw = yaw_from_transform(a_from_b)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, a_from_b[0, 3]], [s, c, a_from_b[1, 3]], [0.0, 0.0, 1.0]])


def box_corners(center: Sequence[float], size_wlh: Sequence[float], yaw: float) -> np.ndarray:
    """The 4 BEV corners of a yawed box, counter-clockwise from front-left.

    :param center: <2 or 3> box centre, metres.
    :param size_wlh: nuScenes order (width along the box's y, length along its x, height).
    :return: <np.float64: 2, 4> corner x, y in the frame of ``center``.
    """
    w, l = float(size_wlh[0]), float(size_wlh[1])
    local = np.array([[l / 2, -l / 2, -l / 2, l / 2], [w / 2, w / 2, -w / 2, -w / 2]])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]]) @ local + np.asarray(center[:2], dtype=np.float64).reshape(2, 1)

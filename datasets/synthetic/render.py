"""Camera images of the synthetic world, drawn with OpenCV.

A painter's renderer: sky, the ground plane, ground patches (roads, sidewalks, paint), then the
boxes (buildings, walls, agents) from the farthest to the nearest. Polygons are clipped at the
camera's near plane before projection, so geometry behind or beside the camera never folds
into the image. Faces are shaded by their normal so that box edges read in the picture.
"""

from __future__ import annotations

import cv2
import numpy as np

from .. import geometry
from .layout import SceneLayout

_NEAR_M = 0.1
_SKY_BGR = (235, 206, 150)
_EARTH_BGR = (90, 125, 105)
_LIGHT = np.array([0.4, 0.3, 0.866])  # sun direction, layout frame


def _clip_near(poly_cam: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman against z >= near. <3, k> camera-frame polygon -> <3, k'>."""
    out = []
    k = poly_cam.shape[1]
    for i in range(k):
        a, b = poly_cam[:, i], poly_cam[:, (i + 1) % k]
        a_in, b_in = a[2] >= _NEAR_M, b[2] >= _NEAR_M
        if a_in:
            out.append(a)
        if a_in != b_in:
            s = (_NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out).T if out else np.zeros((3, 0))


def _fill(
    image: np.ndarray,
    poly_layout: np.ndarray,
    camera_from_layout: np.ndarray,
    K: np.ndarray,
    color,
    edge=None,
) -> None:
    poly = _clip_near(geometry.transform_points(camera_from_layout, poly_layout))
    if poly.shape[1] < 3:
        return
    uv = (K @ poly)[:2] / poly[2]
    pts = np.clip(np.round(uv.T * 16), -(2**26), 2**26).astype(np.int32)  # 4 bits of sub-pixel
    cv2.fillConvexPoly(image, pts, color, lineType=cv2.LINE_AA, shift=4)
    if edge is not None:
        cv2.polylines(image, [pts], True, edge, 1, lineType=cv2.LINE_AA, shift=4)


def _box_faces(cx, cy, cz, length, width, height, yaw):
    """Five faces (4 sides + top) as (<3, 4> corners, outward normal <3>), layout frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    fx, fy = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    center = np.array([cx, cy, cz])
    hl, hw, hh = length / 2, width / 2, height / 2
    faces = []
    for normal, half, u, hu, v, hv in (
        (fx, hl, fy, hw, np.array([0, 0, 1.0]), hh),
        (-fx, hl, -fy, hw, np.array([0, 0, 1.0]), hh),
        (fy, hw, -fx, hl, np.array([0, 0, 1.0]), hh),
        (-fy, hw, fx, hl, np.array([0, 0, 1.0]), hh),
        (np.array([0, 0, 1.0]), hh, fx, hl, fy, hw),
    ):
        mid = center + normal * half
        corners = np.stack(
            [mid + a * hu * u + b * hv * v for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))], axis=1
        )
        faces.append((corners, normal))
    return faces


def render_camera(
    layout: SceneLayout,
    boxes: np.ndarray,
    colors: list,
    layout_from_camera: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
    max_dist_m: float = 120.0,
) -> np.ndarray:
    """Draw one image.

    :param boxes: <np.float64: n, 7> (cx, cy, cz, length, width, height, yaw) of agents and solids
        at the camera's timestamp, layout frame.
    :param colors: BGR colour per box.
    :param layout_from_camera: <np.float64: 4, 4> camera pose.
    :param K: <np.float64: 3, 3> intrinsics for ``size``.
    :param size: (width, height) pixels.
    :return: <np.uint8: height, width, 3> BGR.
    """
    width, height = size
    image = np.empty((height, width, 3), dtype=np.uint8)
    image[:] = _SKY_BGR
    camera_from_layout = geometry.invert(layout_from_camera)
    cam = layout_from_camera[:3, 3]
    r = 400.0
    earth = np.array(
        [
            [cam[0] - r, cam[0] + r, cam[0] + r, cam[0] - r],
            [cam[1] - r, cam[1] - r, cam[1] + r, cam[1] + r],
            [0, 0, 0, 0.0],
        ]
    )
    _fill(image, earth, camera_from_layout, K, _EARTH_BGR)
    for patch in layout.ground:
        nearest = np.hypot(
            np.clip(cam[0], patch.polygon[0].min(), patch.polygon[0].max()) - cam[0],
            np.clip(cam[1], patch.polygon[1].min(), patch.polygon[1].max()) - cam[1],
        )
        if nearest < max_dist_m:
            poly = np.vstack([patch.polygon, np.zeros((1, patch.polygon.shape[1]))])
            _fill(image, poly, camera_from_layout, K, patch.color_bgr)

    # Boxes, farthest first; distance to the nearest point of each footprint.
    dist = []
    for b in boxes:
        c, s = np.cos(b[6]), np.sin(b[6])
        dx, dy = cam[0] - b[0], cam[1] - b[1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        dist.append(np.hypot(lx - np.clip(lx, -b[3] / 2, b[3] / 2), ly - np.clip(ly, -b[4] / 2, b[4] / 2)))
    for i in np.argsort(dist)[::-1]:
        if dist[i] > max_dist_m:
            continue
        base = np.asarray(colors[i], dtype=np.float64)
        for corners, normal in _box_faces(*boxes[i]):
            if normal @ (corners.mean(axis=1) - cam) >= 0:  # back face
                continue
            shade = 0.55 + 0.45 * max(0.0, float(normal @ _LIGHT))
            color = tuple(int(v) for v in np.clip(base * shade, 0, 255))
            _fill(image, corners, camera_from_layout, K, color, edge=tuple(int(v * 0.5) for v in color))
    return image

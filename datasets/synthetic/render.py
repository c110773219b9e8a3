"""Camera images of the synthetic world, drawn with OpenCV.

A painter's renderer: sky, the ground (earth, then the patches: roads, sidewalks, paint, cut into
small tiles lifted onto the terrain), then the boxes (buildings, walls, agents) from the farthest
to the nearest. Polygons are clipped at the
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
    _fill_camera(image, geometry.transform_points(camera_from_layout, poly_layout), K, color, edge)


def _fill_camera(image: np.ndarray, poly_camera: np.ndarray, K: np.ndarray, color, edge=None) -> None:
    """Fill a <3, k> camera-frame polygon (clipped at the near plane first)."""
    poly = poly_camera if poly_camera[2].min() >= _NEAR_M else _clip_near(poly_camera)
    if poly.shape[1] < 3:
        return
    uv = (K @ poly)[:2] / poly[2]
    pts = np.clip(np.round(uv.T * 16), -(2**26), 2**26).astype(np.int32)  # 4 bits of sub-pixel
    cv2.fillConvexPoly(image, pts, color, lineType=cv2.LINE_AA, shift=4)
    if edge is not None:
        cv2.polylines(image, [pts], True, edge, 1, lineType=cv2.LINE_AA, shift=4)


def _breaks(lo: float, hi: float, fine_half: float, fine: float, coarse: float) -> np.ndarray:
    """Cut points of [lo, hi]: every ``fine`` m inside |v| < fine_half, every ``coarse`` m outside."""
    inner = np.arange(-fine_half, fine_half + 1e-9, fine)
    outer = np.concatenate(
        [np.arange(-fine_half, lo - coarse, -coarse), np.arange(fine_half, hi + coarse, coarse)]
    )
    cuts = np.concatenate([[lo, hi], inner, outer])
    return np.unique(cuts[(cuts >= lo) & (cuts <= hi)])


def _tiles(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """<np.float64: k, 2, 4> the cells of the grid of cut points xs x ys, counter-clockwise."""
    a, b = np.meshgrid(np.arange(len(xs) - 1), np.arange(len(ys) - 1), indexing="ij")
    a, b = a.reshape(-1), b.reshape(-1)
    tx = np.stack([xs[a], xs[a + 1], xs[a + 1], xs[a]], axis=1)
    ty = np.stack([ys[b], ys[b], ys[b + 1], ys[b + 1]], axis=1)
    return np.stack([tx, ty], axis=1)


def _ground_tiles(layout: SceneLayout, cam_xy: np.ndarray, max_dist_m: float) -> tuple[np.ndarray, list]:
    """The ground near the camera as flat tiles lifted onto the terrain, in drawing order: earth,
    then the patches (sidewalks, roads, paint) in their order.

    The height is linear in x outside the vertical curve and linear in y off the crowned main
    road (:mod:`.terrain`), so tiles are fine (4 m x 3 m: the parabolas stay within a few mm of
    a flat tile) only where the ground curves, and long elsewhere.

    :return: (<np.float64: k, 3, 4> tile corners, layout frame; k BGR colours).
    """
    terrain = layout.terrain
    cx, cy = float(cam_xy[0]), float(cam_xy[1])
    lo_x, hi_x, lo_y, hi_y = cx - max_dist_m, cx + max_dist_m, cy - max_dist_m, cy + max_dist_m
    parts = [_tiles(np.linspace(lo_x, hi_x, 7), np.linspace(lo_y, hi_y, 7))]
    colors = [_EARTH_BGR] * len(parts[0])
    for patch in layout.ground:
        x0, x1 = max(patch.polygon[0].min(), lo_x), min(patch.polygon[0].max(), hi_x)
        y0, y1 = max(patch.polygon[1].min(), lo_y), min(patch.polygon[1].max(), hi_y)
        if x0 >= x1 or y0 >= y1:
            continue
        if (x1 - x0) * (y1 - y0) < 25.0:  # paint: one tile
            tiles = np.array([[[x0, x1, x1, x0], [y0, y0, y1, y1]]])
        else:
            tiles = _tiles(
                _breaks(x0, x1, terrain.curve_half_m, 4.0, 40.0),
                _breaks(y0, y1, terrain.main_half_m, 3.0, 1e9),
            )
        parts.append(tiles)
        colors += [patch.color_bgr] * len(tiles)
    xy = np.concatenate(parts, axis=0)
    # Heights taken a hair inside each tile, so that a tile on the road never takes the curb's.
    centre = xy.mean(axis=2, keepdims=True)
    probe = centre + (xy - centre) * 0.999
    z = terrain.height(probe[:, 0], probe[:, 1])
    return np.concatenate([xy, z[:, None]], axis=1), colors


_AB = ((-1, -1), (1, -1), (1, 1), (-1, 1))
#: Corner signs (face, corner, local axis) of a box's 4 sides and top, and their outward normals.
_FACE_SIGNS = np.array(
    [
        [(1, a, b) for a, b in _AB],
        [(-1, -a, b) for a, b in _AB],
        [(-a, 1, b) for a, b in _AB],
        [(a, -1, b) for a, b in _AB],
        [(a, b, 1) for a, b in _AB],
    ],
    dtype=np.float64,
)
_FACE_NORMALS = np.array([(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1)], dtype=np.float64)


def _box_faces(cx, cy, cz, length, width, height, yaw):
    """Five faces (4 sides + top) as (<3, 4> corners, outward normal <3>), layout frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    local = _FACE_SIGNS * np.array([length / 2, width / 2, height / 2])  # <5, 4, 3>
    corners = local @ rot.T + np.array([cx, cy, cz])
    normals = _FACE_NORMALS @ rot.T
    return [(corners[f].T, normals[f]) for f in range(5)]


_CORNER_SIGNS = np.array([(a, b, c) for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], dtype=np.float64)


def _in_view(boxes: np.ndarray, camera_from_layout: np.ndarray, K: np.ndarray, width: int) -> np.ndarray:
    """<np.bool_: n> False for a box wholly behind the camera, or wholly left or right of its view."""
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    local = _CORNER_SIGNS[None] * (boxes[:, None, 3:6] / 2)  # <n, 8, 3>
    x = boxes[:, None, 0] + c[:, None] * local[..., 0] - s[:, None] * local[..., 1]
    y = boxes[:, None, 1] + s[:, None] * local[..., 0] + c[:, None] * local[..., 1]
    z = boxes[:, None, 2] + local[..., 2]
    R, t = camera_from_layout[:3, :3], camera_from_layout[:3, 3]
    xc = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
    zc = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
    behind = (zc < _NEAR_M).all(axis=1)
    in_front = (zc >= _NEAR_M).all(axis=1)
    u = K[0, 0] * xc / np.maximum(zc, _NEAR_M) + K[0, 2]
    aside = in_front & ((u < 0).all(axis=1) | (u > width).all(axis=1))
    return ~behind & ~aside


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
    z_far = float(layout.terrain.height(cam[0], cam[1]))  # the far earth, beyond the tiles below
    earth = np.array(
        [
            [cam[0] - r, cam[0] + r, cam[0] + r, cam[0] - r],
            [cam[1] - r, cam[1] - r, cam[1] + r, cam[1] + r],
            [z_far] * 4,
        ]
    )
    _fill(image, earth, camera_from_layout, K, _EARTH_BGR)
    tiles, tile_colors = _ground_tiles(layout, cam[:2], max_dist_m)
    tiles_cam = np.einsum("ij,kjl->kil", camera_from_layout[:3, :3], tiles) + camera_from_layout[:3, 3:4]
    z = tiles_cam[:, 2]
    u = K[0, 0] * tiles_cam[:, 0] / np.maximum(z, _NEAR_M) + K[0, 2]
    in_front = (z >= _NEAR_M).all(axis=1)
    aside = in_front & (((u < 0).all(axis=1)) | ((u > width).all(axis=1)))  # wholly left or right
    for k in np.flatnonzero((z.max(axis=1) >= _NEAR_M) & ~aside):
        _fill_camera(image, tiles_cam[k], K, tile_colors[k])

    # Boxes, farthest first; distance to the nearest point of each footprint.
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    dx, dy = cam[0] - boxes[:, 0], cam[1] - boxes[:, 1]
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    dist = np.hypot(
        lx - np.clip(lx, -boxes[:, 3] / 2, boxes[:, 3] / 2),
        ly - np.clip(ly, -boxes[:, 4] / 2, boxes[:, 4] / 2),
    )
    visible = (dist <= max_dist_m) & _in_view(boxes, camera_from_layout, K, width)
    for i in np.argsort(dist)[::-1]:
        if not visible[i]:
            continue
        base = np.asarray(colors[i], dtype=np.float64)
        for corners, normal in _box_faces(*boxes[i]):
            if (
                normal @ (0.5 * (corners[:, 0] + corners[:, 2]) - cam) >= 0
            ):  # back face (centre: mid-diagonal)
                continue
            shade = 0.55 + 0.45 * max(0.0, float(normal @ _LIGHT))
            color = tuple(int(v) for v in np.clip(base * shade, 0, 255))
            _fill(image, corners, camera_from_layout, K, color, edge=tuple(int(v * 0.5) for v in color))
    return image

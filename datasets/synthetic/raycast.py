"""Ray casting for the synthetic LiDAR: rays against the ground plane z = 0 and upright boxes.

A Numba kernel, parallel over rays. Each ray returns its first hit (range and what it hit), and
for every box whether the ray passes through it at all, so that the writer can tell how much of
each box is visible (nuScenes' visibility levels) from the same rays.
"""

from __future__ import annotations

import numba as nb
import numpy as np

#: Hit id of the ground; boxes are 0 .. n_boxes-1; no return is -2.
GROUND = -1
NO_HIT = -2


@nb.njit(parallel=True, cache=True, fastmath=False)
def cast_rays(origin, directions, boxes, max_range):  # pragma: no cover - compiled
    """First hit of each ray.

    :param origin: <np.float64: 3> ray origin (any frame the boxes share).
    :param directions: <np.float64: n, 3> unit directions, same frame.
    :param boxes: <np.float64: m, 7> upright boxes (cx, cy, cz, length, width, height, yaw).
    :param max_range: rays hitting nothing nearer return NO_HIT.
    :return: (range <np.float64: n>, hit id <np.int64: n>, crossed <np.bool_: n, m>).
    """
    n = directions.shape[0]
    m = boxes.shape[0]
    ranges = np.full(n, np.inf)
    hits = np.full(n, NO_HIT, dtype=np.int64)
    crossed = np.zeros((n, m), dtype=np.bool_)
    cos_y = np.cos(boxes[:, 6])
    sin_y = np.sin(boxes[:, 6])
    for i in nb.prange(n):
        dx, dy, dz = directions[i, 0], directions[i, 1], directions[i, 2]
        best = max_range
        best_id = NO_HIT
        if dz < -1e-9:
            t = -origin[2] / dz
            if 0.0 < t < best:
                best = t
                best_id = GROUND
        for j in range(m):
            # Ray in the box frame (rotation by -yaw about z, about the box centre).
            ox = origin[0] - boxes[j, 0]
            oy = origin[1] - boxes[j, 1]
            oz = origin[2] - boxes[j, 2]
            c, s = cos_y[j], sin_y[j]
            lox, loy = c * ox + s * oy, -s * ox + c * oy
            ldx, ldy = c * dx + s * dy, -s * dx + c * dy
            t_near, t_far = -np.inf, np.inf
            ok = True
            for axis in range(3):
                if axis == 0:
                    o, d, half = lox, ldx, boxes[j, 3] / 2
                elif axis == 1:
                    o, d, half = loy, ldy, boxes[j, 4] / 2
                else:
                    o, d, half = oz, dz, boxes[j, 5] / 2
                if abs(d) < 1e-12:
                    if o < -half or o > half:
                        ok = False
                        break
                else:
                    t1 = (-half - o) / d
                    t2 = (half - o) / d
                    if t1 > t2:
                        t1, t2 = t2, t1
                    t_near = max(t_near, t1)
                    t_far = min(t_far, t2)
                    if t_near > t_far:
                        ok = False
                        break
            if not ok or t_far <= 0.0 or t_near > max_range:
                continue
            crossed[i, j] = True
            if 0.0 < t_near < best:
                best = t_near
                best_id = j
        if best_id != NO_HIT:
            ranges[i] = best
            hits[i] = best_id
    return ranges, hits, crossed


def beam_directions(elevations_deg: np.ndarray, n_azimuth: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions of a spinning LiDAR in its own frame.

    :return: (directions <np.float64: n_beams * n_azimuth, 3>, ring index <np.int64: same n>).
        Azimuth is measured from the sensor's x axis, counter-clockwise.
    """
    el = np.deg2rad(np.asarray(elevations_deg, dtype=np.float64))
    az = np.arange(n_azimuth) * (2 * np.pi / n_azimuth)
    el_g, az_g = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(el_g) * np.cos(az_g), np.cos(el_g) * np.sin(az_g), np.sin(el_g)], axis=-1)
    ring = np.repeat(np.arange(len(el)), n_azimuth)
    return d.reshape(-1, 3), ring

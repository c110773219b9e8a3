"""Ray casting for the synthetic LiDAR: rays against the ground (:mod:`.terrain`) and upright boxes.

A Numba kernel, parallel over rays. Each ray returns its first hit (range and what it hit), for
every box whether the ray passes through it at all, so that the writer can tell how much of
each box is visible (nuScenes' visibility levels) from the same rays, and, for a ray that hits
an agent, whether it passed over another box first (the truth of "seen over an obstacle").
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .terrain import ray_ground

#: Hit id of the ground; boxes are 0 .. n_boxes-1; no return is -2.
GROUND = -1
NO_HIT = -2


@nb.njit(parallel=True, cache=True, fastmath=False)
def cast_rays(origin, directions, boxes, max_range, terrain, n_agents):  # pragma: no cover - compiled
    """First hit of each ray, and whether it passed over a box before hitting an agent.

    :param origin: <np.float64: 3> ray origin (any frame the boxes share).
    :param directions: <np.float64: n, 3> unit directions, same frame.
    :param boxes: <np.float64: m, 7> upright boxes (cx, cy, cz, length, width, height, yaw);
        the first ``n_agents`` are agents.
    :param max_range: rays hitting nothing nearer return NO_HIT.
    :param terrain: <np.float64: 8> :meth:`.terrain.Terrain.params` of the ground.
    :return: (range <np.float64: n>, hit id <np.int64: n>, crossed <np.bool_: n, m>,
        over <np.bool_: n>): ``over[i]`` when ray i hit an agent after its path crossed the
        footprint of another box above that box (seen over a parked car, a hedge, a wall).
    """
    n = directions.shape[0]
    m = boxes.shape[0]
    ranges = np.full(n, np.inf)
    hits = np.full(n, NO_HIT, dtype=np.int64)
    crossed = np.zeros((n, m), dtype=np.bool_)
    over = np.zeros(n, dtype=np.bool_)
    cos_y = np.cos(boxes[:, 6])
    sin_y = np.sin(boxes[:, 6])
    # Bounding circles of the footprints: a ray whose 2-D line passes wide of one skips the slab test.
    rel_x = boxes[:, 0] - origin[0]
    rel_y = boxes[:, 1] - origin[1]
    radius2 = (boxes[:, 3] ** 2 + boxes[:, 4] ** 2) / 4.0
    for i in nb.prange(n):
        dx, dy, dz = directions[i, 0], directions[i, 1], directions[i, 2]
        dxy2 = dx * dx + dy * dy
        best = max_range
        best_id = NO_HIT
        t = ray_ground(origin[0], origin[1], origin[2], dx, dy, dz, terrain, max_range)
        if 0.0 < t < best:
            best = t
            best_id = GROUND
        for j in range(m):
            if _wide_of(rel_x[j], rel_y[j], radius2[j], dx, dy, dxy2):
                continue
            t_near, t_far, ok = _slab(origin, dx, dy, dz, boxes, cos_y[j], sin_y[j], j, 3)
            if not ok or t_far <= 0.0 or t_near > max_range:
                continue
            crossed[i, j] = True
            if 0.0 < t_near < best:
                best = t_near
                best_id = j
        if best_id != NO_HIT:
            ranges[i] = best
            hits[i] = best_id
        if 0 <= best_id < n_agents:
            # Passed over another box: the ray's path crosses its footprint before the hit, and
            # the hit is the first thing the ray met (boxes stand on the ground: a pass above).
            for j in range(m):
                if j == best_id or _wide_of(rel_x[j], rel_y[j], radius2[j], dx, dy, dxy2):
                    continue
                t_near, t_far, ok = _slab(origin, dx, dy, dz, boxes, cos_y[j], sin_y[j], j, 2)
                if ok and t_far > 0.0 and t_near < best:
                    over[i] = True
                    break
    return ranges, hits, crossed, over


@nb.njit(cache=True, inline="always")
def _wide_of(bx, by, r2, dx, dy, dxy2):  # pragma: no cover - compiled
    """True when the ray's 2-D half-line misses the circle of radius^2 ``r2`` at (bx, by) from the origin."""
    cross = bx * dy - by * dx
    if cross * cross > r2 * dxy2:
        return True
    # behind the origin and not around it
    return bx * dx + by * dy < 0.0 and bx * bx + by * by > r2


@nb.njit(cache=True, inline="always")
def _slab(origin, dx, dy, dz, boxes, c, s, j, n_axes):  # pragma: no cover - compiled
    """(t_near, t_far, ok) of the ray against box j: its footprint only (n_axes = 2) or its volume (3)."""
    ox = origin[0] - boxes[j, 0]
    oy = origin[1] - boxes[j, 1]
    oz = origin[2] - boxes[j, 2]
    lox, loy = c * ox + s * oy, -s * ox + c * oy
    ldx, ldy = c * dx + s * dy, -s * dx + c * dy
    t_near, t_far = -np.inf, np.inf
    for axis in range(n_axes):
        if axis == 0:
            o, d, half = lox, ldx, boxes[j, 3] / 2
        elif axis == 1:
            o, d, half = loy, ldy, boxes[j, 4] / 2
        else:
            o, d, half = oz, dz, boxes[j, 5] / 2
        if abs(d) < 1e-12:
            if o < -half or o > half:
                return t_near, t_far, False
        else:
            t1 = (-half - o) / d
            t2 = (half - o) / d
            if t1 > t2:
                t1, t2 = t2, t1
            t_near = max(t_near, t1)
            t_far = min(t_far, t2)
            if t_near > t_far:
                return t_near, t_far, False
    return t_near, t_far, True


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

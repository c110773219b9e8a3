"""The LiDAR inverse sensor model: one sweep -> measurement grid (m_occ, m_free) on cfg.grid.

Pipeline (docs/dogm-filter.md, "The measurement grid"):

1. :func:`~dogm_filter.ground.classify_returns` splits the sweep into obstacle returns (between
   ``obstacle_min_height_m`` and ``obstacle_max_height_m`` above the local ground) and ground
   returns; the ego's own returns are neither.
2. A polar scan centred on the *sensor* origin (x, y), ``beam_angle_deg`` x ``range_bin_m`` up
   to ``max_range_m``. Per beam: the first obstacle ``r0`` is the nearest obstacle return; free
   mass ``p_free`` runs from the sensor to ``r0 - 2 range_sigma_m`` (sub-bin exact at its end);
   occupied mass is a Gaussian in range (``range_sigma_m``, peak ``p_occupied``) around every
   obstacle return within ``obstacle_depth_m`` behind ``r0``, so an object's depth shows;
   behind that it is unknown. A beam without obstacles is free up to its farthest ground return
   (the road seen there proves the beam clear) and unknown beyond. The sensor fires at its own
   azimuth step (HDL-32E ~0.33 deg), coarser than the 0.25 deg beams, so a beam may hold no
   return or only some rings': each return counts for every beam within
   ``return_spread_deg`` of its own (set it to about half the sensor's azimuth step). Obstacles
   widen by that angle (4 mm per metre of range at 0.25 deg), never narrow.
3. Polar -> Cartesian by bilinear interpolation in (angle, range) at every cell centre, not by
   nearest point, which aliases at long range. The taps and weights of every cell are cached per
   (grid, scan size, sensor origin); the lookup is a fused Numba kernel that also clamps, and
   skips cells past every beam's last mass without reading the scan: on 2 cores about twice as
   fast as ``cv2.remap`` plus a clamping pass. Past ``max_range_m`` the zero column fades the
   masses to unknown over one bin.
4. Cells inside the ego box are set unknown: the sensor cannot see the road under the car, and
   the ego must not appear as occupied (docs/design.md: the ego is never a vehicle cell), nor as
   measured free. Masses are clamped to ``[mass_eps, 1 - mass_eps]`` with
   ``m_occ + m_free <= 1 - mass_eps``, so that the filter's conflict K never reaches 1.

Unknown is ``1 - m_occ - m_free`` (both at ``mass_eps``: "nothing measured").
"""

from __future__ import annotations

from functools import lru_cache

import numba as nb
import numpy as np

from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.records import LidarSweep

from .config import DogmConfig
from .ground import classify_returns


# ---------------------------------------------------------------------------------------------
# polar scan (Numba)
# ---------------------------------------------------------------------------------------------
@nb.njit(cache=True)
def _beam_of(x, y, ox, oy, n_beams, dtheta):  # pragma: no cover - compiled
    """(beam index, planar range from the sensor) of one point. (Its twin ground.polar_of is not
    imported: Numba's cache would not notice an edit to it from this file.)"""
    dx, dy = x - ox, y - oy
    theta = np.arctan2(dy, dx)
    if theta < 0.0:
        theta += 2.0 * np.pi
    return min(int(theta / dtheta), n_beams - 1), np.sqrt(dx * dx + dy * dy)


@nb.njit(parallel=True, cache=True)
def _fill_scan(
    scan, points, obstacle, ground, ox, oy, dr, max_range, sigma, depth, p_occ, p_free, spread
):  # pragma: no cover - compiled
    """Write the polar measurement image into ``scan`` (zeros on entry, see :func:`polar_scan`).

    :param scan: <np.float32: n_beams + 2, n_range + 2, 2> (occupied, free); row 1 + j is beam j,
        column 1 + k range bin k; rows 0 and n_beams + 1 repeat the last and the first beam (the
        angle wraps), columns 0 and n_range + 1 stay 0 (unknown at the sensor and past max range).
    :param points: <np.float32: 3, n> ego frame; ``obstacle``, ``ground`` <np.bool_: n>.
    :param spread: a return counts for the beams j - spread .. j + spread around its own.
    :return: <np.int32: n_beams + 2> per row the last column holding mass (-1: none), which
        lets the Cartesian lookup skip the unknown majority of cells without reading the scan.
    """
    n_beams = scan.shape[0] - 2
    n_range = scan.shape[1] - 2
    dtheta = 2.0 * np.pi / n_beams
    n = points.shape[1]
    beam = np.full(n, -1, dtype=np.int64)
    rng = np.zeros(n)
    r_first = np.full(n_beams, np.inf)  # nearest obstacle return per beam
    r_ground = np.full(n_beams, -1.0)  # farthest ground return per beam
    for i in range(n):
        if not (obstacle[i] or ground[i]):
            continue
        j, r = _beam_of(points[0, i], points[1, i], ox, oy, n_beams, dtheta)
        if not (r < max_range):  # also drops NaN
            continue
        beam[i], rng[i] = j, r
        for dj in range(-spread, spread + 1):
            jj = (j + dj) % n_beams
            if obstacle[i]:
                r_first[jj] = min(r_first[jj], r)
            else:
                r_ground[jj] = max(r_ground[jj], r)

    # free mass, beams independent -> parallel; the end of the free run is sub-bin exact
    free_end = np.full(n_beams, -1.0)
    for j in nb.prange(n_beams):
        if r_first[j] < np.inf:
            end = r_first[j] - 2.0 * sigma  # up to the first obstacle
        elif r_ground[j] >= 0.0:
            end = r_ground[j]  # the road seen this far proves the beam clear
        else:
            continue  # no return: unknown
        end = min(end, max_range)
        free_end[j] = end
        for k in range(n_range):
            cover = (end - k * dr) / dr  # share of bin k in front of the free end
            if cover <= 0.0:
                break
            scan[j + 1, k + 1, 1] = p_free * min(cover, 1.0)

    # occupied mass: a Gaussian in range at every obstacle return near its beam's first one
    reach = int(np.ceil(3.0 * sigma / dr))
    inv2s2 = 0.5 / (sigma * sigma)
    for i in range(n):
        if beam[i] < 0 or not obstacle[i]:
            continue
        kc = int(rng[i] / dr)
        for dj in range(-spread, spread + 1):
            j = (beam[i] + dj) % n_beams
            if rng[i] > r_first[j] + depth:
                continue
            for k in range(max(kc - reach, 0), min(kc + reach + 1, n_range)):
                d = (k + 0.5) * dr - rng[i]
                v = p_occ * np.exp(-d * d * inv2s2)
                if v > scan[j + 1, k + 1, 0]:
                    scan[j + 1, k + 1, 0] = v

    # last column with mass per row: free ends at `free_end`, occupied mass 3 sigma past the returns
    last = np.full(n_beams + 2, -1, dtype=np.int32)
    for j in range(n_beams):
        far = free_end[j]
        if r_first[j] < np.inf:
            far = max(far, r_first[j] + depth + 3.0 * sigma)
        if far >= 0.0:
            last[j + 1] = min(int(far / dr) + 2, n_range + 1)
    # wrap-around padding
    scan[0] = scan[n_beams]
    scan[n_beams + 1] = scan[1]
    last[0] = last[n_beams]
    last[n_beams + 1] = last[1]
    return last


@nb.njit(parallel=True, cache=True, fastmath=True)
def _to_grid(scan, last, row, col, w_col, w_row, eps):  # pragma: no cover - compiled
    """Bilinear lookup of the polar scan at every cell, clamped; fused so the grid is written once.

    :param row, col: <np.int16: H, W> the scan tap (row, column) at or below each cell centre's
        (angle, range); row -1: the cell is unknown (ego box, beyond the scan).
    :param w_col, w_row: <np.uint8: H, W> fractional offsets to the next tap, in 1/256.
    :return: (m_occ, m_free) <np.float32: H, W> in [eps, 1 - eps], m_occ + m_free <= 1 - eps.
    """
    h, w = row.shape
    ncol = scan.shape[1]
    flat = scan.reshape(-1)
    occ = np.empty((h, w), dtype=np.float32)
    free = np.empty((h, w), dtype=np.float32)
    e = np.float32(eps)
    hi = np.float32(1.0 - eps)
    step = np.float32(1.0 / 256.0)
    for r in nb.prange(h):
        for c in range(w):
            j = np.int64(row[r, c])
            o, f = e, e
            if j >= 0:
                k = np.int64(col[r, c])
                if k <= last[j] or k <= last[j + 1]:  # else all four taps are 0: unknown
                    a = np.float32(w_col[r, c]) * step
                    b = np.float32(w_row[r, c]) * step
                    p = 2 * (j * ncol + k)
                    q = p + 2 * ncol
                    w00, w01, w10, w11 = (1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b
                    o = w00 * flat[p] + w01 * flat[p + 2] + w10 * flat[q] + w11 * flat[q + 2]
                    f = w00 * flat[p + 1] + w01 * flat[p + 3] + w10 * flat[q + 1] + w11 * flat[q + 3]
                    o = min(max(o, e), hi)
                    f = min(max(f, e), hi)
                    s = o + f
                    if s > hi:  # keep both >= eps and their sum <= 1 - eps
                        scale = (hi - 2 * e) / (s - 2 * e)
                        o = e + (o - e) * scale
                        f = e + (f - e) * scale
            occ[r, c] = o
            free[r, c] = f
    return occ, free


# ---------------------------------------------------------------------------------------------
# polar -> Cartesian lookup tables (cached: the grid, config and LiDAR mounting rarely change)
# ---------------------------------------------------------------------------------------------
@lru_cache(maxsize=8)
def _lookup_tables(
    grid: GridSpec,
    n_beams: int,
    n_range: int,
    dr: float,
    ox: float,
    oy: float,
    ego_x: tuple[float, float],
    ego_y: tuple[float, float],
):
    """Per cell the scan tap and bilinear weights of its centre's polar coordinates about the
    sensor (see :func:`_to_grid`); cells in the ego box or past the scan get row -1."""
    x, y = grid.cell_centres()
    dx, dy = x - ox, y - oy
    theta = np.mod(np.arctan2(dy, dx), 2.0 * np.pi)
    # beam j's centre angle (j + 0.5) dtheta sits in row j + 1, bin k's centre (k + 0.5) dr in column k + 1
    v = theta / (2.0 * np.pi / n_beams) + 0.5
    u = np.hypot(dx, dy) / dr + 0.5
    v0, u0 = np.floor(v), np.floor(u)
    wv, wu = np.round((v - v0) * 256.0), np.round((u - u0) * 256.0)
    v0, wv = v0 + (wv == 256), np.where(wv == 256, 0, wv)  # a weight rounded to 1: the next tap
    v0 = np.where(v0 == n_beams + 1, 1, v0)  # row n_beams + 1 repeats row 1 (the angle wraps)
    u0, wu = u0 + (wu == 256), np.where(wu == 256, 0, wu)
    ego = (x >= ego_x[0]) & (x <= ego_x[1]) & (y >= ego_y[0]) & (y <= ego_y[1])
    unknown = ego | (u0 > n_range)  # past the last bin and its zero column
    row = np.where(unknown, -1, v0).astype(np.int16)
    col = np.where(unknown, 0, u0).astype(np.int16)
    return row, col, wu.astype(np.uint8), wv.astype(np.uint8)


def _scan_size(cfg: DogmConfig) -> tuple[int, int]:
    n_beams = int(round(360.0 / cfg.beam_angle_deg))
    if abs(n_beams * cfg.beam_angle_deg - 360.0) > 1e-6:
        raise ValueError(f"beam_angle_deg must divide 360, got {cfg.beam_angle_deg}")
    n_range = int(np.ceil(cfg.max_range_m / cfg.range_bin_m - 1e-9))
    if n_beams + 2 > 32767 or n_range + 2 > 32767:
        raise ValueError("polar scan too fine for int16 lookup tables")
    return n_beams, n_range


def polar_scan(sweep: LidarSweep, cfg: DogmConfig) -> tuple[np.ndarray, np.ndarray]:
    """The polar measurement image of a sweep (module doc, step 2), for inspection and tests.

    :return: (scan <np.float32: n_beams + 2, n_range + 2, 2> (occupied, free) masses, last
        <np.int32: n_beams + 2>). Row 1 + j is beam j, angles [j, j+1) * beam_angle_deg
        counter-clockwise from +x about the sensor origin; column 1 + k is range bin
        [k, k+1) * range_bin_m. Rows 0 / n_beams + 1 wrap, columns 0 / n_range + 1 are 0.
    """
    n_beams, n_range = _scan_size(cfg)
    # np.zeros is calloc: pages the beams never reach are never touched
    scan = np.zeros((n_beams + 2, n_range + 2, 2), dtype=np.float32)
    points = np.ascontiguousarray(sweep.points, dtype=np.float32).reshape(3, -1)
    if points.shape[1] == 0:
        return scan, np.full(n_beams + 2, -1, dtype=np.int32)
    obstacle, ground, _ = classify_returns(sweep, cfg)
    origin = np.asarray(sweep.origin, dtype=np.float64)
    spread = int(np.floor(cfg.return_spread_deg / cfg.beam_angle_deg + 1e-9))
    last = _fill_scan(
        scan,
        points,
        obstacle,
        ground,
        float(origin[0]),
        float(origin[1]),
        float(cfg.range_bin_m),
        float(cfg.max_range_m),
        float(cfg.range_sigma_m),
        float(cfg.obstacle_depth_m),
        float(cfg.p_occupied),
        float(cfg.p_free),
        spread,
    )
    return scan, last


def measurement_grid(sweep: LidarSweep, cfg: DogmConfig) -> tuple[np.ndarray, np.ndarray]:
    """Inverse sensor model of one sweep on ``cfg.grid`` (ego-centric, docs/design.md axes).

    :param sweep: points <np.float32: 3, n> and sensor origin <np.float64: 3> in the ego frame.
    :param cfg: sensor model, ground model and grid settings.
    :return: (m_occ <np.float32: H, W>, m_free <np.float32: H, W>) belief masses, each in
        ``[mass_eps, 1 - mass_eps]`` with ``m_occ + m_free <= 1 - mass_eps``; unknown is the rest.
        An empty sweep gives all cells unknown.
    """
    n_beams, n_range = _scan_size(cfg)
    origin = np.asarray(sweep.origin, dtype=np.float64)
    if origin.shape != (3,) or not np.isfinite(origin).all():
        raise ValueError(f"sweep origin must be a finite <3>, got {origin}")
    tables = _lookup_tables(
        cfg.grid,
        n_beams,
        n_range,
        float(cfg.range_bin_m),
        round(float(origin[0]), 4),
        round(float(origin[1]), 4),
        tuple(cfg.ego_box_x),
        tuple(cfg.ego_box_y),
    )
    scan, last = polar_scan(sweep, cfg)
    return _to_grid(scan, last, *tables, float(cfg.mass_eps))

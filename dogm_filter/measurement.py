"""The LiDAR inverse sensor model: one sweep -> measurement grid (m_occ, m_free) on cfg.grid.

Pipeline (docs/dogm-filter.md, "The measurement grid"):

1. :func:`~dogm_filter.ground.classify_returns` splits the sweep into obstacle returns (between
   ``obstacle_min_height_m`` and ``obstacle_max_height_m`` above the local ground) and ground
   returns; the ego's own returns are neither.
2. A polar scan centred on the *sensor* origin (x, y), ``beam_angle_deg`` x ``range_bin_m`` up
   to ``max_range_m``, that keeps every piece of evidence a 3-D LiDAR gives:

   - *Occupied*: a Gaussian in range (``range_sigma_m``, peak ``p_occupied``) at every obstacle
     return, the first of its beam or behind it: a LiDAR mounted at 1.8 m sees over car roofs,
     hedges, low walls and barriers, and what it hits there is there. Between
     ``obstacle_depth_m`` and ``top_surface_depth_m`` behind the first obstacle on its own line
     of sight, a *lone* return (no other obstacle return within 0.25 m of its range, 0.1 m
     higher or lower, in its beam or the spread ones) may be a ring crossing that obstacle's
     top (a car roof, a bonnet, a wall's coping): its place on the top is fixed by the
     sensor's height and range, so it slides along with the ego, and tracked it would read as
     motion. It may also be the head of a pedestrian behind a parked car, seen by one ring
     over the roof. Either way something is there: its occupied mass goes to a channel of
     its own, sampled at the cells within ``3 range_sigma_m + resolution`` of a lone return
     (``Measurement.top_surface``, ``top_occ``), which the filter shows as occupied mass
     without tracking it (``DogmFilter.update``). A vertical surface
     (a person, a car's face, a wall) is crossed by two rings or more at one range;
     everything farther behind counts whatever it is. Returns nearer each
     other in range than ``surface_chain_frac`` of it (in one beam or the spread ones) are one
     surface seen at a slant: the occupied mass runs between them, so a wall seen at a grazing
     angle is a line, not a row of dashes that would each move with the sampling.
   - *Free*, only where a beam proves the space clear: ``p_free`` from the sensor to
     ``r0 - 2 range_sigma_m`` (``r0`` the beam's first obstacle, sub-bin exact at its end); a
     beam without obstacles is free up to its farthest ground return. A surface sampled on
     either side of a beam (FACE_GAP_DEG) bounds that free end by its range there, interpolated
     by angle: a car's slanted face runs through the beams between its samples. Behind the first
     obstacle, a ground return at planar range ``r`` and height ``z`` was reached by a ray that
     ran less than ``obstacle_min_height_m`` (``h``) above the road for its last
     ``h * r / (z_sensor - z)`` metres (flat road between): nothing an obstacle could be stood
     there, so that stretch, capped at ``ground_free_max_m`` (a concave road would let a low
     obstacle hide from a grazing ray farther back), is free. Right behind a low wall that is
     nothing (its shadow); 4 m behind it, where the first rays land, 1-2 m before each ground
     ring. A return speaks for a spread beam only up to where that beam sees road behind its
     own first obstacle, so the spread fills gaps between azimuth samples, never a shadow.
   - A ground return whose ray ran under an obstacle return (up to ``top_surface_depth_m`` in
     front of the stretch it would prove free) was seen under an overhang, a car's body over
     its ground clearance: no free, neither behind its beam's first obstacle (nor for the
     spread beams) nor as the farthest road of a beam without obstacles.
   - Occupied mass wins where both fall: a return's own bins are never claimed free. That holds
     for lone returns too, so their cells are unknown to the particles (neither occupied nor
     free), which is what a top surface seen by one ring proves about its motion.
   - What lies behind an obstacle with no evidence stays unknown.

   The sensor fires at its own azimuth step (HDL-32E ~0.33 deg), coarser than the 0.25 deg
   beams, so a beam may hold no return or only some rings': each return counts for every beam
   within ``return_spread_deg`` of its own (about half the sensor's azimuth step). Obstacles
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

Unknown is ``1 - m_occ - m_free`` (both at ``mass_eps``: "nothing measured"). Any finite or
non-finite point is safe: floats are range-checked before they become indices.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numba as nb
import numpy as np

from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.records import LidarSweep

from .config import DogmConfig
from .ground import classify_returns, wrap_index


# ---------------------------------------------------------------------------------------------
# polar scan (Numba)
# ---------------------------------------------------------------------------------------------
@nb.njit(cache=True)
def _beam_of(x, y, ox, oy, n_beams, dtheta):  # pragma: no cover - compiled
    """(beam index, planar range from the sensor, azimuth in beams from beam 0's start) of one
    finite point. (Its twin ground.polar_of is not imported: Numba's cache would not notice an
    edit to it from this file.) The float is clamped before it becomes an index, so that no
    input reaches ``int`` out of range."""
    dx, dy = x - ox, y - oy
    theta = np.arctan2(dy, dx)
    if theta < 0.0:
        theta += 2.0 * np.pi
    f = theta / dtheta
    j = n_beams - 1 if not (f < n_beams - 1) else max(int(f), 0)
    return j, np.sqrt(dx * dx + dy * dy), f


#: A return's vertical partner lies within this range (m) of it, in its beam or the spread ones ...
PAIR_RANGE_M = 0.25
#: ... and at least this much higher or lower (m): two rings on one vertical surface.
PAIR_HEIGHT_M = 0.1
#: Partner candidates looked at per return: bounds the work where many returns share a range.
PAIR_MAX_LOOKS = 64
#: Two first obstacles this far apart in azimuth (deg) on either side of a beam, one surface by
#: their ranges, bound the beam's free stretch by that surface's range between them: a slanted
#: face sampled every 0.33 deg (HDL-32E), or every 0.67 deg past one missed firing, runs through
#: the beams between its samples at ranges of its own, not at the nearer or farther sample's.
FACE_GAP_DEG = 0.75


@nb.njit(parallel=True, cache=True)
def _obstacles_by_beam(points, obstacle, beam, rng, n_beams):  # pragma: no cover - compiled
    """Obstacle returns grouped by beam (counting sort), each beam's sorted by range.

    :return: (first <np.int64: n_beams + 1>, ob_r <np.float64: m>, ob_i <np.int64: m>): beam j's
        returns are ``ob_i[first[j]:first[j + 1]]`` at ranges ``ob_r[...]``, ascending.
    """
    n = beam.shape[0]
    first = np.zeros(n_beams + 1, dtype=np.int64)
    for i in range(n):
        if beam[i] >= 0 and obstacle[i]:
            first[beam[i] + 1] += 1
    for j in range(n_beams):
        first[j + 1] += first[j]
    fill = first[:-1].copy()
    ob_i = np.empty(first[-1], dtype=np.int64)
    for i in range(n):
        if beam[i] >= 0 and obstacle[i]:
            ob_i[fill[beam[i]]] = i
            fill[beam[i]] += 1
    ob_r = np.empty(first[-1])
    for j in nb.prange(n_beams):
        lo, hi = first[j], first[j + 1]
        if hi - lo == 0:
            continue
        seg = ob_i[lo:hi].copy()
        rs = rng[seg]
        o = np.argsort(rs, kind="mergesort")  # stable: the same order whatever the threads
        ob_i[lo:hi] = seg[o]
        ob_r[lo:hi] = rs[o]
    return first, ob_r, ob_i


@nb.njit(cache=True)
def _has_vertical_partner(i, points, rng, j, spread, n_beams, first, ob_r, ob_i):  # pragma: no cover
    """Whether another obstacle return within PAIR_RANGE_M of return ``i``'s range, in beams
    j - spread .. j + spread, stands PAIR_HEIGHT_M higher or lower: a vertical surface."""
    r, z = rng[i], points[2, i]
    for dj in range(-spread, spread + 1):
        jj = wrap_index(j + dj, n_beams)
        lo, hi = first[jj], first[jj + 1]
        q = lo + np.searchsorted(ob_r[lo:hi], r - PAIR_RANGE_M)
        looks = 0
        while q < hi and ob_r[q] <= r + PAIR_RANGE_M and looks < PAIR_MAX_LOOKS:
            if abs(points[2, ob_i[q]] - z) >= PAIR_HEIGHT_M:
                return True
            q += 1
            looks += 1
    return False


@nb.njit(cache=True)
def _surface_before(i, rng, j, spread, n_beams, first, ob_r, ob_i, kept, gap):  # pragma: no cover
    """Range of the farthest kept obstacle return nearer than return ``i`` by at most ``gap`` (m),
    in beams j - spread .. j + spread; ``rng[i]`` itself if there is none."""
    r = rng[i]
    best = r
    for dj in range(-spread, spread + 1):
        jj = wrap_index(j + dj, n_beams)
        lo, hi = first[jj], first[jj + 1]
        q = lo + np.searchsorted(ob_r[lo:hi], r) - 1  # the last one in front of r
        looks = 0
        while q >= lo and ob_r[q] >= r - gap and looks < PAIR_MAX_LOOKS:
            if kept[ob_i[q]] and ob_r[q] < r:
                if best == r or ob_r[q] > best:
                    best = ob_r[q]
                break
            q -= 1
            looks += 1
    return best


@nb.njit(cache=True)
def _passed_under(i, points, rng, oz, j, spread, n_beams, first, ob_r, ob_i, reach):  # pragma: no cover
    """Whether the ray to ground return ``i`` ran under an obstacle return up to ``reach`` (m) in
    front of it, in beams j - spread .. j + spread: the return lies under an overhang (a car's
    body over its ground clearance), which proves no free space."""
    r, z = rng[i], np.float64(points[2, i])
    for dj in range(-spread, spread + 1):
        jj = wrap_index(j + dj, n_beams)
        lo, hi = first[jj], first[jj + 1]
        q = lo + np.searchsorted(ob_r[lo:hi], r) - 1
        looks = 0
        while q >= lo and ob_r[q] >= r - reach and looks < PAIR_MAX_LOOKS:
            ray_z = oz + (z - oz) * ob_r[q] / r  # the ray's height where it passed that return
            if np.float64(points[2, ob_i[q]]) > ray_z + PAIR_HEIGHT_M:
                return True
            q -= 1
            looks += 1
    return False


@nb.njit(cache=True)
def _face_between(j, r_own, at_own, gap, chain):  # pragma: no cover - compiled
    """The nearest range, at beam ``j``'s two edges, of a surface sampled on either side of the
    edge (FACE_GAP_DEG): of the beams' first obstacles (``r_own``, at ``at_own`` beams from their
    beam's start), any two on either side of the edge, at most ``gap`` beams apart and one surface
    by their ranges (within ``chain`` of the farther), interpolated by angle. A sample between
    them that is no part of it (a wall seen past the surface's edge) does not break the pair.
    ``inf`` where no edge has such a pair."""
    n_beams = r_own.shape[0]
    look = int(np.ceil(gap))
    best = np.inf
    for e in range(2):  # the edges, in beams from beam 0: the neighbours wrap, the offsets do not
        edge = np.int64(j) + e
        for dl in range(look):
            ql = wrap_index(edge - 1 - dl, n_beams)
            r_l = r_own[ql]
            if r_l == np.inf:
                continue
            a_l = edge - 1 - dl + at_own[ql]
            for dr in range(look):
                qr = wrap_index(edge + dr, n_beams)
                r_r = r_own[qr]
                a_r = edge + dr + at_own[qr]
                if r_r < np.inf and 0.0 < a_r - a_l <= gap and abs(r_l - r_r) <= chain * max(r_l, r_r):
                    best = min(best, r_l + (r_r - r_l) * (edge - a_l) / (a_r - a_l))
    return best


@nb.njit(parallel=True, cache=True)
def _fill_scan(
    scan,
    points,
    obstacle,
    ground,
    ox,
    oy,
    oz,
    dr,
    max_range,
    sigma,
    p_occ,
    p_free,
    spread,
    h_min,
    reach_max,
    depth,
    top_depth,
    chain,
):  # pragma: no cover - compiled
    """Write the polar measurement image into ``scan`` (zeros on entry, see :func:`polar_scan`).

    :param scan: <np.float32: n_beams + 2, n_range + 2, 3> (occupied, free, top-surface occupied:
        the lone returns' mass, which the filter shows but does not track); row 1 + j is beam j,
        column 1 + k range bin k; rows 0 and n_beams + 1 repeat the last and the first beam (the
        angle wraps), columns 0 and n_range + 1 stay 0 (unknown at the sensor and past max range).
    :param points: <np.float32: 3, n> ego frame; ``obstacle``, ``ground`` <np.bool_: n>.
    :param ox, oy, oz: the sensor origin, ego frame (m).
    :param spread: a return counts for the beams j - spread .. j + spread around its own.
    :param h_min: ``obstacle_min_height_m``: a ray this low over the ground proves it clear of obstacles.
    :param reach_max: ``ground_free_max_m``, the longest free stretch one ground return proves.
    :param depth, top_depth: ``obstacle_depth_m``, ``top_surface_depth_m``: between them behind a
        beam's first obstacle, a return without a vertical partner is lone (module doc).
    :param chain: ``surface_chain_frac``: returns closer in range than this share of it are one surface.
    :return: (last <np.int32: n_beams + 2>: per row the last column holding mass (-1: none),
        which lets the Cartesian lookup skip the unknown majority of cells without reading the
        scan; lone <np.bool_: n>: the lone top-surface returns, whose mass is in channel 2).
    """
    n_beams = scan.shape[0] - 2
    n_range = scan.shape[1] - 2
    dtheta = 2.0 * np.pi / n_beams
    n = points.shape[1]
    beam = np.full(n, -1, dtype=np.int64)
    rng = np.zeros(n)
    r_first = np.full(n_beams, np.inf)  # nearest obstacle return per beam, spread ones included
    r_own = np.full(n_beams, np.inf)  # nearest obstacle return of the beam's own azimuths
    at_own = np.zeros(n_beams)  # its azimuth, in beams from the beam's start: [0, 1]
    r_ground = np.full(n_beams, -1.0)  # farthest ground return per beam (none seen under a body)
    r_far = np.full(n_beams, -1.0)  # farthest range holding mass per beam
    for i in range(n):
        if not (obstacle[i] or ground[i]):
            continue
        x, y = np.float64(points[0, i]), np.float64(points[1, i])
        if not (abs(x - ox) < max_range and abs(y - oy) < max_range):  # also drops NaN
            continue
        j, r, f = _beam_of(x, y, ox, oy, n_beams, dtheta)
        if not (r < max_range):
            continue
        beam[i], rng[i] = j, r
        if obstacle[i]:
            if r < r_own[j]:
                r_own[j], at_own[j] = r, min(max(f - j, 0.0), 1.0)
            for dj in range(-spread, spread + 1):
                jj = wrap_index(j + dj, n_beams)
                r_first[jj] = min(r_first[jj], r)
                r_far[jj] = max(r_far[jj], r + 3.0 * sigma)

    # ground returns: the stretch each proves free (its ray ran within h_min of the ground for
    # the last h_min * r / (oz - z) metres, module doc), none where the ray ran under a body
    # (a return behind the first obstacle of any beam it speaks for, under an obstacle return)
    first, ob_r, ob_i = _obstacles_by_beam(points, obstacle, beam, rng, n_beams)
    reach = np.zeros(n)  # 0: no ground return, or one seen under a body
    r_behind = np.full(n_beams, -1.0)  # farthest own such ground return behind the first obstacle
    for i in range(n):
        if beam[i] < 0 or not ground[i]:
            continue
        r = rng[i]
        drop = max(oz - np.float64(points[2, i]), h_min)
        r_front = np.inf  # the nearest first obstacle of the beams it speaks for
        for dj in range(-spread, spread + 1):
            r_front = min(r_front, r_first[wrap_index(beam[i] + dj, n_beams)])
        reach_i = min(h_min * r / drop, reach_max)
        if r > r_front and _passed_under(
            i, points, rng, oz, beam[i], spread, n_beams, first, ob_r, ob_i, reach_i + top_depth
        ):
            continue  # road seen under a body that may overhang the stretch: the body is still there
        reach[i] = reach_i
        for dj in range(-spread, spread + 1):
            jj = wrap_index(beam[i] + dj, n_beams)
            r_ground[jj] = max(r_ground[jj], r)
        if r > r_first[beam[i]] + 2.0 * sigma:
            r_behind[beam[i]] = max(r_behind[beam[i]], r)

    # 1. free mass up to the first obstacle; beams independent -> parallel; sub-bin exact end.
    #    A surface sampled on either side of the beam bounds that end, never extends it.
    gap = FACE_GAP_DEG / np.degrees(dtheta)  # in beams
    for j in nb.prange(n_beams):
        face = _face_between(j, r_own, at_own, gap, chain)
        if r_first[j] < np.inf:
            end = min(r_first[j], face) - 2.0 * sigma
        elif r_ground[j] >= 0.0:  # the road seen this far proves the beam clear
            end = min(r_ground[j], face - 2.0 * sigma)
        else:
            continue  # no return: unknown
        end = min(end, max_range)
        r_far[j] = max(r_far[j], end)
        for k in range(n_range):
            cover = (end - k * dr) / dr  # share of bin k in front of the free end
            if cover <= 0.0:
                break
            scan[j + 1, k + 1, 1] = p_free * min(cover, 1.0)

    # 2. free mass behind the first obstacle, over the stretch a ground return proves. A return
    #    speaks for a neighbouring beam only up to where that beam sees road behind its own
    #    first obstacle: the spread fills gaps between azimuth samples, never a shadow.
    for i in range(n):
        if reach[i] == 0.0:
            continue
        r = rng[i]
        for dj in range(-spread, spread + 1):
            j = wrap_index(beam[i] + dj, n_beams)
            start = max(r - reach[i], r_first[j] + 2.0 * sigma)
            if not (start < r):  # in front of the first obstacle (step 1 has it) or too short
                continue
            if dj != 0 and not (r_behind[j] >= start):
                continue
            r_far[j] = max(r_far[j], r)
            for k in range(int(start / dr), min(int(r / dr) + 1, n_range)):
                cover = (min(r, (k + 1) * dr) - max(start, k * dr)) / dr  # share of bin k covered
                if cover > 0.0:
                    v = p_free * min(cover, 1.0)
                    if v > scan[j + 1, k + 1, 1]:
                        scan[j + 1, k + 1, 1] = v

    # 3. occupied mass: a Gaussian in range at every obstacle return, first or not; it wins over
    #    free mass where both fall (a return's own bins are never claimed free). A lone return
    #    of a top surface (module doc) writes its Gaussian to channel 2, which is shown and not
    #    tracked. Any other return whose nearest non-lone neighbour in front, in its beam or the
    #    spread ones, lies within chain * range is the same surface seen at a slant: the mass
    #    runs between them, so a grazing wall is a line, not dashes.
    kept = np.zeros(n, dtype=np.bool_)
    lone = np.zeros(n, dtype=np.bool_)
    for i in nb.prange(n):
        if beam[i] < 0 or not obstacle[i]:
            continue
        behind = rng[i] - r_own[beam[i]]  # behind an obstacle on its own line of sight
        lone[i] = depth < behind <= top_depth and not _has_vertical_partner(
            i, points, rng, beam[i], spread, n_beams, first, ob_r, ob_i
        )
        kept[i] = not lone[i]
    reach_bins = int(np.ceil(3.0 * sigma / dr))
    inv2s2 = 0.5 / (sigma * sigma)
    for i in range(n):
        if not (kept[i] or lone[i]):
            continue
        kc = int(rng[i] / dr)
        k_prev = kc
        channel = 0 if kept[i] else 2  # a lone return's mass is shown, not tracked (module doc)
        if kept[i]:
            r_prev = _surface_before(
                i, rng, beam[i], spread, n_beams, first, ob_r, ob_i, kept, chain * rng[i]
            )
            k_prev = int(r_prev / dr) if r_prev < rng[i] else kc
        for k in range(max(min(kc - reach_bins, k_prev), 0), min(kc + reach_bins + 1, n_range)):
            d = (k + 0.5) * dr - rng[i]
            v = p_occ if k_prev <= k < kc else p_occ * np.exp(-d * d * inv2s2)
            f = p_free * (1.0 - v / p_occ)
            for dj in range(-spread, spread + 1):  # max and min: the order of writes is free
                j = wrap_index(beam[i] + dj, n_beams)
                if v > scan[j + 1, k + 1, channel]:
                    scan[j + 1, k + 1, channel] = v
                if f < scan[j + 1, k + 1, 1]:
                    scan[j + 1, k + 1, 1] = f

    # last column with mass per row
    last = np.full(n_beams + 2, -1, dtype=np.int32)
    for j in range(n_beams):
        if r_far[j] >= 0.0:
            last[j + 1] = min(int(min(r_far[j], max_range) / dr) + 2, n_range + 1)
    # wrap-around padding, element by element: a slice assignment compiles Numba's shape-checking
    # error path (about 4 s on first use) for nothing
    for k in range(n_range + 2):
        for c in range(3):
            scan[0, k, c] = scan[n_beams, k, c]
            scan[n_beams + 1, k, c] = scan[1, k, c]
    last[0] = last[n_beams]
    last[n_beams + 1] = last[1]
    return last, lone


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
                    p = 3 * (j * ncol + k)
                    q = p + 3 * ncol
                    w00, w01, w10, w11 = (1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b
                    o = w00 * flat[p] + w01 * flat[p + 3] + w10 * flat[q] + w11 * flat[q + 3]
                    f = w00 * flat[p + 1] + w01 * flat[p + 4] + w10 * flat[q + 1] + w11 * flat[q + 4]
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


@nb.njit(cache=True)
def _cells_near(points, mask, x0, y0, res, H, W, radius):  # pragma: no cover - compiled
    """Flat indices (ascending, unique) of the cells whose centre lies within ``radius`` (m) of a
    point of ``points`` <np.float32: 3, n> (ego frame) with ``mask`` <np.bool_: n> set.

    :param x0, y0, res, H, W: the grid as the particle kernels take it (centre of cell (0, 0)).
    """
    mark = np.zeros(H * W, dtype=np.uint8)
    k = int(np.ceil(radius / res))
    r2 = radius * radius
    found = np.empty(64, dtype=np.int64)  # the cells marked, in the order marked (grown as needed)
    n_found = 0
    for i in range(points.shape[1]):
        if not mask[i]:
            continue
        x, y = np.float64(points[0, i]), np.float64(points[1, i])
        rf = (x0 - x) / res  # GridSpec.cell_index's row / column, unfloored
        cf = (y0 - y) / res
        if not (rf > -k - 1.0 and rf < H + k and cf > -k - 1.0 and cf < W + k):
            continue
        r0, c0 = int(np.floor(rf + 0.5)), int(np.floor(cf + 0.5))
        for r in range(max(r0 - k, 0), min(r0 + k + 1, H)):
            dx = x0 - r * res - x
            for c in range(max(c0 - k, 0), min(c0 + k + 1, W)):
                dy = y0 - c * res - y
                if dx * dx + dy * dy <= r2 and mark[r * W + c] == 0:
                    mark[r * W + c] = 1
                    if n_found == found.shape[0]:
                        found = np.concatenate((found, np.empty_like(found)))
                    found[n_found] = r * W + c
                    n_found += 1
    return np.sort(found[:n_found])


@nb.njit(cache=True)
def _sample_channel(scan, channel, cells, row, col, w_col, w_row, eps):  # pragma: no cover - compiled
    """One channel of the polar scan at the given flat cells, bilinear as :func:`_to_grid`,
    clamped to ``[0, 1 - eps]``: <np.float32: k>."""
    W = row.shape[1]
    out = np.zeros(cells.shape[0], dtype=np.float32)
    step = np.float32(1.0 / 256.0)
    for n in range(cells.shape[0]):
        r, c = cells[n] // W, cells[n] % W
        j = np.int64(row[r, c])
        if j < 0:
            continue  # the ego box, or past the scan
        k = np.int64(col[r, c])
        a = np.float32(w_col[r, c]) * step
        b = np.float32(w_row[r, c]) * step
        v = (
            (1 - a) * (1 - b) * scan[j, k, channel]
            + a * (1 - b) * scan[j, k + 1, channel]
            + (1 - a) * b * scan[j + 1, k, channel]
            + a * b * scan[j + 1, k + 1, channel]
        )
        out[n] = min(max(v, np.float32(0.0)), np.float32(1.0 - eps))
    return out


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


def polar_scan(sweep: LidarSweep, cfg: DogmConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The polar measurement image of a sweep (module doc, step 2), for inspection and tests.

    :return: (scan <np.float32: n_beams + 2, n_range + 2, 3> (occupied, free, top-surface
        occupied) masses, last <np.int32: n_beams + 2>, lone <np.bool_: n>: the sweep's lone
        top-surface returns). Row 1 + j is beam j, angles [j, j+1) * beam_angle_deg
        counter-clockwise from +x about the sensor origin; column 1 + k is range bin
        [k, k+1) * range_bin_m. Rows 0 / n_beams + 1 wrap, columns 0 / n_range + 1 are 0.
    """
    n_beams, n_range = _scan_size(cfg)
    # np.zeros is calloc: pages the beams never reach are never touched
    scan = np.zeros((n_beams + 2, n_range + 2, 3), dtype=np.float32)
    points = np.ascontiguousarray(sweep.points, dtype=np.float32).reshape(3, -1)
    if points.shape[1] == 0:
        return scan, np.full(n_beams + 2, -1, dtype=np.int32), np.zeros(0, dtype=bool)
    obstacle, ground, _ = classify_returns(sweep, cfg)
    origin = np.asarray(sweep.origin, dtype=np.float64)
    spread = int(np.floor(cfg.return_spread_deg / cfg.beam_angle_deg + 1e-9))
    last, lone = _fill_scan(
        scan,
        points,
        obstacle,
        ground,
        float(origin[0]),
        float(origin[1]),
        float(origin[2]),
        float(cfg.range_bin_m),
        float(cfg.max_range_m),
        float(cfg.range_sigma_m),
        float(cfg.p_occupied),
        float(cfg.p_free),
        spread,
        float(cfg.obstacle_min_height_m),
        float(cfg.ground_free_max_m),
        float(cfg.obstacle_depth_m),
        float(cfg.top_surface_depth_m),
        float(cfg.surface_chain_frac),
    )
    return scan, last, lone


class Measurement(NamedTuple):
    """One sweep's measurement grid on ``cfg.grid`` (see :func:`measurement_grid`)."""

    occ: np.ndarray  #: <np.float32: H, W> occupied mass, for the filter to track
    free: np.ndarray  #: <np.float32: H, W> free mass
    top_surface: np.ndarray  #: <np.int64: k> flat cells (r * W + c) near a lone top-surface return
    top_occ: np.ndarray  #: <np.float32: k> their top-surface occupied mass: shown, not tracked


def measurement_grid(sweep: LidarSweep, cfg: DogmConfig) -> Measurement:
    """Inverse sensor model of one sweep on ``cfg.grid`` (ego-centric, docs/design.md axes).

    :param sweep: points <np.float32: 3, n> and sensor origin <np.float64: 3> in the ego frame.
    :param cfg: sensor model, ground model and grid settings.
    :return: (occ <np.float32: H, W>, free <np.float32: H, W>, top_surface <np.int64: k>,
        top_occ <np.float32: k>): belief masses, each in ``[mass_eps, 1 - mass_eps]`` with
        ``occ + free <= 1 - mass_eps`` (unknown is the rest), and the occupied mass of the lone
        top-surface returns at the cells within ``3 range_sigma_m + resolution`` of one: evidence
        of something there, but none that it moves of its own accord, so it is kept out of
        ``occ`` (module doc). An empty sweep gives all cells unknown.
    """
    n_beams, n_range = _scan_size(cfg)
    origin = np.asarray(sweep.origin, dtype=np.float64)
    if origin.shape != (3,) or not np.isfinite(origin).all():
        raise ValueError(f"sweep origin must be a finite <3>, got {origin}")
    grid = cfg.grid
    tables = _lookup_tables(
        grid,
        n_beams,
        n_range,
        float(cfg.range_bin_m),
        round(float(origin[0]), 4),
        round(float(origin[1]), 4),
        tuple(cfg.ego_box_x),
        tuple(cfg.ego_box_y),
    )
    scan, last, lone = polar_scan(sweep, cfg)
    occ, free = _to_grid(scan, last, *tables, float(cfg.mass_eps))
    top_surface = np.zeros(0, dtype=np.int64)
    top_occ = np.zeros(0, dtype=np.float32)
    if lone.any():
        x0, y0 = grid.metres_from_cell(0, 0)
        points = np.ascontiguousarray(sweep.points, dtype=np.float32).reshape(3, -1)
        # the Gaussian's reach in range and one tap; across the beam the mass spreads by about
        # 0.5 deg (spread + bilinear), wider than this past ~45 m: there its edges are cut off
        radius = 3.0 * cfg.range_sigma_m + grid.resolution
        near = _cells_near(points, lone, float(x0), float(y0), grid.resolution, *grid.shape, radius)
        mass = _sample_channel(scan, 2, near, *tables, float(cfg.mass_eps))
        keep = mass > cfg.mass_eps
        top_surface, top_occ = near[keep], mass[keep]
    return Measurement(occ, free, top_surface, top_occ)

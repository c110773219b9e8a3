"""The polar scan's Numba kernels: one sweep's classified returns -> its polar measurement image.

:func:`fill_scan` writes the evidence of :mod:`dogm_filter.measurement`'s module doc (step 2)
phase by phase, a kernel each: the returns' beams and ranges (:func:`_returns_by_beam`, then
:class:`ObstaclesByBeam` for the look-ups), the stretch each ground return proves free, the
free mass in front of and behind the first obstacles, the lone returns, the occupied mass, and
the last column per beam. A float is range-checked before it becomes an index.

The kernels share one file, longer than the others: Numba's on-disk cache notices an edit to a
kernel's own file only, not to the functions and constants of other files that it compiled in.
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

from .polar import wrap_index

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


@nb.njit(cache=True)
def _beam_of(x, y, ox, oy, n_beams, dtheta):  # pragma: no cover
    """(beam index, planar range from the sensor, azimuth in beams from beam 0's start) of one
    finite point. (Its twin polar.polar_of is not imported: Numba's cache would not notice an
    edit to it from this file.) The float is clamped before it becomes an index, so that no
    input reaches ``int`` out of range."""
    dx, dy = x - ox, y - oy
    theta = np.arctan2(dy, dx)
    if theta < 0.0:
        theta += 2.0 * np.pi
    f = theta / dtheta
    j = n_beams - 1 if not (f < n_beams - 1) else max(int(f), 0)
    return j, np.sqrt(dx * dx + dy * dy), f


class ObstaclesByBeam(NamedTuple):
    """The obstacle returns grouped by beam, each beam's sorted by range: beam j's returns are
    ``index[first[j]:first[j + 1]]``, at ranges ``ranges[...]``, ascending."""

    first: np.ndarray  #: <np.int64: n_beams + 1>
    ranges: np.ndarray  #: <np.float64: m> planar range from the sensor, metres
    index: np.ndarray  #: <np.int64: m> the returns' indices into the sweep's points


@nb.njit(parallel=True, cache=True)
def _obstacles_by_beam(points, obstacle, beam, rng, n_beams):  # pragma: no cover
    """Obstacle returns grouped by beam (counting sort), each beam's sorted by range.

    :return: (first <np.int64: n_beams + 1>, ob_r <np.float64: m>, ob_i <np.int64: m>), the
        fields of an :class:`ObstaclesByBeam`.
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
def _has_vertical_partner(i, points, rng, j, spread, obstacles):  # pragma: no cover
    """Whether another obstacle return (:class:`ObstaclesByBeam`) within PAIR_RANGE_M of return
    ``i``'s range, in beams j - spread .. j + spread, stands PAIR_HEIGHT_M higher or lower: a
    vertical surface."""
    first, ob_r, ob_i = obstacles.first, obstacles.ranges, obstacles.index
    n_beams = first.shape[0] - 1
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
def _surface_before(i, rng, j, spread, obstacles, kept, gap):  # pragma: no cover
    """Range of the farthest kept obstacle return (:class:`ObstaclesByBeam`, ``kept`` <np.bool_:
    n>) nearer than return ``i`` by at most ``gap`` (m), in beams j - spread .. j + spread;
    ``rng[i]`` itself if there is none."""
    first, ob_r, ob_i = obstacles.first, obstacles.ranges, obstacles.index
    n_beams = first.shape[0] - 1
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
def _passed_under(i, points, rng, oz, j, spread, obstacles, reach):  # pragma: no cover
    """Whether the ray from the sensor (at height ``oz``) to ground return ``i`` ran under an
    obstacle return (:class:`ObstaclesByBeam`) up to ``reach`` (m) in front of it, in beams
    j - spread .. j + spread: the return lies under an overhang (a car's body over its ground
    clearance), which proves no free space."""
    first, ob_r, ob_i = obstacles.first, obstacles.ranges, obstacles.index
    n_beams = first.shape[0] - 1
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
def _face_between(j, r_own, at_own, gap, chain):  # pragma: no cover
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


# ---------------------------------------------------------------------------------------------
# the scan's phases, in the order fill_scan runs them
# ---------------------------------------------------------------------------------------------
@nb.njit(parallel=True, cache=True)
def _returns_by_beam(points, obstacle, ground, n_beams, geometry, evidence):  # pragma: no cover
    """Each obstacle or ground return's beam and range, and each beam's first obstacle.

    :return: (beam <np.int64: n> (-1: neither kind, or past ``max_range``), rng <np.float64: n>
        planar range (m), r_first <np.float64: n_beams> nearest obstacle return per beam, spread
        ones included (inf: none), r_own <same>: nearest obstacle return of the beam's own
        azimuths, at_own <same>: its azimuth in beams from the beam's start, in [0, 1], r_far
        <same>: farthest range holding mass so far (-1: none)).
    """
    ox, oy, max_range, spread = geometry.origin_x, geometry.origin_y, geometry.max_range, geometry.spread
    sigma = evidence.range_sigma
    dtheta = 2.0 * np.pi / n_beams
    n = points.shape[1]
    beam = np.full(n, -1, dtype=np.int64)
    rng = np.zeros(n)
    r_first = np.full(n_beams, np.inf)
    r_own = np.full(n_beams, np.inf)
    at_own = np.zeros(n_beams)
    r_far = np.full(n_beams, -1.0)
    azimuth = np.zeros(n)
    for i in nb.prange(n):  # the trigonometry, point by point in parallel ...
        if not (obstacle[i] or ground[i]):
            continue
        x, y = np.float64(points[0, i]), np.float64(points[1, i])
        if not (abs(x - ox) < max_range and abs(y - oy) < max_range):  # also drops NaN
            continue
        j, r, f = _beam_of(x, y, ox, oy, n_beams, dtheta)
        if r < max_range:
            beam[i], rng[i], azimuth[i] = j, r, f
    for i in range(n):  # ... the beams' nearest and farthest in point order (ties: the first)
        j, r = beam[i], rng[i]
        if j >= 0 and obstacle[i]:
            if r < r_own[j]:
                r_own[j], at_own[j] = r, min(max(azimuth[i] - j, 0.0), 1.0)
            for dj in range(-spread, spread + 1):
                jj = wrap_index(j + dj, n_beams)
                r_first[jj] = min(r_first[jj], r)
                r_far[jj] = max(r_far[jj], r + 3.0 * sigma)
    return beam, rng, r_first, r_own, at_own, r_far


@nb.njit(cache=True)
def _ground_free_reach(points, ground, beam, rng, r_first, obstacles, geometry, evidence):  # pragma: no cover
    """The stretch of beam each ground return proves free: its ray ran within ``clear_height``
    of the ground for the last ``clear_height * r / (oz - z)`` metres (measurement's module doc),
    capped at ``ground_free_max``; none where the ray ran under a body (a return behind the first
    obstacle of any beam it speaks for, under an obstacle return).

    :return: (reach <np.float64: n> metres, 0: no ground return or one seen under a body,
        r_ground <np.float64: n_beams> farthest such ground return per beam, spread ones
        included, r_behind <same> farthest own one behind the beam's first obstacle; -1: none).
    """
    oz, spread = geometry.origin_z, geometry.spread
    sigma, h_min = evidence.range_sigma, evidence.clear_height
    reach_max, top_depth = evidence.ground_free_max, evidence.top_surface_depth
    n, n_beams = beam.shape[0], r_first.shape[0]
    reach = np.zeros(n)
    r_ground = np.full(n_beams, -1.0)
    r_behind = np.full(n_beams, -1.0)
    for i in range(n):
        if beam[i] < 0 or not ground[i]:
            continue
        r = rng[i]
        drop = max(oz - np.float64(points[2, i]), h_min)
        r_front = np.inf  # the nearest first obstacle of the beams it speaks for
        for dj in range(-spread, spread + 1):
            r_front = min(r_front, r_first[wrap_index(beam[i] + dj, n_beams)])
        reach_i = min(h_min * r / drop, reach_max)
        if r > r_front and _passed_under(i, points, rng, oz, beam[i], spread, obstacles, reach_i + top_depth):
            continue  # road seen under a body that may overhang the stretch: the body is still there
        reach[i] = reach_i
        for dj in range(-spread, spread + 1):
            jj = wrap_index(beam[i] + dj, n_beams)
            r_ground[jj] = max(r_ground[jj], r)
        if r > r_first[beam[i]] + 2.0 * sigma:
            r_behind[beam[i]] = max(r_behind[beam[i]], r)
    return reach, r_ground, r_behind


@nb.njit(parallel=True, cache=True)
def _free_to_first_obstacle(
    scan, r_first, r_own, at_own, r_ground, r_far, geometry, evidence
):  # pragma: no cover
    """Free mass along every beam up to its first obstacle, sub-bin exact at the end; a beam
    without obstacles up to its farthest ground return. A surface sampled on either side of the
    beam (:func:`_face_between`) bounds that end, never extends it. Beams are independent, so
    parallel; ``r_far`` is raised to each beam's free end."""
    dr, max_range = geometry.range_bin, geometry.max_range
    sigma, p_free, chain = evidence.range_sigma, evidence.p_free, evidence.surface_chain
    n_beams, n_range = scan.shape[0] - 2, scan.shape[1] - 2
    dtheta = 2.0 * np.pi / n_beams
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


@nb.njit(cache=True)
def _free_behind_obstacles(
    scan, beam, rng, reach, r_first, r_behind, r_far, geometry, evidence
):  # pragma: no cover
    """Free mass behind the first obstacle, over the stretch each ground return proves
    (:func:`_ground_free_reach`). A return speaks for a neighbouring beam only up to where that
    beam sees road behind its own first obstacle: the spread fills gaps between azimuth
    samples, never a shadow. ``r_far`` is raised to the returns that write."""
    dr, spread = geometry.range_bin, geometry.spread
    sigma, p_free = evidence.range_sigma, evidence.p_free
    n_beams, n_range = scan.shape[0] - 2, scan.shape[1] - 2
    for i in range(beam.shape[0]):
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


@nb.njit(parallel=True, cache=True)
def _lone_returns(points, obstacle, beam, rng, r_own, obstacles, geometry, evidence):  # pragma: no cover
    """The obstacle returns between ``obstacle_depth`` and ``top_surface_depth`` behind the first
    obstacle on their own line of sight that have no vertical partner (:func:`_has_vertical_partner`):
    lone, a ring on a top surface (measurement's module doc).

    :return: (kept <np.bool_: n> the other obstacle returns in the scan, lone <np.bool_: n>).
    """
    spread = geometry.spread
    depth, top_depth = evidence.obstacle_depth, evidence.top_surface_depth
    n = beam.shape[0]
    kept = np.zeros(n, dtype=np.bool_)
    lone = np.zeros(n, dtype=np.bool_)
    for i in nb.prange(n):
        if beam[i] < 0 or not obstacle[i]:
            continue
        behind = rng[i] - r_own[beam[i]]  # behind an obstacle on its own line of sight
        lone[i] = depth < behind <= top_depth and not _has_vertical_partner(
            i, points, rng, beam[i], spread, obstacles
        )
        kept[i] = not lone[i]
    return kept, lone


#: Beams per chunk of :func:`_occupied_mass`'s parallel passes, at the least (the last chunk takes
#: the remainder; at least 2 spread + 1, so that chunks two apart never write the same row).
OCCUPIED_CHUNK_BEAMS = 16


@nb.njit(cache=True)
def occupied_chunks(n_beams, spread):  # pragma: no cover - compiled
    """The chunks of beams :func:`_occupied_mass` writes in parallel: (size, count), chunk k being
    beams ``k * size`` up to ``(k + 1) * size``, the last one up to ``n_beams``. Every chunk holds
    at least ``size >= 2 spread + 1`` beams (but a lone chunk), so the rows a chunk writes (its
    beams and ``spread`` on either side, across the wrap) never meet those of a chunk two away."""
    size = max(OCCUPIED_CHUNK_BEAMS, 2 * spread + 1)
    return size, max(n_beams // size, 1)


@nb.njit(cache=True, inline="always")
def _write_occupied(scan, i, beam, rng, kept, obstacles, geometry, evidence):  # pragma: no cover
    """:func:`_occupied_mass` for one return ``i``: its Gaussian (or the chained run in front of
    it), as maxima of the occupied channel and minima of the free one."""
    dr, spread = geometry.range_bin, geometry.spread
    sigma, p_occ, p_free, chain = (
        evidence.range_sigma,
        evidence.p_occupied,
        evidence.p_free,
        evidence.surface_chain,
    )
    n_beams, n_range = scan.shape[0] - 2, scan.shape[1] - 2
    reach_bins = int(np.ceil(3.0 * sigma / dr))
    inv2s2 = 0.5 / (sigma * sigma)
    kc = int(rng[i] / dr)
    k_prev = kc
    channel = 0 if kept[i] else 2  # a lone return's mass is shown, not tracked
    if kept[i]:
        r_prev = _surface_before(i, rng, beam[i], spread, obstacles, kept, chain * rng[i])
        k_prev = int(r_prev / dr) if r_prev < rng[i] else kc
    for k in range(max(min(kc - reach_bins, k_prev), 0), min(kc + reach_bins + 1, n_range)):
        d = (k + 0.5) * dr - rng[i]
        v = p_occ if k_prev <= k < kc else p_occ * np.exp(-d * d * inv2s2)
        f = p_free * (1.0 - v / p_occ)
        for dj in range(-spread, spread + 1):
            j = wrap_index(beam[i] + dj, n_beams)
            if v > scan[j + 1, k + 1, channel]:
                scan[j + 1, k + 1, channel] = v
            if f < scan[j + 1, k + 1, 1]:
                scan[j + 1, k + 1, 1] = f


@nb.njit(parallel=True, cache=True)
def _occupied_mass(scan, beam, rng, kept, lone, obstacles, geometry, evidence):  # pragma: no cover
    """Occupied mass: a Gaussian in range at every obstacle return, first or not; it wins over
    free mass where both fall (a return's own bins are never claimed free). A lone return writes
    its Gaussian to channel 2, which is shown and not tracked. Any other return whose nearest
    kept neighbour in front, in its beam or the spread ones, lies within ``surface_chain`` of its
    range is the same surface seen at a slant: the mass runs between them, so a grazing wall is a
    line, not dashes.

    Every write is a maximum or a minimum, so their order is free: the returns are taken by
    chunks of beams, the even chunks in parallel, then the odd ones (a return writes up to
    ``spread`` beams into its neighbours), then, where the chunks are odd in number, the last
    one, which borders chunk 0 across the wrap.
    """
    first, index = obstacles.first, obstacles.index
    n_beams = first.shape[0] - 1
    size, n_chunks = occupied_chunks(n_beams, geometry.spread)
    paired = n_chunks - (n_chunks % 2)  # the chunks that the two parallel phases take
    for phase in range(3):
        todo = (paired // 2) if phase < 2 else (n_chunks - paired)
        for q in nb.prange(todo):
            ch = 2 * q + phase if phase < 2 else n_chunks - 1
            for j in range(ch * size, n_beams if ch == n_chunks - 1 else (ch + 1) * size):
                for p in range(first[j], first[j + 1]):
                    i = index[p]
                    if kept[i] or lone[i]:
                        _write_occupied(scan, i, beam, rng, kept, obstacles, geometry, evidence)


@nb.njit(cache=True)
def _last_columns_and_wrap(scan, r_far, geometry):  # pragma: no cover
    """Per scan row the last column holding mass (``r_far``, clipped to ``max_range``), and the
    wrap-around rows 0 and n_beams + 1, which repeat the last and the first beam.

    :return: last <np.int32: n_beams + 2>, -1 where a row holds no mass.
    """
    dr, max_range = geometry.range_bin, geometry.max_range
    n_beams, n_range = scan.shape[0] - 2, scan.shape[1] - 2
    last = np.full(n_beams + 2, -1, dtype=np.int32)
    for j in range(n_beams):
        if r_far[j] >= 0.0:
            last[j + 1] = min(int(min(r_far[j], max_range) / dr) + 2, n_range + 1)
    # element by element: a slice assignment would compile Numba's shape-checking error path,
    # which these equal shapes never take
    for k in range(n_range + 2):
        for c in range(3):
            scan[0, k, c] = scan[n_beams, k, c]
            scan[n_beams + 1, k, c] = scan[1, k, c]
    last[0] = last[n_beams]
    last[n_beams + 1] = last[1]
    return last


@nb.njit(cache=True)
def fill_scan(scan, points, obstacle, ground, geometry, evidence):  # pragma: no cover
    """Write the polar measurement image into ``scan`` (zeros on entry, see
    :func:`dogm_filter.measurement.polar_scan`), phase by phase.

    :param scan: <np.float32: n_beams + 2, n_range + 2, 3> (occupied, free, top-surface occupied:
        the lone returns' mass, which the filter shows but does not track); row 1 + j is beam j,
        column 1 + k range bin k; rows 0 and n_beams + 1 repeat the last and the first beam (the
        angle wraps), columns 0 and n_range + 1 stay 0 (unknown at the sensor and past max range).
    :param points: <np.float32: 3, n> ego frame; ``obstacle``, ``ground`` <np.bool_: n>.
    :param geometry: :class:`~dogm_filter.kernel_params.ScanGeometry` (sensor origin, bins, spread).
    :param evidence: :class:`~dogm_filter.kernel_params.ScanEvidence` (what a return proves).
    :return: (last <np.int32: n_beams + 2>: per row the last column holding mass (-1: none),
        which lets the Cartesian lookup skip the unknown majority of cells without reading the
        scan; lone <np.bool_: n>: the lone top-surface returns, whose mass is in channel 2).
    """
    n_beams = scan.shape[0] - 2
    beam, rng, r_first, r_own, at_own, r_far = _returns_by_beam(
        points, obstacle, ground, n_beams, geometry, evidence
    )
    first, ob_r, ob_i = _obstacles_by_beam(points, obstacle, beam, rng, n_beams)
    obstacles = ObstaclesByBeam(first, ob_r, ob_i)
    reach, r_ground, r_behind = _ground_free_reach(
        points, ground, beam, rng, r_first, obstacles, geometry, evidence
    )
    _free_to_first_obstacle(scan, r_first, r_own, at_own, r_ground, r_far, geometry, evidence)
    _free_behind_obstacles(scan, beam, rng, reach, r_first, r_behind, r_far, geometry, evidence)
    kept, lone = _lone_returns(points, obstacle, beam, rng, r_own, obstacles, geometry, evidence)
    _occupied_mass(scan, beam, rng, kept, lone, obstacles, geometry, evidence)
    return _last_columns_and_wrap(scan, r_far, geometry), lone

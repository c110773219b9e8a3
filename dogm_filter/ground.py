"""Ground removal for 3-D LiDAR sweeps on sloped and uneven roads (docs/dogm-filter.md).

A fixed z threshold fails as soon as the road tilts: 8 % uphill puts the road 4 m above the ego
at 50 m, and a pitched ego frame makes a flat road look sloped. So the ground is *grown* outward
from the ego, along polar sectors about the sensor (the line-based scheme of Himmelsbach et al.,
"Fast segmentation of 3D point clouds for ground vehicles", IV 2010), because a LiDAR's ground
returns lie on rings whose spacing grows with range (HDL-32E on flat ground: 20, 26, 40, 79 m;
uphill the last rings before the horizon lie ~20 m apart), and only the sector holds the right
reference for what lies beyond such a gap.

1. Points (the ego's own box and non-finite points left out) fall into bins of
   ``cfg.ground_sector_deg`` x ``cfg.ground_cell_m`` in (azimuth, range) about the sensor. A bin
   offers a ground candidate: the lowest height that at least ``min(3, n)`` of its points lie
   within ``cfg.ground_tol_m`` above (a lone multipath return below the road does not drag it
   down; a wall standing on visible road offers the road, not the wall).
2. Each sector starts from the ego, which stands on the road: ground ``cfg.ground_seed_z_m``
   (0 in nuScenes' ego frame, whose origin lies on the road) at range 0. Going outward, a
   candidate is accepted when (i) its slope from the last accepted ground is below
   ``cfg.ground_max_slope`` (+ ``ground_tol_m`` of noise), and (ii) it lies within
   ``ground_tol_m + ground_grade_change * gap`` of the line fitted to the sector's ground over
   the last ``max(ground_search_m, ground_search_frac * range)`` (while the seed is the only
   ground, the line along the plane fitted near the ego: a car's face hides the road near the
   ego, and a roof 9 m away is no road): the slope may change, but not all at once across a
   gap. So a ramp or a crest passes bin by bin, a long uphill passes ring by ring, and a car
   roof, a wall or a car seen only by one far ring fails. A candidate standing more than
   ``obstacle_min_height_m`` above that line must be as wide as a road, where its ring crossed
   it: narrower than ``cfg.ground_min_width_m`` across the sectors, with the ring going on past
   both ends unhindered (nothing nearer at its elevation), it is something standing on the road,
   a cyclist or a post, and not the road rising; road seen through a gap ends at the gap's
   nearer sides and is kept (:func:`_is_narrow`).
3. An accepted bin standing more than ``cfg.ground_outlier_m`` above the median ground of the
   sectors s-2 .. s+2 whose own accepted ground brackets its range (or lies within two bins of
   it) is dropped, and the sector regrown without it (growth that crept up a hedge, or onto
   people across a gap); never one below it, for the road is the lowest surface there is (a
   neighbour grown onto a car roof pruned the true road beside it). Without two such sectors,
   the nearest one on either side within 20 deg judges (a road falling away takes the last
   rings off it in several sectors at once, and across that gap growth landed on car roofs);
   every neighbour's ground is carried over by the tilt of the ground plane fitted near the ego.
4. Each sector's ground is the piecewise-linear profile through its accepted bins, sampled every
   ``ground_cell_m / 4``; past its last accepted bin a sector takes the ground of the nearest
   sectors (within 20 deg) measured that far, else keeps its last height. A point's ground is
   the bilinear interpolation of the profiles in (azimuth, range): no steps at bin borders.

Everything per point or per bin runs in Numba kernels: a 35k-point sweep takes 2-4 ms on 2 cores.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from dogmflow.datasets.records import LidarSweep

from .config import DogmConfig


# ---------------------------------------------------------------------------------------------
# kernels
# ---------------------------------------------------------------------------------------------
@nb.njit(cache=True, inline="always")
def wrap_index(i, n):  # pragma: no cover - compiled
    """``i % n`` for -n <= i < 2 n (a neighbour of a sector or beam, the angle wrapping): Python's
    ``%`` on a run-time ``n`` compiles to an integer division, which dominated the ground
    profiles' loops. (Kernels of other files that inline it are not recompiled when it changes.)"""
    return i + n if i < 0 else (i - n if i >= n else i)


@nb.njit(cache=True)
def polar_of(x, y, ox, oy, n_sec, dtheta):  # pragma: no cover - compiled
    """(fractional sector coordinate in [0, n_sec), range) of a point about (ox, oy)."""
    dx, dy = x - ox, y - oy
    theta = np.arctan2(dy, dx)
    if theta < 0.0:
        theta += 2.0 * np.pi
    return min(theta / dtheta, n_sec - 1e-9), np.sqrt(dx * dx + dy * dy)


@nb.njit(parallel=True, cache=True)
def _polar_coords(x, y, ox, oy, n_sec):  # pragma: no cover - compiled
    """(fractional sector <np.float64: n> in [0, n_sec), range <np.float64: n>) about (ox, oy)."""
    n = x.shape[0]
    dtheta = 2.0 * np.pi / n_sec
    fs = np.empty(n)
    rng = np.empty(n)
    for i in nb.prange(n):
        fs[i], rng[i] = polar_of(x[i], y[i], ox, oy, n_sec, dtheta)
    return fs, rng


@nb.njit(cache=True)
def _bin_candidates(points, fsec, rng, use, n_sec, n_bins, cell_m, tol, h_face):  # pragma: no cover
    """Ground candidate per (sector, range bin), and whether it is the foot of a vertical face.

    :param points: <np.float32: 3, n> ego frame, metres; ``fsec``, ``rng`` <np.float64: n> their
        polar coordinates (:func:`_polar_coords`); ``use`` <np.bool_: n> points that may be ground.
        Points past the last bin offer no ground (their index is never formed: any finite input
        is safe).
    :param h_face: height (m) that points must stand above (below) a candidate, at its range, to
        make it a face's foot (a ledge on top of one).
    :return: (r <np.float64: n_sec, n_bins>, z <same>, face <np.bool_: n_sec, n_bins>, span
        <np.float64: n_sec, n_bins, 2>): range and height of the mean of the lowest supported band
        of each bin, NaN where a bin has no candidate; ``face`` where the band has >= 3 points
        above it no farther than its nearest point (+ 0.1 m: a car's lower body, a wall's foot,
        with no road in front of them in the bin; road in front of a car in the same bin is not
        one) or >= 2 points below it within 0.3 m of its range (a torso whose legs were too few
        to count as a band); ``span`` the band's first and last azimuth (fractional sector);
        and the points grouped by bin, (counts <np.int64: n_sec * n_bins + 1>, order <np.int64>):
        bin b = s * n_bins + k holds points ``order[counts[b]:counts[b + 1]]``.
    """
    n = points.shape[1]
    cell = np.full(n, -1, dtype=np.int64)
    counts = np.zeros(n_sec * n_bins + 1, dtype=np.int64)
    r_end = n_bins * cell_m
    for i in range(n):
        if not use[i] or not (rng[i] < r_end) or not (0.0 <= fsec[i] < n_sec):  # NaN fails too
            continue
        k = min(int(rng[i] / cell_m), n_bins - 1)
        cell[i] = min(int(fsec[i]), n_sec - 1) * n_bins + k
        counts[cell[i] + 1] += 1
    # group points by bin (counting sort: O(n))
    for k in range(n_sec * n_bins):
        counts[k + 1] += counts[k]
    fill = counts[:-1].copy()
    order = np.empty(counts[-1], dtype=np.int64)
    for i in range(n):
        if cell[i] >= 0:
            order[fill[cell[i]]] = i
            fill[cell[i]] += 1

    cand_r = np.full((n_sec, n_bins), np.nan)
    cand_z = np.full((n_sec, n_bins), np.nan)
    face = np.zeros((n_sec, n_bins), dtype=np.bool_)
    span = np.full((n_sec, n_bins, 2), np.nan)
    for b in range(n_sec * n_bins):
        lo, hi = counts[b], counts[b + 1]
        m = hi - lo
        if m == 0:
            continue
        need = min(3, m)
        floor = -np.inf
        for _attempt in range(8):  # lowest z with `need` points within tol above it
            zmin = np.inf
            for q in range(lo, hi):
                z = points[2, order[q]]
                if floor < z < zmin:
                    zmin = z
            if zmin == np.inf:
                break
            sz, sr, cnt = 0.0, 0.0, 0
            r_near = np.inf  # the band's nearest point
            a_lo, a_hi = np.inf, -np.inf  # and its azimuths
            for q in range(lo, hi):
                z = points[2, order[q]]
                if zmin <= z <= zmin + tol:
                    sz += z
                    sr += rng[order[q]]
                    cnt += 1
                    r_near = min(r_near, rng[order[q]])
                    a_lo, a_hi = min(a_lo, fsec[order[q]]), max(a_hi, fsec[order[q]])
            if cnt >= need:
                zc, rc = sz / cnt, sr / cnt
                cand_r[b // n_bins, b % n_bins] = rc
                cand_z[b // n_bins, b % n_bins] = zc
                span[b // n_bins, b % n_bins, 0] = a_lo
                span[b // n_bins, b % n_bins, 1] = a_hi
                above = below = 0
                for q in range(lo, hi):
                    z, r = points[2, order[q]], rng[order[q]]
                    if z > zc + h_face and r <= r_near + 0.1:
                        above += 1
                    elif z < zc - h_face and abs(r - rc) <= 0.3:
                        below += 1
                face[b // n_bins, b % n_bins] = above >= 3 or below >= 2
                break
            floor = zmin  # unsupported: an outlier below the road; drop it and look higher
    return cand_r, cand_z, face, span, counts, order


@nb.njit(cache=True)
def _side_occluded(
    points, fsec, rng, counts, order, n_bins, cell_m, a0, a1, elev, r_max, oz
):  # pragma: no cover
    """Whether a point nearer than ``r_max`` (m) lies in azimuths [a0, a1) (sectors, unwrapped:
    may pass 0 or n_sec) within RING_DEG of elevation ``elev`` (deg, from the sensor at height
    ``oz``): the ring there met an occluder. Reads only the bins that can hold one."""
    n_sec = (counts.shape[0] - 1) // n_bins
    k_max = min(int(r_max / cell_m), n_bins - 1)
    for u in range(int(np.floor(a0)), int(np.floor(a1)) + 1):
        ss = wrap_index(u, n_sec)  # -1 <= u <= n_sec
        for b in range(ss * n_bins, ss * n_bins + k_max + 1):
            for q in range(counts[b], counts[b + 1]):
                i = order[q]
                f = fsec[i] + (u - ss)  # unwrapped like a0, a1
                if a0 <= f < a1 and rng[i] < r_max:
                    if abs(np.degrees(np.arctan2(points[2, i] - oz, rng[i])) - elev) <= RING_DEG:
                        return True
    return False


@nb.njit(cache=True)
def _is_narrow(s, k, cand_r, cand_z, ring):  # pragma: no cover - compiled
    """Whether bin (s, k)'s band is what a ring crossed on something narrow standing on the road
    (a cyclist, a post), not the road rising (module doc, step 2): joined with the bands of the
    neighbouring sectors at its height and range (within ``tol`` and ``cell_m``; the next at
    most ``gap`` sectors of azimuth away), it spans less than ``width`` metres across the
    sectors, and on both sides the ring went on past it unhindered: nothing nearer at its
    elevation within ``gap`` of its ends (:func:`_side_occluded`). A band cut short by a nearer
    occluder on either side may be road seen through a gap.

    :param ring: (points, fsec, rng, counts, order: the points grouped by bin, span <np.float64:
        n_sec, n_bins, 2>: each band's first and last azimuth in sectors (:func:`_bin_candidates`),
        oz: the sensor's height, NaN if unknown (then no band is narrow), tol, cell_m, gap, width).
    """
    points, fsec, rng, counts, order, span, oz, tol, cell_m, gap, width = ring
    n_sec, n_bins = cand_r.shape
    r, z = cand_r[s, k], cand_z[s, k]
    if np.isnan(oz):
        return False
    need = width / (max(r, 0.1) * 2.0 * np.pi / n_sec)  # in sectors (a finite count at the sensor)
    lo, hi = span[s, k, 0] - s, span[s, k, 1] - s  # relative to sector s's start
    for side in (-1, 1):
        for off in range(1, min(int(need) + 2, n_sec // 2)):
            if hi - lo >= need:
                return False
            ss = wrap_index(s + side * off, n_sec)
            found = False
            for kk in range(max(k - 1, 0), min(k + 2, n_bins)):
                if (
                    np.isnan(cand_r[ss, kk])
                    or abs(cand_z[ss, kk] - z) > tol
                    or abs(cand_r[ss, kk] - r) > cell_m
                ):
                    continue
                a0 = span[ss, kk, 0] - ss + side * off  # relative to sector s's start
                a1 = span[ss, kk, 1] - ss + side * off
                if side < 0 and a1 >= lo - gap:
                    lo, found = min(lo, a0), True
                elif side > 0 and a0 <= hi + gap:
                    hi, found = max(hi, a1), True
            if not found:
                break
    if hi - lo >= need:
        return False
    elev = np.degrees(np.arctan2(z - oz, r))
    r_max = r - 0.5 * cell_m
    grouped = (points, fsec, rng, counts, order, n_bins, cell_m)
    eps = 1e-6  # the windows start just past the band's ends: its own points are no occluder
    return not _side_occluded(*grouped, s + lo - gap, s + lo - eps, elev, r_max, oz) and not (
        _side_occluded(*grouped, s + hi + eps, s + hi + gap, elev, r_max, oz)
    )


@nb.njit(cache=True)
def _grow(
    cand_r, cand_z, banned, ring, seed_z, seed_slope, max_slope, tol, fit_m, fit_frac, grade_change, rise
):  # pragma: no cover
    """Accept ground bins outward along every sector (module doc, step 2).

    :param banned: <np.bool_: n_sec, n_bins> bins that may not be accepted (pruned before).
    :param ring: what :func:`_is_narrow` reads: a narrow band standing more than ``rise`` (m)
        above the sector's line (its last ground while the line is unknown) is something on the
        road, not the road rising.
    :param seed_slope: <np.float64: n_sec> the slope (rise/run) along each sector of the ground
        plane near the ego, which the line test uses while the seed is a sector's only ground;
        NaN: unknown (the line test waits for a second node).
    :return: accepted <np.bool_: n_sec, n_bins>.
    """
    n_sec, n_bins = cand_r.shape
    accepted = np.zeros((n_sec, n_bins), dtype=np.bool_)
    for s in range(n_sec):
        node_r = np.empty(n_bins + 1)
        node_z = np.empty(n_bins + 1)
        node_r[0], node_z[0] = 0.0, seed_z  # the ego stands on the road
        m = 1
        for k in range(n_bins):
            r, z = cand_r[s, k], cand_z[s, k]
            if np.isnan(r) or banned[s, k]:
                continue
            r_l, z_l = node_r[m - 1], node_z[m - 1]
            gap = max(r - r_l, 0.1)
            if abs(z - z_l) > max_slope * gap + tol:  # (i) too steep from the last ground
                continue
            # (ii) the line through the sector's ground over the fit window, slope clipped
            window = max(fit_m, fit_frac * r_l)
            sw = sr = sz = srr = srz = 0.0
            for q in range(m - 1, -1, -1):
                if node_r[q] < r_l - window:
                    break
                sw += 1.0
                sr += node_r[q]
                sz += node_z[q]
                srr += node_r[q] * node_r[q]
                srz += node_r[q] * node_z[q]
            var = srr - sr * sr / sw
            slope = seed_slope[s]  # the seed alone: the near plane's slope, if known
            if sw >= 2.0 and var > 1e-6:
                slope = min(max((srz - sr * sz / sw) / var, -max_slope), max_slope)
            line = z_l if np.isnan(slope) else sz / sw + slope * (r - sr / sw)
            if not np.isnan(slope) and abs(z - line) > tol + grade_change * gap:
                continue
            if z - line > rise and _is_narrow(s, k, cand_r, cand_z, ring):
                continue
            node_r[m], node_z[m] = r, z
            m += 1
            accepted[s, k] = True
    return accepted


@nb.njit(cache=True)
def _profiles(cand_r, cand_z, accepted, seed_z, step, n_prof, reach, slack):  # pragma: no cover - compiled
    """<np.float32: n_sec, n_prof> each sector's ground at ranges 0, step, 2 step, ...

    Piecewise linear through (0, seed_z) and the sector's accepted bins. Past its last accepted
    bin a sector takes the angle-weighted ground of the nearest sectors within ``reach`` on
    either side that are measured that far, give or take ``slack`` (an uphill ring this sector
    missed, road beyond a wall), else its last height.
    """
    n_sec, n_bins = cand_r.shape
    prof = np.empty((n_sec, n_prof), dtype=np.float32)
    r_last = np.zeros(n_sec)
    for s in range(n_sec):
        r0, z0 = 0.0, seed_z
        j = 0
        for k in range(n_bins):
            if not accepted[s, k]:
                continue
            r1, z1 = cand_r[s, k], cand_z[s, k]
            while j < n_prof and j * step <= r1:
                prof[s, j] = z0 + (z1 - z0) * (j * step - r0) / max(r1 - r0, 1e-9)
                j += 1
            r0, z0 = r1, z1
        r_last[s] = r0
        while j < n_prof:
            prof[s, j] = z0
            j += 1
    out = prof.copy()
    r_far = r_last.max()
    for s in range(n_sec):
        for j in range(n_prof):
            r = j * step - slack  # a sector's last height holds for one more bin
            if r <= r_last[s]:
                continue
            left, right = -1, -1
            for off in range(1, reach + 1):
                if left < 0 and r_last[wrap_index(s - off, n_sec)] >= r:
                    left = off
                if right < 0 and r_last[wrap_index(s + off, n_sec)] >= r:
                    right = off
                if left > 0 and right > 0:
                    break
            if left < 0 and right < 0 and r > r_far:
                break  # no sector is measured this far: the rest of the row keeps its last height
            if left > 0 and right > 0:
                w = left / (left + right)  # the right side's weight: larger the farther the left side
                s_l, s_r = wrap_index(s - left, n_sec), wrap_index(s + right, n_sec)
                out[s, j] = (1.0 - w) * prof[s_l, j] + w * prof[s_r, j]
            elif left > 0:
                out[s, j] = prof[wrap_index(s - left, n_sec), j]
            elif right > 0:
                out[s, j] = prof[wrap_index(s + right, n_sec), j]
    return out


@nb.njit(cache=True, inline="always")
def _profile_at(row, r, step):  # pragma: no cover - compiled
    """A profile row <n_prof> at range r (m), linear between its samples, held past its end."""
    f = min(max(r, 0.0) / step, row.shape[0] - 1.0)
    j = min(int(f), row.shape[0] - 2)
    t = f - j
    return (1.0 - t) * row[j] + t * row[j + 1]


@nb.njit(cache=True)
def _own_ground_at(row, r, r_last, step):  # pragma: no cover - compiled
    """A sector's own ground at r: its profile up to its last accepted bin (``r_last``), beyond
    that the line through its last 4 m (a sector cut short on a hill still rises)."""
    if r <= r_last:
        return _profile_at(row, r, step)
    back = max(r_last - 4.0, 0.0)
    end = _profile_at(row, r_last, step)
    slope = (end - _profile_at(row, back, step)) / (r_last - back) if r_last > back else 0.0
    return end + slope * (r - r_last)


@nb.njit(cache=True)
def _outliers(cand_r, cand_z, accepted, prof, step, thr, reach, tilt):  # pragma: no cover - compiled
    """Accepted bins more than ``thr`` above the ground of their neighbouring sectors at their
    range (never below it: the road is the lowest surface, and a neighbour on a car roof is not).

    A neighbour speaks only if its own accepted ground lies on both sides of that range or within
    2 bins of it, and then with its own ground (:func:`_own_ground_at`): past its last bin a
    profile is borrowed from other sectors, often from the bin under test itself, which is no
    evidence. The reference is the median of sectors s-2 .. s+2 if two of them speak; else the
    nearest speaking sector on either side within ``reach``, interpolated by angle, if there is
    one on both sides (a road falling away takes the last rings off the ground in several sectors
    at once, and across that gap the growth may land on a car's roof); else the nearest one on
    one side. Every neighbour's ground is carried over to sector s by the tilt of the ground plane
    near the ego (:func:`estimate_ground_plane`), ``tilt`` <np.float64: n_sec> its slope along
    each sector: on a road that tilts across the sectors, a neighbour 20 deg away at 60 m stands
    0.6 m higher or lower."""
    n_sec, n_bins = cand_r.shape
    out = np.zeros((n_sec, n_bins), dtype=np.bool_)
    vals = np.empty(4)
    count = np.zeros((n_sec, n_bins + 1), dtype=np.int64)  # accepted bins before bin k, per sector
    r_last = np.zeros(n_sec)  # range of each sector's last accepted bin
    for s in range(n_sec):
        for k in range(n_bins):
            count[s, k + 1] = count[s, k] + accepted[s, k]
            if accepted[s, k]:
                r_last[s] = cand_r[s, k]
    for s in range(n_sec):
        for k in range(n_bins):
            if not accepted[s, k]:
                continue
            r = cand_r[s, k]
            q = 0
            near_l = near_r = 0  # the nearest speaking sector's offset on either side (0: none)
            val_l = val_r = 0.0
            for off in range(1, max(reach, 2) + 1):
                if off > 2 and (q >= 2 or (near_l and near_r)):
                    break
                for side in (-1, 1):
                    if off > 2 and (near_l if side < 0 else near_r):
                        continue
                    ss = wrap_index(s + side * off, n_sec)
                    before, after = count[ss, k], count[ss, n_bins] - count[ss, k + 1]
                    if not (
                        (before > 0 and after > 0) or count[ss, min(k + 3, n_bins)] > count[ss, max(k - 2, 0)]
                    ):
                        continue
                    # carried to sector s by the tilt of the ground near the ego
                    v = _own_ground_at(prof[ss], r, r_last[ss], step) + r * (tilt[s] - tilt[ss])
                    if off <= 2:
                        vals[q] = v
                        q += 1
                    if side < 0 and not near_l:
                        near_l, val_l = off, v
                    elif side > 0 and not near_r:
                        near_r, val_r = off, v
            if q >= 2:
                v = np.sort(vals[:q])
                ref = v[q // 2] if q % 2 == 1 else 0.5 * (v[q // 2 - 1] + v[q // 2])
            elif near_l and near_r:
                w = near_l / (near_l + near_r)  # the right side's weight: larger the farther the left
                ref = (1.0 - w) * val_l + w * val_r
            elif near_l or near_r:
                ref = val_l if near_l else val_r
            else:
                continue
            if cand_z[s, k] - ref > thr:
                out[s, k] = True
    return out


@nb.njit(parallel=True, cache=True)
def _height_polar(fsec, rng, prof, step):  # pragma: no cover - compiled
    """Ground height <np.float32: n> at polar coordinates (:func:`_polar_coords`): bilinear in
    (sector centre angle, range) over the profiles; NaN where the coordinates are NaN."""
    n = fsec.shape[0]
    n_sec = prof.shape[0]
    out = np.empty(n, dtype=np.float32)
    for i in nb.prange(n):
        if not (np.isfinite(fsec[i]) and np.isfinite(rng[i])):
            out[i] = np.nan
            continue
        fs = fsec[i] - 0.5  # sector s's profile holds at its centre angle (s + 0.5) dtheta
        if fs < 0.0:
            fs += n_sec
        s0 = int(fs)
        ts = fs - s0
        s0 = wrap_index(s0, n_sec)
        s1 = wrap_index(s0 + 1, n_sec)
        g0, g1 = _profile_at(prof[s0], rng[i], step), _profile_at(prof[s1], rng[i], step)
        out[i] = (1.0 - ts) * g0 + ts * g1
    return out


# ---------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GroundModel:
    """The fitted ground of one sweep.

    :param profile: <np.float32: n_sec, n_prof> ground height (ego z, metres) per sector at ranges
        ``k * step`` from ``origin``; sector s spans azimuths [s, s+1) * 360 / n_sec deg from +x.
    :param accepted: <np.bool_: n_sec, n_bins> bins whose ground was measured (the rest interpolated).
    :param bin_r, bin_z: <np.float64: n_sec, n_bins> range and height of each bin's candidate (NaN: none).
    :param origin: <np.float64: 2> (x, y) the sectors are centred on (the sensor), ego frame.
    :param step: profile sample spacing, metres.
    :param seed_z: the ground height under the sensor the sectors grew from (ego z, metres):
        ``cfg.ground_seed_z_m`` or :func:`estimate_ground_plane`.
    :param face: <np.bool_: n_sec, n_bins> bins whose candidate is a face's foot (never ground).
    """

    profile: np.ndarray
    accepted: np.ndarray
    bin_r: np.ndarray
    bin_z: np.ndarray
    origin: np.ndarray
    step: float
    seed_z: float = 0.0
    face: np.ndarray | None = None

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height <np.float32: n> (ego z, metres) at ego-frame points x, y <n>."""
        x = np.ascontiguousarray(x, dtype=np.float64).ravel()
        y = np.ascontiguousarray(y, dtype=np.float64).ravel()
        fsec, rng = _polar_coords(x, y, float(self.origin[0]), float(self.origin[1]), self.profile.shape[0])
        return _height_polar(fsec, rng, self.profile, self.step)


def ego_box_mask(points: np.ndarray, cfg: DogmConfig) -> np.ndarray:
    """Returns of the ego itself: inside ``cfg.ego_box_x`` x ``cfg.ego_box_y`` at any z.

    :param points: <np.float32: 3, n> ego frame, metres.
    :return: <np.bool_: n>.
    """
    x, y = points[0], points[1]
    return (
        (x >= cfg.ego_box_x[0]) & (x <= cfg.ego_box_x[1]) & (y >= cfg.ego_box_y[0]) & (y <= cfg.ego_box_y[1])
    )


def _as_points(points: np.ndarray) -> np.ndarray:
    points = np.ascontiguousarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[0] != 3:
        raise ValueError(f"points must be <3, n>, got shape {points.shape}")
    return points


def fit_ground(points: np.ndarray, cfg: DogmConfig, origin: np.ndarray | None = None) -> GroundModel:
    """Fit the ground under a sweep (module doc).

    :param points: <np.float32: 3, n> x, y, z in the ego frame, metres.
    :param origin: <2 or 3> the sensor origin in the ego frame (sweeps' ``origin``); the sectors
        are centred there. Default: the ego origin.
    """
    return _fit(_as_points(points), cfg, origin)[0]


def _sector_centres(n_sec: int) -> np.ndarray:
    """<np.float64: n_sec> the centre angle (rad, counter-clockwise from +x) of each sector."""
    return (np.arange(n_sec) + 0.5) * (2.0 * np.pi / n_sec)


#: Bands of neighbouring sectors this far apart in azimuth (sectors: 1 deg at 2 deg, three
#: HDL-32E firings) are one surface when :func:`_is_narrow` joins them: a missed return or two. It
#: is also how far past a band's end :func:`_is_narrow` looks for an occluder of its ring.
NARROW_GAP_SECTORS = 0.5
#: A ring's returns lie within this elevation (deg) of each other: HDL-32E's rings are 1.33 deg
#: apart, so a neighbouring ring is not taken for an occluder (a denser sensor's would be, and the
#: rule then errs toward the road).
RING_DEG = 0.5

#: An ego frame's origin lies within this (m) of the road under it (nuScenes, Lyft: on the road;
#: rear-axle or IMU origins 0.3-0.5 m above it): farther candidates cannot be that road.
SEED_MAX_ABS_M = 3.0


def estimate_ground_plane(
    cand_r: np.ndarray, cand_z: np.ndarray, face: np.ndarray, cfg: DogmConfig
) -> tuple[float, float, float] | None:
    """The ground plane near the sensor, read off the sweep's own ground candidates: its height
    under the sensor (the seed of the growth) and its gradient (the road's tilt in the ego frame:
    a pitched or rolled ego, or a grade in a level one).

    The candidates (lowest supported band per bin, :func:`_bin_candidates`) that are no face's
    foot, lie ``cfg.ground_seed_range_m`` from the sensor (nearer, the ego's body hides the
    road; farther, the ground may have turned) and within ``SEED_MAX_ABS_M`` of the ego
    origin. Their lowest dense band (the lowest 0.3 m window holding at least half as many
    candidates as the fullest one: the road, not a car roof or a raised verge, which sit
    higher; not a lone pit) starts a robust plane fit (three rounds of
    least squares, keeping candidates within 0.3, 0.2, 0.15 m), evaluated under the sensor. A
    plane steeper than ``ground_max_slope`` falls back to the band's median: the sweep then
    does not show one road plane near the ego.

    :param cand_r, cand_z: <np.float64: n_sec, n_bins> range and height (ego z, m) per bin, NaN: none.
    :param face: <np.bool_: n_sec, n_bins>.
    :return: (z under the sensor m, dz/dx, dz/dy) in the ego frame, the gradient 0 where the
        fallback applies; None where fewer than 8 candidates qualify.
    """
    lo, hi = cfg.ground_seed_range_m
    sel = np.isfinite(cand_r) & ~face & (cand_r >= lo) & (cand_r <= hi) & (np.abs(cand_z) <= SEED_MAX_ABS_M)
    if sel.sum() < 8:
        return None
    theta = _sector_centres(cand_r.shape[0])[np.nonzero(sel)[0]]
    r, z = cand_r[sel], cand_z[sel]
    x, y = r * np.cos(theta), r * np.sin(theta)
    zs = np.sort(z)
    counts = np.searchsorted(zs, zs + 0.3, side="right") - np.arange(zs.size)
    first = int(np.argmax(counts >= 0.5 * counts.max()))
    band = zs[first : first + counts[first]]
    z0 = float(np.median(band))
    keep = np.abs(z - z0) < 0.3
    coef = np.array([z0, 0.0, 0.0])
    A = np.stack([np.ones_like(x), x, y], axis=1)
    for tol in (0.3, 0.2, 0.15):
        if keep.sum() < 3:
            break
        coef, *_ = np.linalg.lstsq(A[keep], z[keep], rcond=None)
        keep = np.abs(A @ coef - z) < tol
    if np.hypot(coef[1], coef[2]) > cfg.ground_max_slope:
        return z0, 0.0, 0.0
    return float(coef[0]), float(coef[1]), float(coef[2])


def _fit(points: np.ndarray, cfg: DogmConfig, origin) -> tuple[GroundModel, np.ndarray, np.ndarray]:
    """:func:`fit_ground`, also returning the points' polar coordinates for reuse."""
    o = np.zeros(2) if origin is None else np.asarray(origin, dtype=np.float64)[:2]
    n_sec = int(round(360.0 / cfg.ground_sector_deg))
    cell_m = float(cfg.ground_cell_m)
    n_bins = int(np.ceil(cfg.max_range_m / cell_m)) + 1
    fsec, rng = _polar_coords(points[0].astype(np.float64), points[1].astype(np.float64), o[0], o[1], n_sec)
    use = np.isfinite(points).all(axis=0) & ~ego_box_mask(points, cfg)
    cand_r, cand_z, face, span, counts, order = _bin_candidates(
        points,
        fsec,
        rng,
        use,
        n_sec,
        n_bins,
        cell_m,
        float(cfg.ground_tol_m),
        float(cfg.obstacle_min_height_m),
    )
    step = cell_m / 4.0
    n_prof = int(np.ceil(n_bins * cell_m / step)) + 2
    plane = estimate_ground_plane(cand_r, cand_z, face, cfg)
    theta = _sector_centres(n_sec)
    tilt = np.zeros(n_sec) if plane is None else plane[1] * np.cos(theta) + plane[2] * np.sin(theta)
    if cfg.ground_seed_z_m is not None:
        seed = float(cfg.ground_seed_z_m)
    else:
        seed = 0.0 if plane is None else plane[0]  # too little ground near the ego: the ego origin's z
    # ground never grows onto a car body or a wall's foot; but a foot level with the seed, near
    # the ego, is the road in front of a face that stands in the same bin
    level = (cand_r <= cfg.ground_seed_range_m[1]) & (np.abs(cand_z - seed) <= cfg.ground_tol_m)
    banned = face & ~level
    reach = max(1, int(round(20.0 / cfg.ground_sector_deg)))  # lateral fill up to 20 deg away
    oz = float(origin[2]) if origin is not None and len(origin) > 2 else np.nan
    ring = (
        points,
        fsec,
        rng,
        counts,
        order,
        span,
        oz,
        float(cfg.ground_tol_m),
        cell_m,
        NARROW_GAP_SECTORS,
        float(cfg.ground_min_width_m),
    )
    args = (
        ring,
        seed,
        np.full(n_sec, np.nan) if plane is None else tilt,  # the seed's line: unknown without a plane
        float(cfg.ground_max_slope),
        float(cfg.ground_tol_m),
        float(cfg.ground_search_m),
        float(cfg.ground_search_frac),
        float(cfg.ground_grade_change),
        float(cfg.obstacle_min_height_m),
    )
    accepted = _grow(cand_r, cand_z, banned, *args)
    prof = _profiles(cand_r, cand_z, accepted, seed, step, n_prof, reach, cell_m)
    for _ in range(2):  # prune outliers against the neighbouring sectors, regrow without them
        out = _outliers(cand_r, cand_z, accepted, prof, step, float(cfg.ground_outlier_m), reach, tilt)
        if not out.any():
            break
        banned |= out
        accepted = _grow(cand_r, cand_z, banned, *args)
        prof = _profiles(cand_r, cand_z, accepted, seed, step, n_prof, reach, cell_m)
    model = GroundModel(
        profile=prof,
        accepted=accepted,
        bin_r=cand_r,
        bin_z=cand_z,
        origin=o,
        step=step,
        seed_z=seed,
        face=face,
    )
    return model, fsec, rng


def height_above_ground(points: np.ndarray, cfg: DogmConfig, origin: np.ndarray | None = None) -> np.ndarray:
    """Height of every point above the local ground.

    :param points: <np.float32: 3, n> x, y, z in the ego frame, metres.
    :param cfg: uses the ``ground_*`` settings, ``ego_box_x/_y`` and ``max_range_m``.
    :param origin: the sensor origin in the ego frame (see :func:`fit_ground`).
    :return: <np.float32: n> metres, positive above the road; NaN for non-finite points.
    """
    points = _as_points(points)
    model, fsec, rng = _fit(points, cfg, origin)
    return points[2] - _height_polar(fsec, rng, model.profile, model.step)


def classify_returns(sweep: LidarSweep, cfg: DogmConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a sweep into obstacle and ground returns.

    Obstacles lie ``cfg.obstacle_min_height_m < h < cfg.obstacle_max_height_m`` above the local
    ground, ground returns ``|h| <= cfg.ground_band_m``; the ego's own returns (inside its box,
    any z) and non-finite points are neither. Returns between the two bands, far below the road
    (multipath) or above ``obstacle_max_height_m`` (canopies, bridges) are neither as well.

    :param sweep: points <np.float32: 3, n> in the ego frame, sensor origin <3>.
    :return: (obstacle <np.bool_: n>, ground <np.bool_: n>, height <np.float32: n> metres).
    """
    points = _as_points(sweep.points)
    height = height_above_ground(points, cfg, sweep.origin)
    keep = ~ego_box_mask(points, cfg) & np.isfinite(height)
    obstacle = keep & (height > cfg.obstacle_min_height_m) & (height < cfg.obstacle_max_height_m)
    ground = keep & (np.abs(height) <= cfg.ground_band_m)
    return obstacle, ground, height

"""Steps 2-4 of the ground model (:mod:`dogm_filter.ground`): grow, prune, profile (Numba).

Each sector's ground grows outward from the seed under the ego, bin by bin (:func:`grow_ground`,
with the narrow-rise test :func:`_is_narrow`); bins far above their neighbouring sectors'
ground are found for pruning (:func:`ground_outliers`); the accepted bins become one profile per
sector (:func:`sector_profiles`), which :func:`height_polar` interpolates at any point.
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

from .polar import wrap_index

#: A ring's returns lie within this elevation (deg) of each other: HDL-32E's rings are 1.33 deg
#: apart, so a neighbouring ring is not taken for an occluder (a denser sensor's would be, and the
#: rule then errs toward the road).
RING_DEG = 0.5


class PointsByBin(NamedTuple):
    """The sweep's points grouped by ground bin, as :func:`~dogm_filter.ground_bins.bin_candidates`
    gives them: bin b = s * n_bins + k holds points ``order[counts[b]:counts[b + 1]]``."""

    points: np.ndarray  #: <np.float32: 3, n> ego frame, metres
    fsec: np.ndarray  #: <np.float64: n> fractional sector of each point
    rng: np.ndarray  #: <np.float64: n> planar range from the sensor, metres
    counts: np.ndarray  #: <np.int64: n_sec * n_bins + 1>
    order: np.ndarray  #: <np.int64: m>
    span: np.ndarray  #: <np.float64: n_sec, n_bins, 2> each bin's band's first and last azimuth (sectors)


@nb.njit(cache=True)
def _side_occluded(bins, n_bins, cell_m, a0, a1, elev, r_max, oz):  # pragma: no cover - compiled
    """Whether a point (:class:`PointsByBin`, in ``n_bins`` bins of ``cell_m`` per sector) nearer
    than ``r_max`` (m) lies in azimuths [a0, a1) (sectors, unwrapped: may pass 0 or n_sec) within
    RING_DEG of elevation ``elev`` (deg, from the sensor at height ``oz``): the ring there met an
    occluder. Reads only the bins that can hold one."""
    points, fsec, rng, counts, order = bins.points, bins.fsec, bins.rng, bins.counts, bins.order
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
def _is_narrow(s, k, cand_r, cand_z, bins, narrow):  # pragma: no cover - compiled
    """Whether bin (s, k)'s band is what a ring crossed on something narrow standing on the road
    (a cyclist, a post), not the road rising (ground's module doc, step 2): joined with the bands
    of the neighbouring sectors at its height and range (within ``tol`` and ``cell_m``; the next
    at most ``gap`` sectors of azimuth away), it spans less than ``min_width`` metres across the
    sectors, and on both sides the ring went on past it unhindered: nothing nearer at its
    elevation within ``gap`` of its ends (:func:`_side_occluded`). A band cut short by a nearer
    occluder on either side may be road seen through a gap.

    :param bins: :class:`PointsByBin`, the bands' azimuths included.
    :param narrow: :class:`~dogm_filter.kernel_params.NarrowRule`; its ``sensor_z`` NaN (unknown):
        no band is narrow.
    """
    span = bins.span
    oz, tol, cell_m, gap, width = narrow.sensor_z, narrow.tol, narrow.cell_m, narrow.gap, narrow.min_width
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
    eps = 1e-6  # the windows start just past the band's ends: its own points are no occluder
    return not _side_occluded(bins, n_bins, cell_m, s + lo - gap, s + lo - eps, elev, r_max, oz) and not (
        _side_occluded(bins, n_bins, cell_m, s + hi + eps, s + hi + gap, elev, r_max, oz)
    )


@nb.njit(cache=True)
def grow_ground(cand_r, cand_z, banned, bins, narrow, seed_slope, rules):  # pragma: no cover - compiled
    """Accept ground bins outward along every sector (ground's module doc, step 2).

    :param cand_r, cand_z: <np.float64: n_sec, n_bins> range and height (m) of each bin's
        candidate, NaN: none (:func:`~dogm_filter.ground_bins.bin_candidates`).
    :param banned: <np.bool_: n_sec, n_bins> bins that may not be accepted (pruned before).
    :param bins, narrow: what :func:`_is_narrow` reads: a narrow band standing more than
        ``rules.rise`` (m) above the sector's line (its last ground while the line is unknown) is
        something on the road, not the road rising.
    :param seed_slope: <np.float64: n_sec> the slope (rise/run) along each sector of the ground
        plane near the ego, which the line test uses while the seed is a sector's only ground;
        NaN: unknown (the line test waits for a second node).
    :param rules: :class:`~dogm_filter.kernel_params.GrowthRules`.
    :return: accepted <np.bool_: n_sec, n_bins>.
    """
    seed_z, max_slope, tol = rules.seed_z, rules.max_slope, rules.tol
    fit_m, fit_frac, grade_change, rise = rules.fit_m, rules.fit_frac, rules.grade_change, rules.rise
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
            if z - line > rise and _is_narrow(s, k, cand_r, cand_z, bins, narrow):
                continue
            node_r[m], node_z[m] = r, z
            m += 1
            accepted[s, k] = True
    return accepted


@nb.njit(parallel=True, cache=True)
def sector_profiles(cand_r, cand_z, accepted, seed_z, step, n_prof, reach, slack):  # pragma: no cover
    """<np.float32: n_sec, n_prof> each sector's ground at ranges 0, step, 2 step, ... (m)

    Piecewise linear through (0, seed_z) and the sector's accepted bins. Past its last accepted
    bin a sector takes the angle-weighted ground of the nearest sectors within ``reach`` on
    either side that are measured that far, give or take ``slack`` (an uphill ring this sector
    missed, road beyond a wall), else its last height.
    """
    n_sec, n_bins = cand_r.shape
    prof = np.empty((n_sec, n_prof), dtype=np.float32)
    r_last = np.zeros(n_sec)
    for s in nb.prange(n_sec):  # the sectors are independent, in both passes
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
    for s in nb.prange(n_sec):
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


@nb.njit(parallel=True, cache=True)
def ground_outliers(cand_r, cand_z, accepted, prof, step, thr, reach, tilt):  # pragma: no cover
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
    near the ego (:func:`~dogm_filter.ground.estimate_ground_plane`), ``tilt`` <np.float64: n_sec>
    its slope along each sector: on a road that tilts across the sectors, a neighbour 20 deg away
    at 60 m stands 0.6 m higher or lower."""
    n_sec, n_bins = cand_r.shape
    out = np.zeros((n_sec, n_bins), dtype=np.bool_)
    count = np.zeros((n_sec, n_bins + 1), dtype=np.int64)  # accepted bins before bin k, per sector
    r_last = np.zeros(n_sec)  # range of each sector's last accepted bin
    for s in range(n_sec):
        for k in range(n_bins):
            count[s, k + 1] = count[s, k] + accepted[s, k]
            if accepted[s, k]:
                r_last[s] = cand_r[s, k]
    for s in nb.prange(n_sec):  # each sector writes its own row of out
        vals = np.empty(4)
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
def height_polar(fsec, rng, prof, step):  # pragma: no cover - compiled
    """Ground height <np.float32: n> (m) at polar coordinates (:func:`~dogm_filter.polar.polar_coords`):
    bilinear in (sector centre angle, range) over the profiles ``prof`` <np.float32: n_sec,
    n_prof>, sampled every ``step`` metres; NaN where the coordinates are NaN."""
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

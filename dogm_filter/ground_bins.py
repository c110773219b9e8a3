"""Step 1 of the ground model (:mod:`dogm_filter.ground`): the ground candidate of every polar bin.

A bin is ``ground_sector_deg`` of azimuth by ``ground_cell_m`` of range about the sensor. Its
candidate is the mean of its lowest *supported* band: the lowest height that ``min(3, n)`` of
its points lie within ``ground_tol_m`` above, so that a lone multipath return below the road
does not drag the ground down, and a wall standing on visible road offers the road. A band
with a body standing on it (or a torso above too few legs to form a band) is a face's foot,
which never becomes ground. Everything here is a Numba kernel; any finite or non-finite input
is safe: an index is formed only from a range-checked float.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def _group_by_bin(fsec, rng, use, n_sec, n_bins, cell_m):  # pragma: no cover - compiled
    """The points grouped by bin (counting sort, O(n)); points past the last bin, or not in
    ``use``, in none.

    :return: (counts <np.int64: n_sec * n_bins + 1>, order <np.int64: m>): bin
        b = s * n_bins + k holds points ``order[counts[b]:counts[b + 1]]``, in increasing index.
    """
    n = use.shape[0]
    cell = np.full(n, -1, dtype=np.int64)
    counts = np.zeros(n_sec * n_bins + 1, dtype=np.int64)
    r_end = n_bins * cell_m
    for i in range(n):
        if not use[i] or not (rng[i] < r_end) or not (0.0 <= fsec[i] < n_sec):  # NaN fails too
            continue
        k = min(int(rng[i] / cell_m), n_bins - 1)
        cell[i] = min(int(fsec[i]), n_sec - 1) * n_bins + k
        counts[cell[i] + 1] += 1
    for k in range(n_sec * n_bins):
        counts[k + 1] += counts[k]
    fill = counts[:-1].copy()
    order = np.empty(counts[-1], dtype=np.int64)
    for i in range(n):
        if cell[i] >= 0:
            order[fill[cell[i]]] = i
            fill[cell[i]] += 1
    return counts, order


@nb.njit(cache=True)
def _lowest_band(points, fsec, rng, order, lo, hi, tol):  # pragma: no cover - compiled
    """The lowest supported band of the points ``order[lo:hi]`` (one bin's): the lowest height
    that ``min(3, hi - lo)`` of them lie within ``tol`` (m) above; an unsupported lowest point is
    an outlier below the road, dropped for the next one up (8 tries).

    :return: (found, z, r, r_near, a_lo, a_hi): the band's mean height and range (m), its
        nearest point's range, its first and last azimuth (fractional sector).
    """
    need = min(3, hi - lo)
    floor = -np.inf
    for _attempt in range(8):
        zmin = np.inf
        for q in range(lo, hi):
            z = points[2, order[q]]
            if floor < z < zmin:
                zmin = z
        if zmin == np.inf:
            break
        sz, sr, cnt = 0.0, 0.0, 0
        r_near = np.inf
        a_lo, a_hi = np.inf, -np.inf
        for q in range(lo, hi):
            z = points[2, order[q]]
            if zmin <= z <= zmin + tol:
                sz += z
                sr += rng[order[q]]
                cnt += 1
                r_near = min(r_near, rng[order[q]])
                a_lo, a_hi = min(a_lo, fsec[order[q]]), max(a_hi, fsec[order[q]])
        if cnt >= need:
            return True, sz / cnt, sr / cnt, r_near, a_lo, a_hi
        floor = zmin
    return False, np.nan, np.nan, np.inf, np.inf, -np.inf


@nb.njit(cache=True)
def _is_face_foot(points, rng, order, lo, hi, zc, rc, r_near, h_face):  # pragma: no cover - compiled
    """Whether a band at height ``zc`` and range ``rc`` (nearest point ``r_near``) of the points
    ``order[lo:hi]`` is a vertical face's foot: >= 3 points more than ``h_face`` (m) above it no
    farther than its nearest point (+ 0.1 m: a car's lower body, a wall's foot, with no road in
    front of them in the bin; road in front of a car in the same bin is not one), or >= 2 points
    more than ``h_face`` below it within 0.3 m of its range (a torso whose legs were too few to
    count as a band)."""
    above = below = 0
    for q in range(lo, hi):
        z, r = points[2, order[q]], rng[order[q]]
        if z > zc + h_face and r <= r_near + 0.1:
            above += 1
        elif z < zc - h_face and abs(r - rc) <= 0.3:
            below += 1
    return above >= 3 or below >= 2


@nb.njit(parallel=True, cache=True)
def bin_candidates(points, fsec, rng, use, n_sec, n_bins, cell_m, tol, h_face):  # pragma: no cover
    """Ground candidate per (sector, range bin), and whether it is the foot of a vertical face.

    :param points: <np.float32: 3, n> ego frame, metres; ``fsec``, ``rng`` <np.float64: n> their
        polar coordinates (:func:`~dogm_filter.polar.polar_coords`); ``use`` <np.bool_: n> points
        that may be ground. Points past the last bin offer no ground (their index is never
        formed: any finite input is safe).
    :param n_sec, n_bins, cell_m: sectors, range bins and the bins' length (m).
    :param tol: ``ground_tol_m``: a band's height spread (m).
    :param h_face: height (m) that points must stand above (below) a candidate, at its range, to
        make it a face's foot (a ledge on top of one): :func:`_is_face_foot`.
    :return: (r <np.float64: n_sec, n_bins>, z <same>, face <np.bool_: n_sec, n_bins>, span
        <np.float64: n_sec, n_bins, 2>): range and height of the mean of the lowest supported band
        of each bin (:func:`_lowest_band`), NaN where a bin has no candidate; ``face`` where the
        band is a face's foot; ``span`` the band's first and last azimuth (fractional sector);
        and the points grouped by bin, (counts <np.int64: n_sec * n_bins + 1>, order <np.int64>):
        bin b = s * n_bins + k holds points ``order[counts[b]:counts[b + 1]]``.
    """
    counts, order = _group_by_bin(fsec, rng, use, n_sec, n_bins, cell_m)
    cand_r = np.full((n_sec, n_bins), np.nan)
    cand_z = np.full((n_sec, n_bins), np.nan)
    face = np.zeros((n_sec, n_bins), dtype=np.bool_)
    span = np.full((n_sec, n_bins, 2), np.nan)
    for b in nb.prange(n_sec * n_bins):  # each bin reads its own points and writes its own cells
        lo, hi = counts[b], counts[b + 1]
        if hi - lo == 0:
            continue
        found, zc, rc, r_near, a_lo, a_hi = _lowest_band(points, fsec, rng, order, lo, hi, tol)
        if not found:
            continue
        s, k = b // n_bins, b % n_bins
        cand_r[s, k] = rc
        cand_z[s, k] = zc
        span[s, k, 0] = a_lo
        span[s, k, 1] = a_hi
        face[s, k] = _is_face_foot(points, rng, order, lo, hi, zc, rc, r_near, h_face)
    return cand_r, cand_z, face, span, counts, order

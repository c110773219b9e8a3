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
   (grid, scan size, sensor origin); the lookup is a fused Numba kernel that also clamps (one
   pass over the grid, where ``cv2.remap`` would need a second to clamp), and skips cells past
   every beam's last mass without reading the scan. Past ``max_range_m`` the zero column fades
   the masses to unknown over one bin.
4. Cells inside the ego box are set unknown: the sensor cannot see the road under the car, and
   the ego must not appear as occupied (docs/design.md: the ego is never a vehicle cell), nor as
   measured free. Masses are clamped to ``[mass_eps, 1 - mass_eps]`` with
   ``m_occ + m_free <= 1 - mass_eps``, so that the filter's conflict K never reaches 1.

Unknown is ``1 - m_occ - m_free`` (both at ``mass_eps``: "nothing measured"). Any finite or
non-finite point is safe: floats are range-checked before they become indices. Step 1 is
:mod:`dogm_filter.ground`, step 2's kernels are :mod:`dogm_filter.scan_fill`, steps 3 and 4 are
here.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numba as nb
import numpy as np

from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.records import LidarSweep

from .config import DogmConfig
from .ground import classify_returns
from .kernel_params import GridGeometry, ScanEvidence, ScanGeometry
from .scan_fill import fill_scan


# ---------------------------------------------------------------------------------------------
# polar scan -> Cartesian grid (Numba)
# ---------------------------------------------------------------------------------------------
class ScanLookup(NamedTuple):
    """Per grid cell, where its centre lies in the polar scan (:func:`_lookup_tables`)."""

    row: np.ndarray  #: <np.int16: H, W> scan row of the tap at or below the centre's angle; -1: unknown cell
    col: np.ndarray  #: <np.int16: H, W> scan column of the tap at or below the centre's range
    w_col: np.ndarray  #: <np.uint8: H, W> fractional offset to the next column, in 1/256
    w_row: np.ndarray  #: <np.uint8: H, W> fractional offset to the next row, in 1/256


@nb.njit(parallel=True, cache=True, fastmath=True)
def _to_grid(scan, last, lookup, eps):  # pragma: no cover - compiled
    """Bilinear lookup of the polar scan at every cell, clamped; fused so the grid is written once.

    :param scan: <np.float32: n_beams + 2, n_range + 2, 3>, ``last`` <np.int32: n_beams + 2>
        (:func:`polar_scan`).
    :param lookup: :class:`ScanLookup`: row -1 where the cell is unknown (ego box, beyond the scan).
    :return: (m_occ, m_free) <np.float32: H, W> in [eps, 1 - eps], m_occ + m_free <= 1 - eps.
    """
    row, col, w_col, w_row = lookup.row, lookup.col, lookup.w_col, lookup.w_row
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
def _cells_near(points, mask, grid, radius):  # pragma: no cover - compiled
    """Flat indices (ascending, unique) of the cells whose centre lies within ``radius`` (m) of a
    point of ``points`` <np.float32: 3, n> (ego frame) with ``mask`` <np.bool_: n> set.

    :param grid: :class:`~dogm_filter.kernel_params.GridGeometry`, as the particle kernels take it.
    """
    x0, y0, res, H, W = grid.x0, grid.y0, grid.res, grid.rows, grid.cols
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
def _sample_channel(scan, channel, cells, lookup, eps):  # pragma: no cover - compiled
    """One channel of the polar scan at the given flat cells <np.int64: k>, bilinear as
    :func:`_to_grid` (``lookup`` a :class:`ScanLookup`), clamped to ``[0, 1 - eps]``:
    <np.float32: k>."""
    row, col, w_col, w_row = lookup.row, lookup.col, lookup.w_col, lookup.w_row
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
) -> ScanLookup:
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
    return ScanLookup(row, col, wu.astype(np.uint8), wv.astype(np.uint8))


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
    last, lone = fill_scan(scan, points, obstacle, ground, ScanGeometry.of(cfg, origin), ScanEvidence.of(cfg))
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
    lookup = _lookup_tables(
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
    occ, free = _to_grid(scan, last, lookup, float(cfg.mass_eps))
    top_surface = np.zeros(0, dtype=np.int64)
    top_occ = np.zeros(0, dtype=np.float32)
    if lone.any():
        points = np.ascontiguousarray(sweep.points, dtype=np.float32).reshape(3, -1)
        # the Gaussian's reach in range and one tap; across the beam the mass spreads by about
        # 0.5 deg (spread + bilinear), wider than this past ~45 m: there its edges are cut off
        radius = 3.0 * cfg.range_sigma_m + grid.resolution
        near = _cells_near(points, lone, GridGeometry.of(grid), radius)
        mass = _sample_channel(scan, 2, near, lookup, float(cfg.mass_eps))
        keep = mass > cfg.mass_eps
        top_surface, top_occ = near[keep], mass[keep]
    return Measurement(occ, free, top_surface, top_occ)

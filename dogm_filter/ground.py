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
   nearer sides and is kept (``ground_growth._is_narrow``).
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

Everything per point or per bin runs in Numba kernels: :mod:`dogm_filter.ground_bins` (step 1)
and :mod:`dogm_filter.ground_growth` (steps 2-4), in polar coordinates (:mod:`dogm_filter.polar`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dogmflow.datasets.records import LidarSweep

from .config import DogmConfig
from .ground_bins import bin_candidates
from .ground_growth import PointsByBin, ground_outliers, grow_ground, height_polar, sector_profiles
from .kernel_params import GrowthRules, NarrowRule
from .polar import polar_coords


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
        fsec, rng = polar_coords(x, y, float(self.origin[0]), float(self.origin[1]), self.profile.shape[0])
        return height_polar(fsec, rng, self.profile, self.step)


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


#: An ego frame's origin lies within this (m) of the road under it (nuScenes, Lyft: on the road;
#: rear-axle or IMU origins 0.3-0.5 m above it): farther candidates cannot be that road.
SEED_MAX_ABS_M = 3.0


def estimate_ground_plane(
    cand_r: np.ndarray, cand_z: np.ndarray, face: np.ndarray, cfg: DogmConfig
) -> tuple[float, float, float] | None:
    """The ground plane near the sensor, read off the sweep's own ground candidates: its height
    under the sensor (the seed of the growth) and its gradient (the road's tilt in the ego frame:
    a pitched or rolled ego, or a grade in a level one).

    The candidates (lowest supported band per bin, :func:`~dogm_filter.ground_bins.bin_candidates`)
    that are no face's foot, lie ``cfg.ground_seed_range_m`` from the sensor (nearer, the ego's
    body hides the road; farther, the ground may have turned) and within ``SEED_MAX_ABS_M`` of
    the ego origin. Their lowest dense band (the lowest 0.3 m window holding at least half as many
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
    fsec, rng = polar_coords(points[0].astype(np.float64), points[1].astype(np.float64), o[0], o[1], n_sec)
    use = np.isfinite(points).all(axis=0) & ~ego_box_mask(points, cfg)
    tol, h_face = float(cfg.ground_tol_m), float(cfg.obstacle_min_height_m)
    cand_r, cand_z, face, span, counts, order = bin_candidates(
        points, fsec, rng, use, n_sec, n_bins, cell_m, tol, h_face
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
    bins = PointsByBin(points, fsec, rng, counts, order, span)
    narrow = NarrowRule.of(cfg, oz)
    seed_slope = np.full(n_sec, np.nan) if plane is None else tilt  # the seed's line: unknown without a plane
    rules = GrowthRules.of(cfg, seed)
    accepted = grow_ground(cand_r, cand_z, banned, bins, narrow, seed_slope, rules)
    prof = sector_profiles(cand_r, cand_z, accepted, seed, step, n_prof, reach, cell_m)
    for _ in range(2):  # prune outliers against the neighbouring sectors, regrow without them
        out = ground_outliers(cand_r, cand_z, accepted, prof, step, float(cfg.ground_outlier_m), reach, tilt)
        if not out.any():
            break
        banned |= out
        accepted = grow_ground(cand_r, cand_z, banned, bins, narrow, seed_slope, rules)
        prof = sector_profiles(cand_r, cand_z, accepted, seed, step, n_prof, reach, cell_m)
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
    return points[2] - height_polar(fsec, rng, model.profile, model.step)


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

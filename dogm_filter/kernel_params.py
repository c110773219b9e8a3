"""The Numba kernels' settings, grouped by meaning: NamedTuples of float64 and int64 scalars.

The particle kernels (:mod:`dogm_filter.particles`, and their NumPy twin
:mod:`dogm_filter.reference`), the polar scan (:mod:`dogm_filter.scan_fill`) and the ground
growth (:mod:`dogm_filter.ground_growth`) take these instead of long lists of positional
scalars. Numba types a NamedTuple by its class and its fields' types, so each is built here, at
the boundary, with every field cast to ``float`` or ``int``: a field that arrived as a NumPy
float32 or a JSON int would compile a second version of a kernel and round differently in it.
The classes hold no Numba code, so the NumPy reference imports them without Numba.

Numba's on-disk cache notices an edit to a kernel's own file only: after reordering or
retyping the fields of a class here without touching the kernels, delete
``dogm_filter/__pycache__`` (a cached kernel would read the fields by their old places).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from dogmflow.datasets.grid import GridSpec

from .config import DogmConfig


class GridGeometry(NamedTuple):
    """The grid as the kernels restate :class:`~datasets.grid.GridSpec`: the centre of cell (r, c)
    is ``(x0 - r * res, y0 - c * res)`` and cells are flattened ``r * cols + c``."""

    x0: float  #: ego x of cell (0, 0)'s centre, metres
    y0: float  #: ego y of cell (0, 0)'s centre, metres
    res: float  #: metres per cell
    rows: int  #: H, cells along x
    cols: int  #: W, cells along y

    @classmethod
    def of(cls, grid: GridSpec) -> GridGeometry:
        x0, y0 = grid.metres_from_cell(0, 0)
        return cls(float(x0), float(y0), float(grid.resolution), int(grid.rows), int(grid.cols))


class MotionModel(NamedTuple):
    """The prediction of one sweep: constant velocity, noise, survival (``particles.predict``)."""

    dt: float  #: seconds since the last sweep
    sigma_pos: float  #: position noise of this sweep, metres (``sigma_pos_m * sqrt(dt)``)
    sigma_vel: float  #: velocity noise of this sweep, m/s (``sigma_accel_mps2 * dt``)
    p_survival: float  #: persistence probability p_S
    max_speed: float  #: predicted speeds are clipped to this, m/s

    @classmethod
    def of(cls, cfg: DogmConfig, dt: float) -> MotionModel:
        return cls(
            float(dt),
            float(cfg.sigma_pos_m * math.sqrt(dt)),
            float(cfg.sigma_accel_mps2 * dt),
            float(cfg.p_survival),
            float(cfg.max_speed_mps),
        )


class MassUpdate(NamedTuple):
    """The per-cell Dempster-Shafer update of one sweep and its persistent / newborn split
    (``particles.update_cells``): the decays are the per-second ones raised to ``dt``."""

    free_decay: float  #: factor on the last posterior free mass
    unobserved_decay: float  #: factor on the predicted occupied mass of unobserved cells
    unseen_free_decay: float  #: factor on the predicted free mass of cells not seen free
    unobserved_mass: float  #: a cell with z_occ + z_free (or z_free) below this is unobserved (unseen free)
    p_birth: float  #: birth probability p_B: the share of new occupied mass given to newborns
    max_cell_mass: float  #: cap of the predicted occupied mass per cell

    @classmethod
    def of(cls, cfg: DogmConfig, dt: float) -> MassUpdate:
        return cls(
            float(cfg.free_decay_per_s**dt),
            float(cfg.unobserved_decay_per_s**dt),
            float(cfg.unseen_free_decay_per_s**dt),
            float(cfg.unobserved_mass),
            float(cfg.p_birth),
            float(cfg.max_cell_mass),
        )


class VelocityMoments(NamedTuple):
    """Which particles count toward a cell's velocity moments (``particles.update_cells``)."""

    min_speed: float  #: m/s: the ``fast`` share counts aged particles faster than this
    min_age: int  #: sweeps a particle must have survived before its velocity counts

    @classmethod
    def of(cls, cfg: DogmConfig) -> VelocityMoments:
        return cls(float(cfg.dynamic_min_speed_mps), int(cfg.velocity_min_age))


class BirthModel(NamedTuple):
    """The velocity draw of newborn particles (``particles.births``)."""

    sigma_vel: float  #: newborn velocity spread per axis, m/s
    max_speed: float  #: newborn speeds are clipped to this, m/s

    @classmethod
    def of(cls, cfg: DogmConfig) -> BirthModel:
        return cls(float(cfg.sigma_birth_vel_mps), float(cfg.max_speed_mps))


class ScanGeometry(NamedTuple):
    """Where the polar scan lies and how a return maps to its beams and range bins
    (``scan_fill.fill_scan``); the beam count is the scan's."""

    origin_x: float  #: sensor x, ego frame, metres
    origin_y: float  #: sensor y, ego frame, metres
    origin_z: float  #: sensor z, ego frame, metres
    range_bin: float  #: metres per range bin
    max_range: float  #: metres: farther returns and cells are unknown
    spread: int  #: a return counts for the beams j - spread .. j + spread around its own beam j

    @classmethod
    def of(cls, cfg: DogmConfig, origin: np.ndarray) -> ScanGeometry:
        """:param origin: <3> the sensor origin in the ego frame (a sweep's ``origin``)."""
        spread = int(np.floor(cfg.return_spread_deg / cfg.beam_angle_deg + 1e-9))
        return cls(
            float(origin[0]),
            float(origin[1]),
            float(origin[2]),
            float(cfg.range_bin_m),
            float(cfg.max_range_m),
            spread,
        )


class ScanEvidence(NamedTuple):
    """What a return proves in the polar scan (``scan_fill.fill_scan``; measurement's module doc)."""

    range_sigma: float  #: metres: spread of the occupied mass about a return (Gaussian in range)
    p_occupied: float  #: occupied mass at a return
    p_free: float  #: free mass along a beam before its first return
    clear_height: float  #: metres: a ray this low over the ground proves it clear of obstacles
    ground_free_max: float  #: metres: the longest free stretch one ground return proves
    obstacle_depth: float  #: metres behind a beam's first obstacle: its depth, occupied
    top_surface_depth: float  #: metres behind it: a lone return from obstacle_depth to here is a top surface
    surface_chain: float  #: returns closer in range than this share of it are one surface

    @classmethod
    def of(cls, cfg: DogmConfig) -> ScanEvidence:
        return cls(
            float(cfg.range_sigma_m),
            float(cfg.p_occupied),
            float(cfg.p_free),
            float(cfg.obstacle_min_height_m),
            float(cfg.ground_free_max_m),
            float(cfg.obstacle_depth_m),
            float(cfg.top_surface_depth_m),
            float(cfg.surface_chain_frac),
        )


#: Bands of neighbouring sectors this far apart in azimuth (sectors: 1 deg at 2 deg, three
#: HDL-32E firings) are one surface when the narrow-rise test joins them: a missed return or two.
#: It is also how far past a band's end the test looks for an occluder of its ring.
NARROW_GAP_SECTORS = 0.5


class GrowthRules(NamedTuple):
    """How a sector's ground grows outward, bin by bin (``ground_growth.grow_ground``; ground's
    module doc, step 2)."""

    seed_z: float  #: ground height under the sensor (ego z, metres): the ego stands on the road
    max_slope: float  #: steepest accepted ground from the last accepted bin (rise/run)
    tol: float  #: metres of height noise allowed on top of the slope rules
    fit_m: float  #: the sector's line is fitted to its ground this far inward (m) ...
    fit_frac: float  #: ... or this fraction of the range, if farther
    grade_change: float  #: the grade may change by this (rise/run) across a gap in the ground
    rise: float  #: metres above the line from which a candidate must be as wide as a road

    @classmethod
    def of(cls, cfg: DogmConfig, seed_z: float) -> GrowthRules:
        return cls(
            float(seed_z),
            float(cfg.ground_max_slope),
            float(cfg.ground_tol_m),
            float(cfg.ground_search_m),
            float(cfg.ground_search_frac),
            float(cfg.ground_grade_change),
            float(cfg.obstacle_min_height_m),
        )


class NarrowRule(NamedTuple):
    """The narrow-rise test (``ground_growth._is_narrow``): what a ring crossed on something
    narrow standing on the road, a cyclist or a post, is no road rising."""

    sensor_z: float  #: the sensor's height (ego z, metres); NaN: unknown, and no band is narrow
    tol: float  #: metres: neighbouring bands this close in height join the band ...
    cell_m: float  #: ... and this close in range (one ground bin, metres)
    gap: float  #: sectors of azimuth between joined bands, and searched for an occluder
    min_width: float  #: metres: a band joined this wide across the sectors is road

    @classmethod
    def of(cls, cfg: DogmConfig, sensor_z: float) -> NarrowRule:
        return cls(
            float(sensor_z),
            float(cfg.ground_tol_m),
            float(cfg.ground_cell_m),
            NARROW_GAP_SECTORS,
            float(cfg.ground_min_width_m),
        )

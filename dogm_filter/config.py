"""Defaults of the DOGM filter: one dataclass, one comment per setting, saved with every output.

Units: metres, seconds, m/s. Particle state is (x, y, vx, vy) in the ego frame of the current
sweep, in metres and m/s (never cells: see docs/dogm-filter.md on cells/s reported as m/s).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from dogmflow.datasets import settings
from dogmflow.datasets.grid import GridSpec


@dataclass(frozen=True)
class DogmConfig:
    # --- grid -----------------------------------------------------------------------------------
    rows: int = 1000  # H: cells along x (forward is row 0), docs/design.md
    cols: int = 1000  # W: cells along y (left is column 0)
    resolution: float = 0.1  # m per cell: 100 x 100 m around the ego (paper §V-A)

    # --- particles ------------------------------------------------------------------------------
    n_particles: int = 1_000_000  # persistent particles V after resampling
    n_births: int = 100_000  # newborn particles V_b per sweep, spread by the birth mass
    seed: int = 0  # particle RNG seed: same scene + seed = bit-identical output
    p_survival: float = 0.99  # persistence probability p_S per sweep
    sigma_pos_m: float = 0.15  # position random walk, m per sqrt(s): 4.7 cm per 0.1 s sweep
    sigma_accel_mps2: float = 3.0  # velocity noise per sweep = this (m/s^2) x dt: 0.3 m/s at 10 Hz
    p_birth: float = 0.02  # birth probability p_B: share of new occupied mass given to newborns
    sigma_birth_vel_mps: float = 6.0  # newborn velocity spread N(0, sigma^2) per axis (m/s): wide
    #                                   enough that 10-15 m/s cars are born near their speed
    max_speed_mps: float = 30.0  # newborn and predicted speeds are clipped to this
    velocity_min_age: int = 2  # sweeps a particle must have survived before its velocity counts
    max_cell_mass: float = 0.999  # predicted occupied mass per cell is capped below 1

    # --- occupancy ------------------------------------------------------------------------------
    free_decay_per_s: float = 0.6  # free mass kept after 1 s, before the update (delta^dt)
    unobserved_decay_per_s: float = 0.1  # predicted occupied mass kept after 1 s unobserved
    #                                       (0.79 per 0.1 s sweep): see particles.update_cells
    unseen_free_decay_per_s: float = 1e-3  # and free mass kept after 1 s in cells the sweep does
    #                                       not see free (0.5 per 0.1 s sweep): a vehicle drives
    #                                       onto road that its own body then hides (update_cells)
    unobserved_mass: float = 0.1  # a cell whose z_occ + z_free is below this was not observed
    mass_eps: float = 1e-5  # clamp of measurement masses away from 0 and 1, so that K < 1

    # --- four states (see states.py) ------------------------------------------------------------
    dynamic_mahalanobis2: float = 1.0  # a segment's v^T I v above this: its velocity is not zero
    dynamic_min_speed_mps: float = 0.5  # ... and faster than this (docs/design.md's dynamic speed)
    segment_occupancy: float = 0.3  # cells with more occupied mass than this form the segments
    short_segment_m: float = 1.0  # segments under this keep all their velocity information; the
    #                               edge tangent is projected out fully from twice this length
    weak_information: float = 0.2  # velocity directions with less than this share of a segment's
    #                                strongest information do not count toward its motion
    velocity_var_floor: float = 0.25  # (m/s)^2 added to the cell's velocity variance: resampled
    #                                   copies share one velocity, so the spread of a cell's
    #                                   particles understates its uncertainty

    # --- ground model ---------------------------------------------------------------------------
    ground_cell_m: float = 2.0  # ground is fitted per polar/planar patch of about this size
    ground_max_slope: float = 0.15  # steepest accepted ground between neighbouring patches (rise/run)
    obstacle_min_height_m: float = 0.25  # a return this far above the local ground is an obstacle
    obstacle_max_height_m: float = 3.0  # returns higher than this above the ground (canopies,
    #                                     bridges, signs) neither block nor occupy a cell
    ego_box_x: tuple[float, float] = (-1.2, 3.4)  # ego body in the ego frame (m): returns inside
    ego_box_y: tuple[float, float] = (-1.1, 1.1)  # are the car itself and are removed

    # --- sensor model ---------------------------------------------------------------------------
    beam_angle_deg: float = 0.25  # angular bin of the polar scan
    range_bin_m: float = 0.1  # radial bin of the polar scan
    max_range_m: float = 70.0  # beyond this, cells are unknown
    p_occupied: float = 0.9  # occupied mass at a return
    p_free: float = 0.7  # free mass along a beam before its first return
    range_sigma_m: float = 0.1  # spread of the occupied mass around the return (Gaussian in range)

    # --- ground growing and beam details (ground.py, measurement.py) ----------------------------
    ground_sector_deg: float = 2.0  # ground lines are grown per polar sector of this angle about the sensor
    ground_tol_m: float = 0.1  # height noise allowed on top of the slope rules when growing ground
    ground_search_m: float = 8.0  # a sector's ground line is fitted to its ground this far inward ...
    ground_search_frac: float = 0.5  # ... or this fraction of the range, if farther (rings spread out)
    ground_grade_change: float = 0.075  # the road's grade may change by this (rise/run) across a gap in
    #                                   its ground: a candidate that far from the line through the
    #                                   sector's ground is no road (a car's roof or a cyclist seen by
    #                                   one ring across the gap, ground.py step 2)
    ground_min_width_m: float = 2.5  # a ring that crosses a rise of the road across a gap in its ground
    #                                  crosses it this wide at least; narrower, it stands on the road (a
    #                                  cyclist, a post, a car's end: ground.py step 2)
    ground_outlier_m: float = 0.35  # accepted ground this far above the neighbouring sectors' is dropped
    ground_seed_z_m: float | None = None  # ground height under the sensor, ego frame (m); None: estimated
    #                                      from the sweep (ground.estimate_ground_plane), any mounting
    ground_seed_range_m: tuple[float, float] = (2.0, 12.0)  # ranges about the sensor the estimate reads
    ground_band_m: float = 0.2  # |height above ground| up to this: a ground return (it proves free space)
    obstacle_depth_m: float = 0.5  # returns this far behind a beam's first obstacle: its depth, occupied
    top_surface_depth_m: float = 5.0  # farther behind it, up to this, a lone return (no other at its range
    #                                   0.1 m higher or lower: a ring stripe on a roof or a bonnet, which
    #                                   moves with the sensor, or a head seen over a car) is shown as
    #                                   occupied mass that the particles do not track; a vertical
    #                                   surface, and everything farther, is tracked (measurement.py)
    surface_chain_frac: float = 0.05  # obstacle returns nearer each other in range than this share of it,
    #                                   in one beam or its spread ones, are one surface: occupied between
    #                                   (a wall seen at >= ~10 deg incidence, sampled every 0.33 deg)
    ground_free_max_m: float = 5.0  # a ground return behind an obstacle proves at most this stretch of the
    #                                 beam before it free (measurement.py: a concave road may hide a low
    #                                 obstacle from a grazing ray farther back)
    return_spread_deg: float = 0.25  # a return counts for every beam within +- this angle (about half
    #                                  the sensor's azimuth step: HDL-32E ~0.33 deg > beam_angle_deg)

    # --- robustness -----------------------------------------------------------------------------
    max_pose_jump_m: float = 5.0  # the ego moving more than max_speed_mps * dt + this between
    #                               sweeps (a localisation jump) resets the filter

    @property
    def grid(self) -> GridSpec:
        return GridSpec(rows=self.rows, cols=self.cols, resolution=self.resolution)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "the DOGM config") -> DogmConfig:
        """Rejects an unknown key (:class:`datasets.settings.ConfigError` naming it and ``where``)."""
        return settings.from_dict(cls, d, where)

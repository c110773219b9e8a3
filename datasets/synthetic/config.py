"""Defaults of the synthetic world, one setting per line with the reason (FIERY style).

The world is written as a nuScenes dataroot, so the numbers mimic nuScenes' LIDAR_TOP (a
Velodyne HDL-32E) and its six cameras, at a reduced image resolution.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np


def _hdl32_elevations() -> tuple[float, ...]:
    # HDL-32E: 32 beams evenly spread from -30.67 deg to +10.67 deg.
    return tuple(float(v) for v in np.linspace(-30.67, 10.67, 32))


#: The procedural street topologies (streets.py); "crossing" is the street-case intersection.
TOPOLOGIES = ("straight", "bend", "t_junction", "four_way", "roundabout", "arterial", "parking_lot")


@dataclass(frozen=True)
class SynthConfig:
    version: str = "v1.0-synthetic"  # table folder name; unofficial, so splits come from splits.json
    scene_duration_s: float = 20.0  # nuScenes scenes are 20 s
    sweep_hz: float = 10.0  # LiDAR sweeps the filter runs on (paper: 10 Hz)
    keyframe_every: int = 5  # a keyframe (sample) every 5th sweep = 2 Hz, as nuScenes
    start_timestamp_us: int = 1_600_000_000_000_000  # epoch of scene 0; scene i starts 1000 s later

    # --- LiDAR (LIDAR_TOP) -----------------------------------------------------------------
    beam_elevations_deg: tuple[float, ...] = field(default_factory=_hdl32_elevations)
    n_azimuth: int = 1084  # 32 x 1084 = 34,688 rays, the size of a real nuScenes sweep
    lidar_translation: tuple[float, float, float] = (0.943713, 0.0, 1.84023)  # nuScenes LIDAR_TOP mount
    lidar_yaw_deg: float = -90.0  # nuScenes' LIDAR_TOP x axis points to the ego's right
    max_range_m: float = 70.0  # no return beyond this (HDL-32E usable range ~70 m)
    range_noise_m: float = 0.02  # 1-sigma Gaussian range noise (HDL-32E spec: < 2 cm)
    dropout: float = 0.02  # fraction of returns lost at random

    # --- cameras -----------------------------------------------------------------------------
    image_scale: float = 0.25  # 1600x900 nuScenes images rendered at 400x225
    jpeg_quality: int = 90

    # --- annotations -------------------------------------------------------------------------
    annotation_range_m: float = 60.0  # agents annotated within this distance of the ego at a keyframe

    # --- world --------------------------------------------------------------------------------
    # Street topologies, scene i takes topologies[i % len]: "crossing" is the four-way intersection
    # with the street cases (layout.py); the others are drawn per scene (streets.py): straight,
    # bend, t_junction, four_way, roundabout, arterial, parking_lot.
    topologies: tuple[str, ...] = ("crossing",)
    traffic_density: tuple[float, float] = (1.0, 3.0)  # procedural streets: vehicles per 100 m of lane
    n_parked: tuple[int, int] = (4, 8)  # parked cars per scene, [min, max]
    n_pedestrians: tuple[int, int] = (4, 8)
    n_cyclists: tuple[int, int] = (1, 3)
    # Ground (terrain.py), each drawn per scene from [min, max]. Real streets slope and drain:
    road_grade: tuple[float, float] = (-0.03, 0.03)  # rise/run west and east of the crossing
    crown_m: tuple[float, float] = (0.06, 0.12)  # main road centre line above its kerbs (2 % cross-fall)
    curb_m: tuple[float, float] = (0.15, 0.2)  # sidewalks above the road: the kerb the LiDAR sees

    # --- sensors present ------------------------------------------------------------------------
    cameras: bool = True  # False: a LiDAR-only dataroot (no camera sensors, records or images)

    @property
    def n_sweeps(self) -> int:
        return int(round(self.scene_duration_s * self.sweep_hz)) + 1

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def small(cls, **overrides) -> SynthConfig:
        """A light world for tests: shorter scenes, fewer rays; the same code path."""
        base = dict(scene_duration_s=6.0, n_azimuth=360)
        base.update(overrides)
        return cls(**base)

"""Dataset-independent records: a :class:`Scene` is a time-ordered list of LiDAR :class:`Frame` s.

Every adapter (nuScenes, Woven Planet/Lyft, the synthetic world through nuScenes) produces these,
and nothing downstream looks at raw tables. Sensor data is loaded lazily (a 20 s nuScenes scene
holds ~280 MB of sweeps), through loaders that name the file and scene when something is wrong.

Units: metres, seconds, radians; timestamps are integer microseconds. Transforms are
``a_from_b`` 4x4 float64 (see :mod:`datasets.geometry`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from . import geometry
from .categories import AgentClass
from .sensor_io import read_image_rgb, read_lidar_bin


@dataclass(frozen=True)
class Box:
    """One 3-D annotation at a keyframe, in the global frame.

    :param center: <np.float64: 3> box centre, global frame, metres.
    :param size_wlh: <np.float64: 3> width, length, height in metres (nuScenes order).
    :param rotation: <np.float64: 4> orientation quaternion w-first, global frame.
    :param velocity: <np.float64: 2> global (vx, vy) in m/s; NaN where the dataset cannot tell.
    :param num_lidar_pts: LiDAR points inside the box per the dataset (-1 if not given).
    """

    token: str
    instance_token: str
    category: str
    agent_class: AgentClass
    center: np.ndarray
    size_wlh: np.ndarray
    rotation: np.ndarray
    velocity: np.ndarray
    num_lidar_pts: int = -1
    attributes: tuple[str, ...] = ()

    @property
    def yaw(self) -> float:
        """Heading of the box's x (length) axis in the global frame, radians."""
        return geometry.yaw_from_quaternion(self.rotation)

    @property
    def speed(self) -> float:
        """Planar speed, m/s (NaN if the velocity is unknown)."""
        return float(np.hypot(self.velocity[0], self.velocity[1]))

    def is_dynamic(self, threshold_mps: float = 0.5) -> bool:
        """Moving faster than ``threshold_mps`` by its annotation (docs/design.md); unknown is static."""
        return bool(np.isfinite(self.speed) and self.speed > threshold_mps)

    def global_from_box(self) -> np.ndarray:
        """<np.float64: 4, 4> pose of the box."""
        return geometry.transform_from_quaternion(self.rotation, self.center)


@dataclass(frozen=True)
class Camera:
    """One camera image of a keyframe.

    :param intrinsics: <np.float64: 3, 3> pinhole matrix K, pixels.
    :param ego_from_camera: <np.float64: 4, 4> camera frame (x right, y down, z forward) to ego.
    :param global_from_ego: <np.float64: 4, 4> the ego pose at the *camera's* timestamp, which
        differs from the LiDAR's by tens of ms: exact projection goes through both poses.
    """

    channel: str
    image_path: str
    timestamp_us: int
    width: int
    height: int
    intrinsics: np.ndarray
    ego_from_camera: np.ndarray
    global_from_ego: np.ndarray
    scene: str = ""

    def load_image(self) -> np.ndarray:
        """<np.uint8: H, W, 3> RGB. Raises :class:`~datasets.errors.DatasetError` if missing/corrupt."""
        return read_image_rgb(self.image_path, scene=self.scene)


@dataclass(frozen=True)
class LidarSweep:
    """LiDAR points of one frame in that frame's ego frame.

    :param points: <np.float32: 3, n> x, y, z in the ego frame, metres.
    :param intensity: <np.float32: n>.
    :param origin: <np.float64: 3> the sensor origin in the ego frame (where beams start).
    :param n_dropped: points dropped because they held NaN or inf or lay beyond
        ``sensor_io.MAX_POINT_RANGE_M`` from the sensor.
    """

    points: np.ndarray
    intensity: np.ndarray
    origin: np.ndarray
    n_dropped: int = 0


@dataclass(frozen=True)
class Frame:
    """One LiDAR sweep and, on keyframes, its cameras and annotations.

    :param global_from_ego: <np.float64: 4, 4> ego pose at the LiDAR timestamp.
    :param ego_from_lidar: <np.float64: 4, 4> LiDAR mounting.
    """

    token: str
    timestamp_us: int
    global_from_ego: np.ndarray
    ego_from_lidar: np.ndarray
    lidar_path: str
    is_keyframe: bool
    sample_token: str = ""
    scene: str = ""
    cameras: dict[str, Camera] = field(default_factory=dict)
    boxes: tuple[Box, ...] = ()

    @property
    def timestamp_s(self) -> float:
        return self.timestamp_us * 1e-6

    @property
    def sensor_origin(self) -> np.ndarray:
        """<np.float64: 3> LiDAR origin in the ego frame, metres."""
        return self.ego_from_lidar[:3, 3].copy()

    def load_lidar(self, nonfinite: str = "drop") -> LidarSweep:
        """Read the sweep and bring it into the ego frame (see :func:`~datasets.sensor_io.read_lidar_bin`)."""
        raw, n_dropped = read_lidar_bin(self.lidar_path, scene=self.scene, nonfinite=nonfinite)
        points = geometry.transform_points(self.ego_from_lidar, raw[:3])
        return LidarSweep(
            points=points, intensity=raw[3].copy(), origin=self.sensor_origin, n_dropped=n_dropped
        )


@dataclass(frozen=True)
class Scene:
    """A time-ordered sequence of frames from one log: every LiDAR sweep as published (nuScenes
    LIDAR_TOP ~20 Hz, Woven Planet 5 Hz, the synthetic world 10 Hz), keyframes flagged."""

    name: str
    token: str
    dataset: str
    frames: tuple[Frame, ...]
    location: str = ""
    description: str = ""

    @property
    def keyframes(self) -> tuple[Frame, ...]:
        return tuple(f for f in self.frames if f.is_keyframe)

    def at_rate(self, hz: float) -> Scene:
        """The same scene with sweeps thinned to about ``hz`` (the paper's filter runs at 10 Hz).

        Keyframes are always kept; a sweep is kept when at least 3/4 of a period has passed since
        the last kept frame, so 20 Hz nuScenes becomes 10 Hz aligned on its keyframes, and a
        slower log (Woven Planet's 5 Hz) is left as it is.
        """
        if not hz > 0:
            raise ValueError(f"rate must be > 0 Hz, got {hz}")
        kept: list[Frame] = []
        min_gap_us = 0.75e6 / hz
        for frame in self.frames:
            if frame.is_keyframe or not kept or frame.timestamp_us - kept[-1].timestamp_us >= min_gap_us:
                kept.append(frame)
        return replace(self, frames=tuple(kept))

    @property
    def duration_s(self) -> float:
        if len(self.frames) < 2:
            return 0.0
        return (self.frames[-1].timestamp_us - self.frames[0].timestamp_us) * 1e-6

    def __repr__(self) -> str:
        return (
            f"Scene({self.name!r}, {self.dataset}, {len(self.frames)} frames, "
            f"{len(self.keyframes)} keyframes, {self.duration_s:.1f} s)"
        )

"""The synthetic rig: a LIDAR_TOP and six cameras with nuScenes-like calibration, and the LiDAR model.

The whole sweep is cast from the pose at the sweep's timestamp (no motion during the spin);
real nuScenes sweeps smear by up to 50 ms of ego motion, which the devkit does not correct either.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .. import geometry
from .config import SynthConfig
from .layout import ANNOTATION_Z0, BODY_MARGIN, SceneLayout
from .raycast import GROUND, NO_HIT, beam_directions, cast_rays


@dataclass(frozen=True)
class CameraSpec:
    channel: str
    translation: tuple[float, float, float]  # in the ego frame, m (nuScenes-like)
    yaw_deg: float  # optical axis heading in the ego frame, counter-clockwise from +x
    focal_px: float  # at full 1600 x 900 resolution
    offset_ms: float  # trigger time relative to the LiDAR keyframe (as in scene-0061)

    def ego_from_camera(self) -> np.ndarray:
        """<np.float64: 4, 4>: camera frame is x right, y down, z forward (OpenCV / nuScenes)."""
        yaw = np.deg2rad(self.yaw_deg)
        forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        ego_from_camera = np.eye(4)
        ego_from_camera[:3, :3] = np.stack([right, down, forward], axis=1)
        ego_from_camera[:3, 3] = self.translation
        return ego_from_camera

    def intrinsics(self, scale: float) -> np.ndarray:
        """<np.float64: 3, 3> K for the image rendered at ``scale`` x 1600 x 900."""
        width, height = image_size(scale)
        return np.array(
            [[self.focal_px * scale, 0, width / 2], [0, self.focal_px * scale, height / 2], [0, 0, 1.0]]
        )


CAMERAS = (
    CameraSpec("CAM_FRONT", (1.70, 0.02, 1.51), 0.0, 1266.0, -35.5),
    CameraSpec("CAM_FRONT_RIGHT", (1.55, -0.49, 1.50), -55.0, 1260.0, -27.6),
    CameraSpec("CAM_BACK_RIGHT", (1.04, -0.48, 1.56), -110.0, 1260.0, -20.0),
    CameraSpec("CAM_BACK", (0.03, 0.00, 1.57), 180.0, 800.0, -10.4),
    CameraSpec("CAM_BACK_LEFT", (1.04, 0.48, 1.56), 110.0, 1260.0, -0.5),
    CameraSpec("CAM_FRONT_LEFT", (1.52, 0.49, 1.51), 55.0, 1260.0, -43.1),
)


def image_size(scale: float) -> tuple[int, int]:
    """(width, height) of the rendered images."""
    return int(round(1600 * scale)), int(round(900 * scale))


def layout_from_ego_at(layout: SceneLayout, t: float) -> np.ndarray:
    """<np.float64: 4, 4> ego pose in the layout frame at scene time ``t`` s (planar; ground z = 0)."""
    s = layout.ego.state(t)
    return geometry.transform_from_yaw(s["yaw"], (s["x"], s["y"], 0.0))


def ego_from_lidar(cfg: SynthConfig) -> np.ndarray:
    return geometry.transform_from_yaw(np.deg2rad(cfg.lidar_yaw_deg), cfg.lidar_translation)


def boxes_at(layout: SceneLayout, t: float) -> np.ndarray:
    """Visible bodies at scene time ``t``, layout frame: agents first, then solids.

    :return: <np.float64: n_agents + n_solids, 7> (cx, cy, cz, length, width, height, yaw).
        Agents are their annotated box shrunk by ``BODY_MARGIN`` (see :mod:`.layout`).
    """
    rows = []
    m = BODY_MARGIN
    for agent in layout.agents:
        s = agent.trajectory.state(t)
        w, l, h = agent.size_wlh
        rows.append((s["x"], s["y"], ANNOTATION_Z0 + h / 2, l - 2 * m, w - 2 * m, h - 2 * m, s["yaw"]))
    for solid in layout.solids:
        rows.append(
            (
                solid.center[0],
                solid.center[1],
                solid.height / 2,
                solid.length,
                solid.width,
                solid.height,
                solid.yaw,
            )
        )
    return np.asarray(rows, dtype=np.float64).reshape(-1, 7)


@dataclass(frozen=True)
class Sweep:
    points: np.ndarray  # <np.float32: 5, n> x, y, z, intensity, ring in the LiDAR frame
    hit: np.ndarray  # <np.int64: n> what each point hit: agent index, n_agents + solid index, or -1 ground
    agent_hits: np.ndarray  # <np.int64: n_agents> points returned by each agent
    agent_visibility: np.ndarray  # <np.float64: n_agents> share of rays through the agent that see it first


@functools.lru_cache(maxsize=4)
def _beams(elevations_deg: tuple[float, ...], n_azimuth: int) -> tuple[np.ndarray, np.ndarray]:
    """The sensor's ray directions: the same for every sweep of a config."""
    return beam_directions(np.asarray(elevations_deg), n_azimuth)


def simulate_sweep(layout: SceneLayout, t: float, cfg: SynthConfig, rng: np.random.Generator) -> Sweep:
    """Cast one LIDAR_TOP sweep at scene time ``t`` with range noise and drop-outs."""
    dirs_lidar, ring = _beams(cfg.beam_elevations_deg, cfg.n_azimuth)
    layout_from_lidar = layout_from_ego_at(layout, t) @ ego_from_lidar(cfg)
    origin = layout_from_lidar[:3, 3]
    dirs_layout = dirs_lidar @ layout_from_lidar[:3, :3].T
    boxes = boxes_at(layout, t)
    n_agents = len(layout.agents)
    # Cull boxes out of range: cheaper kernel, same answer.
    reach = (
        np.hypot(boxes[:, 0] - origin[0], boxes[:, 1] - origin[1]) - np.hypot(boxes[:, 3], boxes[:, 4]) / 2
    )
    keep = np.flatnonzero(reach < cfg.max_range_m)
    ranges, hit_local, crossed = cast_rays(
        origin, np.ascontiguousarray(dirs_layout), np.ascontiguousarray(boxes[keep]), cfg.max_range_m
    )
    hit = np.where(hit_local >= 0, keep[np.maximum(hit_local, 0)], hit_local)

    # Visibility per agent from the noiseless rays: seen first / passing through.
    agent_visibility = np.zeros(n_agents)
    for j_local, j in enumerate(keep):
        if j < n_agents:
            through = crossed[:, j_local].sum()
            agent_visibility[j] = (hit == j).sum() / through if through else 0.0

    valid = hit != NO_HIT
    valid &= rng.random(len(hit)) >= cfg.dropout
    noisy = ranges + rng.normal(0.0, cfg.range_noise_m, size=len(ranges))
    valid &= (noisy > 0.5) & (noisy < cfg.max_range_m)
    xyz = dirs_lidar[valid] * noisy[valid, None]
    hit = hit[valid]
    intensity = np.where(hit == GROUND, 8.0, np.where(hit < n_agents, 60.0, 35.0)) + rng.uniform(
        0, 10, size=len(hit)
    )
    points = np.concatenate([xyz.T, intensity[None], ring[valid][None].astype(np.float64)], axis=0).astype(
        np.float32
    )
    agent_hits = np.bincount(hit[(hit >= 0) & (hit < n_agents)], minlength=n_agents)
    return Sweep(points=points, hit=hit, agent_hits=agent_hits, agent_visibility=agent_visibility)

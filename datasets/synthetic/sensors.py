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
    """<np.float64: 4, 4> ego pose in the layout frame at scene time ``t`` s.

    The origin sits on the road under the ego (its height from :mod:`.terrain`); the rig stays
    level (yaw only), so on a grade the road ahead rises or falls in the ego frame, and the
    crown and the curbs are never at the ego's z = 0.
    """
    s = layout.ego.state(t)
    z = float(layout.terrain.height(s["x"], s["y"]))
    return geometry.transform_from_yaw(s["yaw"], (s["x"], s["y"], z))


def ego_from_lidar(cfg: SynthConfig) -> np.ndarray:
    return geometry.transform_from_yaw(np.deg2rad(cfg.lidar_yaw_deg), cfg.lidar_translation)


def agent_bases(layout: SceneLayout, states: list[dict]) -> np.ndarray:
    """<np.float64: n_agents> the height an agent stands on: the highest ground under its
    annotated footprint, so that no ground point is ever inside its box (crown, grade, curb)."""
    if not layout.agents:
        return np.zeros(0)
    rects = [(s["x"], s["y"], a.size_wlh[1], a.size_wlh[0], s["yaw"]) for a, s in zip(layout.agents, states)]
    return layout.terrain.footprint_range(np.asarray(rects))[:, 1]


def annotation_boxes(layout: SceneLayout, t: float) -> np.ndarray:
    """<np.float64: n_agents, 7> the annotated boxes at time ``t`` (cx, cy, cz, length, width,
    height, yaw), layout frame: ``ANNOTATION_Z0`` above the ground each agent stands on."""
    states = [a.trajectory.state(t) for a in layout.agents]
    base = agent_bases(layout, states)
    rows = [
        (
            s["x"],
            s["y"],
            z + ANNOTATION_Z0 + a.size_wlh[2] / 2,
            a.size_wlh[1],
            a.size_wlh[0],
            a.size_wlh[2],
            s["yaw"],
        )
        for a, s, z in zip(layout.agents, states, base)
    ]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 7)


def solid_boxes(layout: SceneLayout) -> np.ndarray:
    """<np.float64: n_solids, 7> buildings and walls, from 5 cm under their lowest ground up to
    ``height`` above it (no gap under a wall on a slope)."""
    if not layout.solids:
        return np.zeros((0, 7))
    rects = [(s.center[0], s.center[1], s.length, s.width, s.yaw) for s in layout.solids]
    low = layout.terrain.footprint_range(np.asarray(rects))[:, 0] - 0.05
    rows = [
        (s.center[0], s.center[1], z + (s.height + 0.05) / 2, s.length, s.width, s.height + 0.05, s.yaw)
        for s, z in zip(layout.solids, low)
    ]
    return np.asarray(rows, dtype=np.float64)


def boxes_at(layout: SceneLayout, t: float) -> np.ndarray:
    """Visible bodies at scene time ``t``, layout frame: agents first, then solids.

    :return: <np.float64: n_agents + n_solids, 7> (cx, cy, cz, length, width, height, yaw).
        Agents are their annotated box shrunk by ``BODY_MARGIN`` (see :mod:`.layout`).
    """
    agents = annotation_boxes(layout, t)
    agents[:, 3:6] -= 2 * BODY_MARGIN
    return np.concatenate([agents, solid_boxes(layout)], axis=0)


@dataclass(frozen=True)
class Sweep:
    points: np.ndarray  # <np.float32: 5, n> x, y, z, intensity, ring in the LiDAR frame
    hit: np.ndarray  # <np.int64: n> what each point hit: agent index, n_agents + solid index, or -1 ground
    agent_hits: np.ndarray  # <np.int64: n_agents> points returned by each agent
    agent_visibility: np.ndarray  # <np.float64: n_agents> share of rays through the agent that see it first
    agent_hits_over: (
        np.ndarray
    )  # <np.int64: n_agents> of agent_hits, the returns whose beam passed over another box


@functools.lru_cache(maxsize=4)
def _beams(elevations_deg: tuple[float, ...], n_azimuth: int) -> tuple[np.ndarray, np.ndarray]:
    """The sensor's ray directions: the same for every sweep of a config."""
    return beam_directions(np.asarray(elevations_deg), n_azimuth)


def simulate_sweep(layout: SceneLayout, t: float, cfg: SynthConfig, rng: np.random.Generator) -> Sweep:
    """Cast one LIDAR_TOP sweep at scene time ``t`` with range noise and drop-outs."""
    dirs_lidar, ring = _beams(cfg.beam_elevations_deg, cfg.n_azimuth)
    layout_from_lidar = layout_from_ego_at(layout, t) @ ego_from_lidar(cfg)
    origin = np.ascontiguousarray(layout_from_lidar[:3, 3])  # one kernel signature for every caller
    dirs_layout = dirs_lidar @ layout_from_lidar[:3, :3].T
    boxes = boxes_at(layout, t)
    n_agents = len(layout.agents)
    # Cull boxes out of range: cheaper kernel, same answer.
    reach = (
        np.hypot(boxes[:, 0] - origin[0], boxes[:, 1] - origin[1]) - np.hypot(boxes[:, 3], boxes[:, 4]) / 2
    )
    keep = np.flatnonzero(reach < cfg.max_range_m)
    ranges, hit_local, crossed, over = cast_rays(
        origin,
        np.ascontiguousarray(dirs_layout),
        np.ascontiguousarray(boxes[keep]),
        cfg.max_range_m,
        layout.terrain.params(),
        int((keep < n_agents).sum()),  # agents come first in boxes, so first in keep too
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
    hit, over = hit[valid], over[valid]
    intensity = np.where(hit == GROUND, 8.0, np.where(hit < n_agents, 60.0, 35.0)) + rng.uniform(
        0, 10, size=len(hit)
    )
    points = np.concatenate([xyz.T, intensity[None], ring[valid][None].astype(np.float64)], axis=0).astype(
        np.float32
    )
    on_agent = (hit >= 0) & (hit < n_agents)
    agent_hits = np.bincount(hit[on_agent], minlength=n_agents)
    agent_hits_over = np.bincount(hit[on_agent & over], minlength=n_agents)
    return Sweep(
        points=points,
        hit=hit,
        agent_hits=agent_hits,
        agent_visibility=agent_visibility,
        agent_hits_over=agent_hits_over,
    )

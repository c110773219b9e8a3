"""Simulate one synthetic scene and write its sensor files; return its nuScenes table rows.

Runs in a worker process: it writes only files that belong to its own scene (named by scene
and timestamp), and returns the table rows, which the parent merges in scene order. So the
world is byte-identical whatever the number of workers.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass

import cv2
import numpy as np
from nuscenes.utils.data_classes import Box as DevkitBox
from nuscenes.utils.geometry_utils import points_in_box
from pyquaternion import Quaternion

from .. import geometry
from .config import SynthConfig
from .layout import ANNOTATION_Z0, BODY_MARGIN, WORLD_HALF, WORLD_OFFSET, SceneLayout, build_scene
from .maps import write_drivable_map
from .procedural import build_procedural_scene
from .render import render_camera
from .sensors import (
    CAMERAS,
    CameraSpec,
    Sweep,
    annotation_boxes,
    boxes_at,
    ego_from_lidar,
    image_size,
    layout_from_ego_at,
    simulate_sweep,
    solid_boxes,
)

#: nuScenes visibility levels by the share of an agent seen (upper bounds).
VISIBILITY_LEVELS = ((0.4, "1"), (0.6, "2"), (0.8, "3"), (1.01, "4"))
#: Below this speed (m/s) an agent carries its "still" attribute.
STILL_SPEED = 0.2


def token(*parts: object) -> str:
    """A deterministic 32-hex token, like nuScenes' (md5 of the parts)."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def global_from_layout() -> np.ndarray:
    return geometry.transform_from_yaw(0.0, (WORLD_OFFSET[0], WORLD_OFFSET[1], 0.0))


def sensor_token(seed: int, channel: str) -> str:
    return token(seed, "sensor", channel)


@dataclass(frozen=True)
class SceneJob:
    dataroot: str
    scene_index: int
    seed: int
    cfg: SynthConfig

    @property
    def name(self) -> str:
        return f"scene-{self.scene_index + 1:04d}"


def _pose_record(tok: str, timestamp: int, global_from_x: np.ndarray) -> dict:
    return {
        "token": tok,
        "timestamp": timestamp,
        "rotation": geometry.quaternion_from_rotation(global_from_x),
        "translation": [float(v) for v in global_from_x[:3, 3]],
    }


def _devkit_box(center, size_wlh, yaw) -> DevkitBox:
    return DevkitBox(list(center), list(size_wlh), Quaternion(geometry.quaternion_from_yaw(yaw)))


def build_layout(name: str, scene_index: int, rng: np.random.Generator, cfg: SynthConfig) -> SceneLayout:
    """Scene ``scene_index``'s layout: topology ``cfg.topologies[scene_index % len]``."""
    topology = cfg.topologies[scene_index % len(cfg.topologies)]
    if topology == "crossing":
        return build_scene(name, rng, cfg)
    return build_procedural_scene(name, topology, rng, cfg, WORLD_HALF)


#: The nuScenes tables a scene adds rows to (``map`` too, for a procedural street), in this order.
SCENE_TABLES = (
    "log",
    "scene",
    "sample",
    "sample_data",
    "ego_pose",
    "calibrated_sensor",
    "sample_annotation",
    "instance",
)


def generate_scene(job: SceneJob) -> dict[str, list[dict]]:
    """Simulate and write one scene. Returns {table name: rows} for this scene's records."""
    writer = _SceneWriter(job)
    for k in range(job.cfg.n_sweeps):
        writer.add_sweep(k)
    return writer.finish()


class _SceneWriter:
    """One scene's sensor files and table rows, written sweep by sweep.

    Rows are appended in time order (a keyframe's camera poses after its LiDAR pose), and the
    tables that chain their records (``prev`` / ``next``) are linked at :meth:`finish`. Every
    token is a hash of the seed, the scene and what the record is, so rows are the same bytes in
    every process.
    """

    def __init__(self, job: SceneJob) -> None:
        cfg, seed, name = job.cfg, job.seed, job.name
        self.job, self.cfg, self.seed, self.name = job, cfg, seed, name
        rng = np.random.default_rng([seed, job.scene_index, 0])
        self.layout = layout = build_layout(name, job.scene_index, rng, cfg)
        self.logfile = f"synth-s{seed}-{name}"
        self.tables: dict[str, list[dict]] = {k: [] for k in SCENE_TABLES}
        self.log_token, self.scene_token = token(seed, name, "log"), token(seed, name, "scene")
        self.g_from_l = global_from_layout()
        self.lidar_cs = token(seed, name, "cs", "LIDAR_TOP")
        self.e_from_lidar = ego_from_lidar(cfg)
        self.image_wh = image_size(cfg.image_scale)  # (width, height) px
        self.cameras = CAMERAS if cfg.cameras else ()
        self.t0_us = cfg.start_timestamp_us + job.scene_index * 1_000_000_000
        self.agent_tokens = [token(seed, name, "instance", a.key) for a in layout.agents]
        self.colors = [a.color_bgr for a in layout.agents] + [s.color_bgr for s in layout.solids]
        self.truth_sweeps: list[dict] = []
        self.samples: list[dict] = []
        self.annotations: dict[int, list[dict]] = {i: [] for i in range(len(layout.agents))}
        self.lidar_sd: list[dict] = []
        self.cam_sd: dict[str, list[dict]] = {c.channel: [] for c in self.cameras}
        self._add_log()
        self._add_calibration()

    def _add_log(self) -> None:
        """The log row and, for a procedural street, its drivable-area map (file and row)."""
        seed, name, layout = self.seed, self.name, self.layout
        self.tables["log"].append(
            {
                "token": self.log_token,
                "logfile": self.logfile,
                "vehicle": "synth-ego",
                "date_captured": "2020-09-13",
                "location": f"synthetic-{layout.street['topology']}",
            }
        )
        if not layout.drivable:  # only a procedural street has a map of its own
            return
        rel = write_drivable_map(
            self.job.dataroot,
            f"maps/synthetic-{name}.png",
            [
                (np.asarray(p.exterior.coords).T, [np.asarray(h.coords).T for h in p.interiors])
                for p in layout.drivable
            ],
        )
        self.tables["map"] = [
            {
                "token": token(seed, name, "map"),
                "log_tokens": [self.log_token],
                "category": "semantic_prior",
                "filename": rel,
            }
        ]

    def _add_calibration(self) -> None:
        """One calibrated sensor per channel for the whole log, as in nuScenes."""
        seed, name, cfg = self.seed, self.name, self.cfg
        self.tables["calibrated_sensor"].append(
            {
                "token": self.lidar_cs,
                "sensor_token": sensor_token(seed, "LIDAR_TOP"),
                "translation": list(cfg.lidar_translation),
                "rotation": geometry.quaternion_from_rotation(self.e_from_lidar),
                "camera_intrinsic": [],
            }
        )
        for cam in self.cameras:
            self.tables["calibrated_sensor"].append(
                {
                    "token": token(seed, name, "cs", cam.channel),
                    "sensor_token": sensor_token(seed, cam.channel),
                    "translation": list(cam.translation),
                    "rotation": geometry.quaternion_from_rotation(cam.ego_from_camera()),
                    "camera_intrinsic": cam.intrinsics(cfg.image_scale).tolist(),
                }
            )

    def add_sweep(self, k: int) -> None:
        """Sweep ``k`` (at ``k / sweep_hz`` s): its LiDAR file, pose, record and truth; at a
        keyframe also the sample, the camera images and the annotations."""
        cfg, seed, name, layout = self.cfg, self.seed, self.name, self.layout
        t = k / cfg.sweep_hz
        ts = self.t0_us + int(round(t * 1e6))
        keyframe = k % cfg.keyframe_every == 0
        sweep = simulate_sweep(layout, t, cfg, np.random.default_rng([seed, self.job.scene_index, 1, k]))
        folder = "samples" if keyframe else "sweeps"
        rel = f"{folder}/LIDAR_TOP/{self.logfile}__LIDAR_TOP__{ts}.pcd.bin"
        os.makedirs(os.path.join(self.job.dataroot, folder, "LIDAR_TOP"), exist_ok=True)
        sweep.points.T.astype(np.float32).tofile(os.path.join(self.job.dataroot, rel))
        sd_tok = token(seed, name, "sd", "LIDAR_TOP", k)
        global_from_ego = self.g_from_l @ layout_from_ego_at(layout, t)
        sample_tok = token(seed, name, "sample", k // cfg.keyframe_every)  # a sweep's preceding sample
        self.tables["ego_pose"].append(_pose_record(sd_tok, ts, global_from_ego))
        self.lidar_sd.append(
            {
                "token": sd_tok,
                "sample_token": sample_tok,
                "ego_pose_token": sd_tok,
                "calibrated_sensor_token": self.lidar_cs,
                "timestamp": ts,
                "fileformat": "pcd",
                "is_key_frame": keyframe,
                "height": 0,
                "width": 0,
                "filename": rel,
            }
        )
        states = [a.trajectory.state(t) for a in layout.agents]
        annotated = annotation_boxes(layout, t)  # <n_agents, 7>, layout frame
        self.truth_sweeps.append(self._truth_of_sweep(ts, sd_tok, keyframe, t, sweep, states, annotated))
        if not keyframe:
            return
        self.samples.append({"token": sample_tok, "timestamp": ts, "scene_token": self.scene_token})
        for cam in self.cameras:
            self._add_camera_image(cam, k, t, sample_tok)
        self._annotate(k, sample_tok, sweep, states, annotated, global_from_ego)

    def _truth_of_sweep(
        self,
        ts: int,
        sd_tok: str,
        keyframe: bool,
        t: float,
        sweep: Sweep,
        states: list[dict],
        annotated: np.ndarray,
    ) -> dict:
        """The exact ego and agent states at sweep time ``t`` (s; ``ts`` in us), in the global frame,
        with what the sweep saw of each agent; ``annotated``: <n_agents, 7> boxes, layout frame."""
        ego = self.layout.ego.state(t)
        return {
            "timestamp": ts,
            "sample_data_token": sd_tok,
            "is_key_frame": keyframe,
            "ego": {**ego, "x": ego["x"] + WORLD_OFFSET[0], "y": ego["y"] + WORLD_OFFSET[1]},
            "agents": {
                self.agent_tokens[i]: {
                    **s,
                    "x": s["x"] + WORLD_OFFSET[0],
                    "y": s["y"] + WORLD_OFFSET[1],
                    "z": float(annotated[i, 2]),
                    "lidar_hits": int(sweep.agent_hits[i]),
                    "lidar_hits_over_obstacle": int(sweep.agent_hits_over[i]),
                    "seen_over_obstacle": bool(sweep.agent_hits_over[i] > 0),
                    "visibility": float(sweep.agent_visibility[i]),
                }
                for i, s in enumerate(states)
            },
        }

    def _add_camera_image(self, cam: CameraSpec, k: int, t: float, sample_tok: str) -> None:
        """Camera ``cam``'s JPEG of keyframe sweep ``k``, taken ``cam.offset_ms`` after the LiDAR's
        time ``t`` (s), with its ego pose and sample_data record."""
        cfg, seed, name, layout = self.cfg, self.seed, self.name, self.layout
        width, height = self.image_wh
        t_cam = t + cam.offset_ms * 1e-3
        ts_cam = self.t0_us + int(round(t_cam * 1e6))
        layout_from_camera = layout_from_ego_at(layout, t_cam) @ cam.ego_from_camera()
        image = render_camera(
            layout,
            boxes_at(layout, t_cam),
            self.colors,
            layout_from_camera,
            cam.intrinsics(cfg.image_scale),
            (width, height),
        )
        rel_img = f"samples/{cam.channel}/{self.logfile}__{cam.channel}__{ts_cam}.jpg"
        os.makedirs(os.path.join(self.job.dataroot, "samples", cam.channel), exist_ok=True)
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        if not ok:
            raise RuntimeError(f"JPEG encoding failed for {rel_img}")
        with open(os.path.join(self.job.dataroot, rel_img), "wb") as f:
            f.write(buf.tobytes())
        cam_tok = token(seed, name, "sd", cam.channel, k)
        self.tables["ego_pose"].append(
            _pose_record(cam_tok, ts_cam, self.g_from_l @ layout_from_ego_at(layout, t_cam))
        )
        self.cam_sd[cam.channel].append(
            {
                "token": cam_tok,
                "sample_token": sample_tok,
                "ego_pose_token": cam_tok,
                "calibrated_sensor_token": token(seed, name, "cs", cam.channel),
                "timestamp": ts_cam,
                "fileformat": "jpg",
                "is_key_frame": True,
                "height": height,
                "width": width,
                "filename": rel_img,
            }
        )

    def _annotate(
        self,
        k: int,
        sample_tok: str,
        sweep: Sweep,
        states: list[dict],
        annotated: np.ndarray,
        global_from_ego: np.ndarray,
    ) -> None:
        """Annotations of keyframe sweep ``k``: the agents within ``annotation_range_m`` of the ego,
        with nuScenes' definition of num_lidar_pts (the sweep's points inside the box);
        ``global_from_ego``: <4, 4> the ego pose at the sweep."""
        cfg, seed, name = self.cfg, self.seed, self.name
        points_global = geometry.transform_points(
            global_from_ego @ self.e_from_lidar, sweep.points[:3].astype(np.float64)
        )
        ego_xy = global_from_ego[:2, 3]
        for i, (agent, s) in enumerate(zip(self.layout.agents, states)):
            center = (s["x"] + WORLD_OFFSET[0], s["y"] + WORLD_OFFSET[1], float(annotated[i, 2]))
            if np.hypot(center[0] - ego_xy[0], center[1] - ego_xy[1]) > cfg.annotation_range_m:
                continue
            n_pts = int(points_in_box(_devkit_box(center, agent.size_wlh, s["yaw"]), points_global).sum())
            vis = next(level for bound, level in VISIBILITY_LEVELS if sweep.agent_visibility[i] < bound)
            attribute = agent.attribute_moving if s["speed"] > STILL_SPEED else agent.attribute_still
            self.annotations[i].append(
                {
                    "token": token(seed, name, "ann", agent.key, k),
                    "sample_token": sample_tok,
                    "instance_token": self.agent_tokens[i],
                    "visibility_token": vis,
                    "attribute_tokens": [token("attribute", attribute)],
                    "translation": [float(v) for v in center],
                    "size": [float(v) for v in agent.size_wlh],
                    "rotation": geometry.quaternion_from_yaw(s["yaw"]),
                    "num_lidar_pts": n_pts,
                    "num_radar_pts": 0,
                }
            )

    def finish(self) -> dict[str, list[dict]]:
        """Link the time-ordered records, add the instances and the scene, write the truth sidecar;
        return {table name: rows}."""
        tables, layout, samples = self.tables, self.layout, self.samples
        topology = layout.street["topology"]
        _link(samples)
        _link(self.lidar_sd)
        for rows in self.cam_sd.values():
            _link(rows)
        tables["sample"] = samples
        tables["sample_data"] = self.lidar_sd + [r for c in self.cameras for r in self.cam_sd[c.channel]]
        for i, agent in enumerate(layout.agents):
            anns = self.annotations[i]
            if not anns:
                continue
            _link(anns)
            tables["sample_annotation"].extend(anns)
            tables["instance"].append(
                {
                    "token": self.agent_tokens[i],
                    "category_token": token("category", agent.category),
                    "nbr_annotations": len(anns),
                    "first_annotation_token": anns[0]["token"],
                    "last_annotation_token": anns[-1]["token"],
                }
            )
        tables["scene"].append(
            {
                "token": self.scene_token,
                "log_token": self.log_token,
                "nbr_samples": len(samples),
                "first_sample_token": samples[0]["token"],
                "last_sample_token": samples[-1]["token"],
                "name": self.name,
                "description": f"synthetic {topology}, ego {layout.ego_plan}, seed {self.seed}",
            }
        )
        _write_truth(self.job, layout, self.agent_tokens, self.truth_sweeps)
        return tables


def _link(rows: list[dict]) -> None:
    """Fill the prev/next chain of time-ordered records."""
    for i, row in enumerate(rows):
        row["prev"] = rows[i - 1]["token"] if i > 0 else ""
        row["next"] = rows[i + 1]["token"] if i + 1 < len(rows) else ""


def _write_truth(job: SceneJob, layout: SceneLayout, agent_tokens: list[str], sweeps: list[dict]) -> None:
    """Exact per-sweep agent states beside the tables: ``<version>/truth/<scene>.json``."""
    agents = {
        tok: {
            "key": a.key,
            "category": a.category,
            "agent_class": a.agent_class.value,
            "size_wlh": list(a.size_wlh),
            "annotation_z0": ANNOTATION_Z0,
            "body_margin": BODY_MARGIN,
            "color_bgr": list(a.color_bgr),
            "case": a.case,
        }
        for tok, a in zip(agent_tokens, layout.agents)
    }
    solids = [
        {
            "kind": s.kind,
            "center": [s.center[0] + WORLD_OFFSET[0], s.center[1] + WORLD_OFFSET[1]],
            "length": s.length,
            "width": s.width,
            "height": s.height,
            "yaw": s.yaw,
            "z_range": [float(box[2] - box[5] / 2), float(box[2] + box[5] / 2)],
        }
        for s, box in zip(layout.solids, solid_boxes(layout))
    ]
    doc = {
        "scene": job.name,
        "seed": job.seed,
        "ego_plan": layout.ego_plan,
        "street": layout.street,
        "units": "metres, m/s, rad, rad/s; global frame; agent x, y, z = box centre; timestamps in us",
        "hits": "lidar_hits: returns on the agent's body; lidar_hits_over_obstacle: of them, those whose "
        "beam passed over another box (a parked car, a hedge, a wall) first; seen_over_obstacle: any such",
        "terrain": {**layout.terrain.to_dict(), "layout_offset": list(WORLD_OFFSET)},
        "agents": agents,
        "solids": solids,
        "sweeps": sweeps,
    }
    folder = os.path.join(job.dataroot, job.cfg.version, "truth")
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, f"{job.name}.json"), "w") as f:
        json.dump(doc, f, separators=(",", ":"))

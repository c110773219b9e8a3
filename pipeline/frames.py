"""The frames stage (``dogmflow frames``): the DOGM filter over every sweep, kept at keyframes.

Per scene, a folder ``FRAMES/<scene>/``:

    kf_<k>.npz     P <float16: 4, H, W>, V <float16: 2, H, W> (ego frame of that keyframe), and the
                   keyframe's ground-truth rasters on the DOGM grid: vehicle, vehicle_dynamic,
                   pedestrian(_dynamic), cyclist(_dynamic) <uint8>, instance <int32>
    scene.json     keyframe poses, timestamps and boxes (so later stages never re-run the filter),
                   the DOGM config and the dataset
    COMPLETE       written last: a scene without it is redone by the next run

The scene folder is built under a temporary name and renamed when complete.
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np

from dogmflow.datasets.records import Box, Scene
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.filter import DogmFilter
from dogmflow.dogm_filter.run import save_npz

from .ground_truth import rasterise_agents

COMPLETE = "COMPLETE"


def ego_footprint(cfg: DogmConfig) -> np.ndarray:
    """<np.float64: 2, 4> the ego's body in its own frame, counter-clockwise (the same box the
    DOGM filter removes its own returns with), metres."""
    (x0, x1), (y0, y1) = cfg.ego_box_x, cfg.ego_box_y
    return np.array([[x1, x0, x0, x1], [y1, y1, y0, y0]], dtype=np.float64)


def box_to_json(box: Box) -> dict:
    return {
        "token": box.token,
        "instance_token": box.instance_token,
        "category": box.category,
        "agent_class": box.agent_class.value,
        "center": box.center.tolist(),
        "size_wlh": box.size_wlh.tolist(),
        "rotation": box.rotation.tolist(),
        "velocity": [None if not np.isfinite(v) else float(v) for v in box.velocity],
        "num_lidar_pts": box.num_lidar_pts,
        "attributes": list(box.attributes),
    }


def box_from_json(d: dict) -> Box:
    from dogmflow.datasets.categories import AgentClass

    return Box(
        token=d["token"],
        instance_token=d["instance_token"],
        category=d["category"],
        agent_class=AgentClass(d["agent_class"]),
        center=np.asarray(d["center"]),
        size_wlh=np.asarray(d["size_wlh"]),
        rotation=np.asarray(d["rotation"]),
        velocity=np.asarray([np.nan if v is None else v for v in d["velocity"]], dtype=np.float64),
        num_lidar_pts=int(d["num_lidar_pts"]),
        attributes=tuple(d["attributes"]),
    )


def is_complete(frames_dir: str, scene: str) -> bool:
    return os.path.isfile(os.path.join(frames_dir, scene, COMPLETE))


def run_frames_scene(
    scene: Scene,
    frames_dir: str,
    cfg: DogmConfig,
    dataset: str,
    split: str,
    rate_hz: float = 10.0,
    dynamic_speed_mps: float = 0.5,
    progress: bool = False,
) -> str:
    """Filter ``scene`` and write its keyframes; returns the scene folder."""
    from tqdm import tqdm

    from dogmflow.datasets import geometry

    final = os.path.join(frames_dir, scene.name)
    tmp = os.path.join(frames_dir, f".{scene.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    flt = DogmFilter(cfg)
    keyframes = []
    frames = scene.at_rate(rate_hz).frames
    for frame in tqdm(frames, desc=f"frames {scene.name}", unit="sweep", disable=not progress):
        dogm = flt.process(frame)
        if not frame.is_keyframe:
            continue
        k = len(keyframes)
        ego_from_global = geometry.invert(frame.global_from_ego)
        gt = rasterise_agents(
            frame.boxes, ego_from_global, cfg.grid, dynamic_speed_mps, ego_footprints=[ego_footprint(cfg)]
        )
        save_npz(
            os.path.join(tmp, f"kf_{k:03d}.npz"),
            P=dogm.P.astype(np.float16),
            V=dogm.V.astype(np.float16),
            vehicle=gt.vehicle,
            vehicle_dynamic=gt.vehicle_dynamic,
            pedestrian=gt.pedestrian,
            pedestrian_dynamic=gt.pedestrian_dynamic,
            cyclist=gt.cyclist,
            cyclist_dynamic=gt.cyclist_dynamic,
            instance=gt.instance,
        )
        keyframes.append(
            {
                "index": k,
                "timestamp_us": frame.timestamp_us,
                "token": frame.token,
                "global_from_ego": frame.global_from_ego.tolist(),
                "reset": bool(dogm.reset),
                "boxes": [box_to_json(b) for b in frame.boxes],
            }
        )
    with open(os.path.join(tmp, "scene.json"), "w") as f:
        json.dump(
            {
                "scene": scene.name,
                "dataset": dataset,
                "split": split,
                "dogm_config": cfg.to_dict(),
                "rate_hz": rate_hz,
                "dynamic_speed_mps": dynamic_speed_mps,
                "keyframes": keyframes,
            },
            f,
        )
    open(os.path.join(tmp, COMPLETE), "w").close()
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    return final


def load_frames_scene(frames_dir: str, scene: str) -> dict:
    """``scene.json`` of a complete scene, boxes as :class:`Box` records."""
    if not is_complete(frames_dir, scene):
        raise FileNotFoundError(f"{frames_dir}/{scene} is not a complete frames scene")
    with open(os.path.join(frames_dir, scene, "scene.json")) as f:
        doc = json.load(f)
    for kf in doc["keyframes"]:
        kf["boxes"] = [box_from_json(b) for b in kf["boxes"]]
        kf["global_from_ego"] = np.asarray(kf["global_from_ego"])
    return doc


def load_keyframe_grids(
    frames_dir: str, scene: str, k: int, names: tuple[str, ...] | None = None
) -> dict[str, np.ndarray]:
    """The arrays of keyframe ``k`` (only ``names`` if given: each member is decompressed on read)."""
    with np.load(os.path.join(frames_dir, scene, f"kf_{k:03d}.npz")) as z:
        return {name: z[name] for name in (names or z.files)}

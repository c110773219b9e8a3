"""The frames stage (``dogmflow frames``): the DOGM filter over every sweep, kept at keyframes.

This module is the frames store's writer; its layout and readers are :mod:`datasets.frames_store`.
Per scene it writes ``FRAMES/<scene>/`` with ``kf_<k>.npz`` per keyframe, ``scene.json`` and, last,
``COMPLETE``; the folder is built under a temporary name and renamed when complete.
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np

from dogmflow.datasets.frames_store import COMPLETE, SCENE_JSON, box_to_json, keyframe_name, scene_dir
from dogmflow.datasets.publish import publish_folder, start_folder
from dogmflow.datasets.records import Scene
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.filter import DogmFilter
from dogmflow.dogm_filter.run import save_npz

from .labels.ground_truth import ego_footprint, rasterise_agents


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

    final = scene_dir(frames_dir, scene.name)
    tmp = start_folder(final)
    try:
        flt = DogmFilter(cfg)
        keyframes, resets_us = [], []  # resets_us: sweeps the filter restarted at (no window spans one)
        frames = scene.at_rate(rate_hz).frames
        for frame in tqdm(frames, desc=f"frames {scene.name}", unit="sweep", disable=not progress):
            dogm = flt.process(frame)
            if dogm.reset:
                resets_us.append(int(frame.timestamp_us))
            if not frame.is_keyframe:
                continue
            k = len(keyframes)
            ego_from_global = geometry.invert(frame.global_from_ego)
            gt = rasterise_agents(
                frame.boxes, ego_from_global, cfg.grid, dynamic_speed_mps, ego_footprints=[ego_footprint(cfg)]
            )
            save_npz(
                os.path.join(tmp, keyframe_name(k)),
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
        with open(os.path.join(tmp, SCENE_JSON), "w") as f:
            json.dump(
                {
                    "scene": scene.name,
                    "dataset": dataset,
                    "split": split,
                    "dogm_config": cfg.to_dict(),
                    "rate_hz": rate_hz,
                    "dynamic_speed_mps": dynamic_speed_mps,
                    "resets_us": resets_us,
                    "keyframes": keyframes,
                },
                f,
            )
        open(os.path.join(tmp, COMPLETE), "w").close()
    except BaseException:  # a failed scene (a bad sweep, a full disk) leaves no temporary folder
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return publish_folder(tmp, final, marker=COMPLETE)

"""The per-scene jobs of the frames and shards stages (top-level functions: they go to workers)."""

from __future__ import annotations

import functools
import json
import os

from dogmflow.dogm_filter.config import DogmConfig


def open_adapter(dataset: str, dataroot: str, version: str):
    """The adapter of ``dataset`` (``'nuscenes'`` or ``'lyft'``)."""
    from dogmflow.datasets.lyft_adapter import LyftAdapter
    from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter

    return (LyftAdapter if dataset == "lyft" else NuScenesAdapter)(dataroot, version)


#: One adapter per worker process and dataset: loading the tables is the slow part.
_adapter = functools.lru_cache(maxsize=4)(open_adapter)


def frames_job(
    dataset: str, dataroot: str, version: str, scene: str, split: str, frames_dir: str, cfg: dict
) -> str:
    from .frames import run_frames_scene

    adapter = _adapter(dataset, dataroot, version)
    return run_frames_scene(
        adapter.load_scene(scene, check_files=True), frames_dir, DogmConfig.from_dict(cfg), dataset, split
    )


def shards_job(frames_dir: str, store: str, scene: str, split: str, flow_mode: str) -> int:
    from .sequences import build_scene_samples
    from .shards import write_scene

    samples = build_scene_samples(frames_dir, scene, flow_mode=flow_mode)
    write_scene(store, split, scene, samples)
    return len(samples["meta"])


def frames_scenes(frames_dir: str) -> dict[str, dict]:
    """{scene: its scene.json head (split, dataset, keyframe timestamps)} of the complete scenes."""
    from .frames import COMPLETE

    out = {}
    for name in sorted(os.listdir(frames_dir)):
        if name.startswith(".") or not os.path.isfile(os.path.join(frames_dir, name, COMPLETE)):
            continue
        with open(os.path.join(frames_dir, name, "scene.json")) as f:
            doc = json.load(f)
        out[name] = {
            "split": doc["split"],
            "dataset": doc["dataset"],
            "dogm_config": doc["dogm_config"],
            "timestamps": [kf["timestamp_us"] for kf in doc["keyframes"]],
        }
    return out


def shards_config(frames_dir: str, scenes: dict, flow_mode: str) -> dict:
    """The config a sample store built from ``frames_dir`` records (root attribute ``config``)."""
    from dogmflow.pipeline.lss_stage import describe_s_source

    first = next(iter(scenes.values()))
    return {
        "flow_mode": flow_mode,
        "s_source": describe_s_source(frames_dir, list(scenes)),
        "dogm_config": first["dogm_config"],
        "frames": os.path.abspath(frames_dir),
    }

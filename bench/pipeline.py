"""Benchmark of the pipeline stages (frames + shards) on the synthetic world, 1 and 2 workers.

Figures (the last line is one JSON object):

- ``samples_per_s_1w`` / ``samples_per_s_2w``: training samples out per wall second, frames and
  shards together, with 1 and 2 worker processes; ``speedup_2w`` their ratio (the goal: >= 1.8x);
- ``peak_rss_mb_per_worker``: the largest resident set of a worker process;
- ``bytes_per_sample``: bytes of the Zarr store per sample (zstd, float16/uint8);
- ``frames_s_per_sweep``, ``shards_s_per_sample``: per-unit costs on one core;
- ``scene_core_s``: their projection to a nuScenes-size scene (20 s: 201 sweeps at 10 Hz, 33
  samples), in core-seconds; the project's goal is at most 20 s;
- ``unit_core_s_ratio_2w``: the workers' own seconds on their units with 2 workers over those with
  1: near 1 where the two workers do not slow each other down (then what ``speedup_2w`` lacks of
  2 is the pools' start-up and the wait for the last scene), above 1 where they contend (memory,
  caches, a shared core);
- ``trainval_16core_min``: what that makes nuScenes trainval (850 scenes) on one 16-core machine,
  one worker per core, at this run's 2-worker scaling per pair of cores (``speedup_2w / 2`` of
  linear), in minutes.

Usage: ``python bench/pipeline.py [--quick]`` (``--quick``: 2 scenes of 6 s, under 3 minutes;
default: 4 scenes of 20 s).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time

from dogmflow.datasets.frames_store import complete_scenes
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.datasets.synthetic import SynthConfig, generate_world
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.pipeline.executor import run_units
from dogmflow.pipeline.sample_store import create_store
from dogmflow.pipeline.stages.frames import frames_job
from dogmflow.pipeline.stages.shards import shards_job

#: Scenes of nuScenes trainval (the 700 + 150 of v1.0-trainval).
TRAINVAL_SCENES = 850


def timed_frames(*args) -> tuple[float, float]:
    start = time.perf_counter()
    frames_job(*args)
    return time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def timed_shards(*args) -> tuple[float, float, int]:
    start = time.perf_counter()
    n = shards_job(*args)
    return time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, n


def run(world: str, version: str, out: str, workers: int, cfg: DogmConfig) -> dict:
    adapter = NuScenesAdapter(world, version)
    scenes = [(s, split) for split in adapter.splits() for s in adapter.scene_names(split)]
    frames_dir, store = os.path.join(out, "frames"), os.path.join(out, "store.zarr")
    start = time.perf_counter()
    fr = run_units(
        timed_frames,
        [(s, ("nuscenes", world, version, s, split, frames_dir, cfg.to_dict())) for s, split in scenes],
        workers=workers,
        desc=f"frames x{workers}",
    )
    create_store(store, dataset="synthetic", config={"bench": True})
    heads = complete_scenes(frames_dir)
    sh = run_units(
        timed_shards,
        [(s, (frames_dir, store, s, heads[s]["split"], "centroid")) for s in heads],
        workers=workers,
        desc=f"shards x{workers}",
    )
    wall = time.perf_counter() - start
    if not all(r.ok for r in fr + sh):
        raise RuntimeError([r.detail for r in fr + sh if not r.ok])
    frames_res = [r.value for r in fr]
    shards_res = [r.value for r in sh]
    n_samples = sum(n for _, _, n in shards_res)
    n_sweeps = sum(len(adapter.load_scene(s).at_rate(10.0).frames) for s, _ in scenes)
    size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(store) for f in fs)
    return {
        "wall_s": wall,
        "samples": n_samples,
        "sweeps": n_sweeps,
        "bytes": size,
        "frames_s": sum(t for t, _ in frames_res),
        "shards_s": sum(t for t, _, _ in shards_res),
        "rss_mb": max([m for _, m in frames_res] + [m for _, m, _ in shards_res]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 scenes of 6 s (< 3 min)")
    args = parser.parse_args()
    synth = SynthConfig(scene_duration_s=6.0) if args.quick else SynthConfig()
    n_scenes = 2 if args.quick else 4
    cfg = DogmConfig()
    with tempfile.TemporaryDirectory() as tmp:
        world = os.path.join(tmp, "world")
        generate_world(world, n_scenes=n_scenes, seed=0, cfg=synth, workers=2)
        # One core per worker in both runs (the pool's initializer does it for the workers), so
        # that the ratio measures the runner's scaling and the per-unit costs are core-seconds.
        import cv2
        import numba

        threads = numba.get_num_threads()
        numba.set_num_threads(1)
        cv2.setNumThreads(1)
        one = run(world, synth.version, os.path.join(tmp, "w1"), 1, cfg)
        numba.set_num_threads(threads)
        two = run(world, synth.version, os.path.join(tmp, "w2"), 2, cfg)
    frames_s_per_sweep = one["frames_s"] / one["sweeps"]
    shards_s_per_sample = one["shards_s"] / max(one["samples"], 1)
    scene_core_s = 201 * frames_s_per_sweep + 33 * shards_s_per_sample
    efficiency = (one["wall_s"] / two["wall_s"]) / 2  # per core, as 2 workers scale on this host
    figures = {
        "samples_per_s_1w": round(one["samples"] / one["wall_s"], 3),
        "samples_per_s_2w": round(two["samples"] / two["wall_s"], 3),
        "speedup_2w": round(one["wall_s"] / two["wall_s"], 2),
        "unit_core_s_ratio_2w": round(
            (two["frames_s"] + two["shards_s"]) / (one["frames_s"] + one["shards_s"]), 2
        ),
        "peak_rss_mb_per_worker": round(max(one["rss_mb"], two["rss_mb"]), 0),
        "bytes_per_sample": int(one["bytes"] / max(one["samples"], 1)),
        "frames_s_per_sweep": round(frames_s_per_sweep, 3),
        "shards_s_per_sample": round(shards_s_per_sample, 3),
        "scene_core_s": round(scene_core_s, 1),
        "trainval_16core_min": round(TRAINVAL_SCENES * scene_core_s / (16 * efficiency) / 60, 1),
        "bytes_per_scene": int(33 * one["bytes"] / max(one["samples"], 1)),
        "samples": one["samples"],
        "scenes": n_scenes,
    }
    for key, value in figures.items():
        print(f"{key:>24}: {value}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()

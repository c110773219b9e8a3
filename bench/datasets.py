"""Benchmark of the datasets stage: synthetic world generation and reading sweeps back.

Prints medians (these machines are shared and noisy) and, as its last line, one JSON object:

- ``raycast_compile_s``: first call of the Numba ray caster (compile or cache load);
- ``raycast_ms_per_sweep``: one 32-beam LIDAR_TOP sweep (rays x boxes, steady state);
- ``render_ms_per_image``: one camera image;
- ``synth_s_per_scene``: one whole scene written (sweeps, images, truth), one worker;
- ``mb_per_scene``: its size on disk;
- ``load_scene_s``: the nuScenes adapter building a Scene from the tables;
- ``lidar_read_ms``: read + validate + to ego frame, per sweep, ours;
- ``devkit_lidar_read_ms``: the same with nuscenes-devkit's ``LidarPointCloud.from_file`` and
  ``transform``, the reference; ``read_speedup`` = devkit / ours.

Usage: ``python bench/datasets.py [--quick]`` (``--quick``: shorter scene, fewer repeats).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time

import numpy as np
from nuscenes.utils.data_classes import LidarPointCloud

from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.datasets.synthetic import SynthConfig, generate_world
from dogmflow.datasets.synthetic.layout import build_scene
from dogmflow.datasets.synthetic.render import render_camera
from dogmflow.datasets.synthetic.sensors import (
    CAMERAS,
    boxes_at,
    image_size,
    layout_from_ego_at,
    simulate_sweep,
)


def timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        out.append(time.perf_counter() - start)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="8 s scene, fewer repeats (< 1 min)")
    args = parser.parse_args()
    repeats = 5 if args.quick else 20
    cfg = SynthConfig(scene_duration_s=8.0) if args.quick else SynthConfig()

    layout = build_scene("bench", np.random.default_rng(0), cfg)
    rng = np.random.default_rng(1)
    compile_s = timed(lambda: simulate_sweep(layout, 0.0, cfg, rng), 1)[0]
    sweep_s = timed(lambda: simulate_sweep(layout, 5.0, cfg, rng), repeats)
    n_points = simulate_sweep(layout, 5.0, cfg, rng).points.shape[1]

    cam = CAMERAS[0]
    colors = [a.color_bgr for a in layout.agents] + [s.color_bgr for s in layout.solids]
    pose = layout_from_ego_at(layout, 5.0) @ cam.ego_from_camera()
    render_s = timed(
        lambda: render_camera(
            layout,
            boxes_at(layout, 5.0),
            colors,
            pose,
            cam.intrinsics(cfg.image_scale),
            image_size(cfg.image_scale),
        ),
        repeats,
    )

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        summary = generate_world(tmp, n_scenes=1, seed=0, cfg=cfg, workers=1)
        synth_s = time.perf_counter() - start
        load_s = timed(lambda: NuScenesAdapter(tmp, cfg.version).load_scene("scene-0001"), 3)
        scene = NuScenesAdapter(tmp, cfg.version).load_scene("scene-0001")
        frames = scene.frames[: min(len(scene.frames), 40)]
        ours = timed(lambda: [f.load_lidar() for f in frames], 3)

        def devkit_read():
            for f in frames:
                pc = LidarPointCloud.from_file(f.lidar_path)
                pc.rotate(f.ego_from_lidar[:3, :3])
                pc.translate(f.ego_from_lidar[:3, 3])

        theirs = timed(devkit_read, 3)

    ms = lambda xs, n=1: 1e3 * statistics.median(xs) / n  # noqa: E731
    figures = {
        "raycast_compile_s": round(compile_s, 3),
        "raycast_ms_per_sweep": round(ms(sweep_s), 2),
        "points_per_sweep": int(n_points),
        "render_ms_per_image": round(ms(render_s), 2),
        "synth_s_per_scene": round(synth_s, 2),
        "scene_duration_s": cfg.scene_duration_s,
        "mb_per_scene": round(summary.bytes_on_disk / 1e6, 1),
        "load_scene_s": round(statistics.median(load_s), 3),
        "lidar_read_ms": round(ms(ours, len(frames)), 3),
        "devkit_lidar_read_ms": round(ms(theirs, len(frames)), 3),
    }
    figures["read_speedup"] = round(figures["devkit_lidar_read_ms"] / figures["lidar_read_ms"], 2)
    for key, value in figures.items():
        print(f"{key:>24}: {value}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()

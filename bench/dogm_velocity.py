"""What velocity the DOGM reports on static and on moving things, at the filter's own grid.

The filter runs (``DogmConfig()``) over the sweeps of synthetic scenes, and at every keyframe
after a warm-up its ``V <2, H, W>`` is read on four kinds of cell:

- ``static``: every cell with ``P_stat > 0.5`` outside the annotated boxes (walls, buildings,
  kerbs, poles);
- ``parked``: the occupied cells (``P_stat + P_dyn > 0.5``) of vehicles whose annotated speed is
  at most 0.5 m/s;
- ``moving``: the occupied cells of vehicles faster than 0.5 m/s; beside ``|V|`` there,
  ``speed_error_mps``, per box, the difference of the dynamic-mass-weighted mean ``|V|`` of its
  cells and the annotated speed, and ``dynamic_share``, the share of its occupied cells with
  ``P_dyn > P_stat``;
- ``real_static``: the ``P_stat > 0.5`` cells of the repo's real nuScenes keyframe (one sweep).

For each, the mean, median and 90th percentile of ``|V|`` (m/s) and the cell count. A static cell
should read 0: any speed there is what a constant-velocity user, and the network, are fed.

Usage: ``python bench/dogm_velocity.py [--quick] [--scenes N] [--seed S]`` (``--quick``: one scene
of 6 s). The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from dogmflow.datasets import geometry
from dogmflow.datasets.categories import AgentClass
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.datasets.synthetic import SynthConfig, generate_world
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.filter import DogmFilter
from dogmflow.pipeline.labels.ground_truth import footprint_cells, target_from_box

MOVING_MPS = 0.5
WARM_UP_S = 1.0  # keyframes before this are not measured: the filter is still learning
REALDATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "realdata" / "nuscenes-scene0061-kf0"


def summary(speeds: list[np.ndarray]) -> dict:
    """Mean, median, p90 (m/s) and count of the pooled speeds."""
    v = np.concatenate(speeds) if speeds else np.zeros(0)
    if v.size == 0:
        return {"n": 0, "mean": None, "median": None, "p90": None}
    return {
        "n": int(v.size),
        "mean": round(float(v.mean()), 3),
        "median": round(float(np.median(v)), 3),
        "p90": round(float(np.percentile(v, 90)), 3),
    }


def measure_scene(scene, cfg: DogmConfig, acc: dict) -> None:
    """Run the filter over ``scene``'s sweeps; add the keyframes' speeds to ``acc``'s lists."""
    grid, flt = cfg.grid, DogmFilter(cfg)
    t0 = scene.frames[0].timestamp_us
    for frame in scene.frames:
        dogm = flt.process(frame)
        if not frame.is_keyframe or (frame.timestamp_us - t0) * 1e-6 < WARM_UP_S:
            continue
        P, V = dogm.P, dogm.V.astype(np.float64)
        speed = np.hypot(V[0], V[1])
        occupied = (P[1] + P[2]) > 0.5
        in_box = np.zeros(grid.shape, bool)
        ego_from_global = geometry.invert(frame.global_from_ego)
        for box in frame.boxes:
            rows, cols = footprint_cells(target_from_box(box, ego_from_global), box.size_wlh, grid)
            in_box[rows, cols] = True
            if box.agent_class != AgentClass.VEHICLE or len(rows) == 0:
                continue
            occ = occupied[rows, cols]
            if not occ.any():
                continue
            r, c = rows[occ], cols[occ]
            if not box.is_dynamic(MOVING_MPS):
                acc["parked"].append(speed[r, c])
                continue
            acc["moving"].append(speed[r, c])
            dyn = P[2][r, c]
            if dyn.sum() > 0:
                acc["speed_error"].append(np.array([np.average(speed[r, c], weights=dyn) - box.speed]))
            acc["dynamic_share"].append(np.array([float((P[2][r, c] > P[1][r, c]).mean())]))
        acc["static"].append(speed[(P[1] > 0.5) & ~in_box])


def measure_real(cfg: DogmConfig) -> dict:
    """``|V|`` on the static cells of the real keyframe after its one sweep."""
    adapter = NuScenesAdapter(str(REALDATA), "v1.0-derived")
    scene = adapter.load_scene(next(n for split in adapter.splits() for n in adapter.scene_names(split)))
    dogm = DogmFilter(cfg).process(scene.frames[0])
    speed = np.hypot(dogm.V[0].astype(np.float64), dogm.V[1].astype(np.float64))
    return summary([speed[dogm.P[1] > 0.5]])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="one scene of 6 s")
    ap.add_argument("--scenes", type=int, default=2, help="synthetic scenes (ignored with --quick)")
    ap.add_argument("--seed", type=int, default=11, help="the world's seed")
    ap.add_argument("--workdir", default=None, help="where the world is written (default: a temp dir)")
    args = ap.parse_args()
    n_scenes, duration = (1, 6.0) if args.quick else (args.scenes, 10.0)
    synth = SynthConfig(scene_duration_s=duration)
    cfg = DogmConfig()
    acc: dict[str, list[np.ndarray]] = {
        k: [] for k in ("static", "parked", "moving", "speed_error", "dynamic_share")
    }
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
        world = os.path.join(tmp, "world")
        generate_world(world, n_scenes=n_scenes, seed=args.seed, cfg=synth, workers=1)
        adapter = NuScenesAdapter(world, synth.version)
        for name in (n for split in adapter.splits() for n in adapter.scene_names(split)):
            measure_scene(adapter.load_scene(name), cfg, acc)
    errors = np.concatenate(acc["speed_error"]) if acc["speed_error"] else np.zeros(0)
    shares = np.concatenate(acc["dynamic_share"]) if acc["dynamic_share"] else np.zeros(0)
    result = {
        "scenes": n_scenes,
        "scene_s": duration,
        "seed": args.seed,
        "static": summary(acc["static"]),
        "parked": summary(acc["parked"]),
        "moving": summary(acc["moving"]),
        "moving_boxes": int(errors.size),
        "moving_speed_error_mps": {
            "mean": round(float(errors.mean()), 3) if errors.size else None,
            "mean_abs": round(float(np.abs(errors).mean()), 3) if errors.size else None,
        },
        "moving_dynamic_share": round(float(shares.mean()), 3) if shares.size else None,
        "real_static": measure_real(cfg),
        "seconds": round(time.perf_counter() - start, 1),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()

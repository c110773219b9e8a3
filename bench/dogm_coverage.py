"""How well a perfect O^dyn covers dynamic pedestrians and cyclists, on the val split of a world.

"Perfect O^dyn" is the shards' annotation-corrected future-DOGM target: the ``O_dyn`` channel of
``fut_ogm`` (datasets/shards.py). The script builds a synthetic world (the demo's by default: 4
scenes, seed 0, the full ``SynthConfig``), runs the frames stage (the DOGM filter, default
``DogmConfig``) on its val scenes and the shards stage on that, then reads the store back and
measures, per future step tau = 0.5 .. 2.5 s:

- ``per_cell``: of the footprint cells of dynamic pedestrians (``fut_ped`` channel 1) and cyclists
  (``fut_cyc`` channel 1), the share with O^dyn > 0.5, and beside it the share within 0.2 m of a
  LiDAR return of such an agent (``near_return``): the physical ceiling, since a LiDAR sees an
  agent's near surface, never its inside or its far side;
- ``per_agent``: the share of dynamic pedestrians / cyclists (annotation boxes at t + tau whose
  footprint lies on the sample grid) with at least one footprint cell of O^dyn > 0.5;
  ``per_agent_with_returns``: the same over the agents that have at least one LiDAR return.

An agent's returns are the points of the keyframe's sweep inside its annotated 3-D box.

Usage: ``python bench/dogm_coverage.py [--quick] [--scenes N] [--seed S] [--workdir DIR]``
(``--quick``: 2 scenes of 8 s). The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np

from dogmflow.datasets import geometry
from dogmflow.datasets.categories import AgentClass
from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.datasets.records import Box
from dogmflow.datasets.shards import FUTURE_S, N_FUTURE, N_PAST, OGM_CHANNELS, complete_scenes, open_store
from dogmflow.datasets.synthetic import SynthConfig, generate_world
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.pipeline.labels.ground_truth import footprint_cells, target_from_box
from dogmflow.pipeline.labels.windows import windows

try:  # windows that never span a filter reset (engineer D); older trees have no resets
    from dogmflow.pipeline.labels.windows import scene_resets
except ImportError:  # pragma: no cover - older tree
    scene_resets = None

try:  # the frames store's reader moved into datasets/ (engineer C); older trees keep it in pipeline/
    from dogmflow.datasets.frames_store import load_frames_scene
except ImportError:  # pragma: no cover - older tree
    from dogmflow.datasets.frames_store import load_frames_scene

#: A footprint cell counts as "seen" when its centre is within this distance (m) of a return.
NEAR_M = 0.2
CLASSES = {AgentClass.PEDESTRIAN: "fut_ped", AgentClass.CYCLIST: "fut_cyc"}


def build(workdir: str, n_scenes: int, seed: int, cfg: SynthConfig, workers: int) -> dict:
    """World -> frames (val scenes) -> shards. Returns paths and timings."""
    from dogmflow.pipeline.cli import main as cli_main
    from dogmflow.pipeline.stages.frames import run_frames_scene

    world, frames_dir = os.path.join(workdir, "world"), os.path.join(workdir, "frames")
    store = os.path.join(workdir, "store.zarr")
    start = time.perf_counter()
    summary = generate_world(world, n_scenes=n_scenes, seed=seed, cfg=cfg, workers=workers)
    synth_s = time.perf_counter() - start
    adapter = NuScenesAdapter(world, cfg.version)
    val = summary.splits["val"]
    start = time.perf_counter()
    dogm_cfg = DogmConfig()
    os.makedirs(frames_dir, exist_ok=True)
    with open(os.path.join(frames_dir, "frames_config.json"), "w") as f:  # as `dogmflow frames` writes it
        json.dump(
            {
                "dataset": "nuscenes",
                "dataroot": os.path.abspath(world),
                "version": cfg.version,
                "dogm_config": dogm_cfg.to_dict(),
            },
            f,
        )
    for scene in val:  # only the val scenes are measured: the train ones are not filtered at all
        run_frames_scene(adapter.load_scene(scene), frames_dir, dogm_cfg, "nuscenes", "val")
    frames_s = time.perf_counter() - start
    start = time.perf_counter()
    code = cli_main(["shards", "--frames", frames_dir, "--out", store, "--workers", "1"])
    if code:
        raise SystemExit(f"dogmflow shards failed with exit code {code}")
    return {
        "adapter": adapter,
        "frames": frames_dir,
        "store": store,
        "val_scenes": val,
        "world_mb": round(summary.bytes_on_disk / 1e6, 1),
        "synth_s": round(synth_s, 1),
        "frames_s": round(frames_s, 1),
        "shards_s": round(time.perf_counter() - start, 1),
    }


def returns_in_box(points_global: np.ndarray, box: Box) -> np.ndarray:
    """<np.float64: 3, k> the points (global frame) inside ``box``'s 3-D extent."""
    local = geometry.transform_points(geometry.invert(box.global_from_box()), points_global)
    w, l, h = box.size_wlh
    inside = (np.abs(local[0]) <= l / 2) & (np.abs(local[1]) <= w / 2) & (np.abs(local[2]) <= h / 2)
    return points_global[:, inside]


def near_cells(points_t: np.ndarray, grid: GridSpec, radius_m: float = NEAR_M) -> np.ndarray:
    """<np.bool_: H, W> cells whose centre lies within ``radius_m`` of a point (x, y in ego(t), m)."""
    out = np.zeros(grid.shape, bool)
    if points_t.shape[1] == 0:
        return out
    r, c = grid.cell_from_metres(points_t[0], points_t[1])
    reach = int(np.ceil(radius_m / grid.resolution)) + 1
    offsets = np.arange(-reach, reach + 1)
    rows = np.round(r)[:, None, None] + offsets[None, :, None]
    cols = np.round(c)[:, None, None] + offsets[None, None, :]
    rows, cols = np.broadcast_arrays(rows, cols)
    x, y = grid.metres_from_cell(rows, cols)
    close = np.hypot(x - points_t[0][:, None, None], y - points_t[1][:, None, None]) <= radius_m
    close &= (rows >= 0) & (rows < grid.rows) & (cols >= 0) & (cols < grid.cols)
    out[rows[close].astype(np.int64), cols[close].astype(np.int64)] = True
    return out


def _keyframe(ref) -> int:
    """The keyframe index of a window slot: an int, or a FrameRef (a, b, w) taken at its nearer end."""
    if isinstance(ref, int | np.integer):
        return int(ref)
    return int(ref.a if ref.w <= 0.5 else ref.b)


def reopen(workdir: str) -> dict:
    """The paths of a workdir that an earlier run built (``--measure-only``)."""
    world = os.path.join(workdir, "world")
    with open(os.path.join(world, "synth_config.json")) as f:
        version = json.load(f)["config"]["version"]
    adapter = NuScenesAdapter(world, version)
    size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(world) for f in fs)
    return {
        "adapter": adapter,
        "frames": os.path.join(workdir, "frames"),
        "store": os.path.join(workdir, "store.zarr"),
        "val_scenes": adapter.scene_names("val"),
        "world_mb": round(size / 1e6, 1),
        "synth_s": None,
        "frames_s": None,
        "shards_s": None,
    }


def measure(built: dict) -> dict:
    """The coverage figures of the store's val split (see the module docstring)."""
    root = open_store(built["store"])
    grid = GridSpec.from_dict(root.attrs["grid"])
    dyn = OGM_CHANNELS.index("O_dyn")
    cells = {c: np.zeros((3, N_FUTURE), np.int64) for c in CLASSES}  # footprint, O_dyn, near return
    agents = {c: np.zeros((4, N_FUTURE), np.int64) for c in CLASSES}  # all, covered, with returns, covered
    n_samples = 0
    for scene in complete_scenes(root, "val"):
        group = root["val"][scene]
        doc = load_frames_scene(built["frames"], scene)
        keyframes, threshold = doc["keyframes"], float(doc["dynamic_speed_mps"])
        times = [kf["timestamp_us"] for kf in keyframes]
        picks = [
            [_keyframe(ref) for ref in pick]
            for pick in (windows(times, scene_resets(doc)) if scene_resets else windows(times))
        ]
        lidar = {f.token: f for f in built["adapter"].load_scene(scene).keyframes}
        points: dict[int, np.ndarray] = {}  # keyframe index -> sweep in the global frame
        meta = np.asarray(group["meta"][:])
        for n in range(meta.shape[0]):
            idx = picks[n]
            if idx[N_PAST - 1] != int(meta[n, 0]):
                raise SystemExit(f"{scene}: sample {n} is keyframe {meta[n, 0]}, the windows say {idx}")
            t_from_global = geometry.invert(np.asarray(keyframes[idx[N_PAST - 1]]["global_from_ego"]))
            o_dyn = np.asarray(group["fut_ogm"][n])[:, dyn] > 0.5  # <bool: 5, H, W>
            masks = {c: np.asarray(group[name][n])[:, 1].astype(bool) for c, name in CLASSES.items()}
            n_samples += 1
            for f in range(N_FUTURE):
                k = idx[N_PAST + f]
                kf = keyframes[k]
                if k not in points:
                    frame = lidar[kf["token"]]
                    points[k] = geometry.transform_points(
                        frame.global_from_ego, frame.load_lidar().points.astype(np.float64)
                    )
                for cls in CLASSES:
                    near = np.zeros(grid.shape, bool)
                    for box in kf["boxes"]:
                        if box.agent_class != cls or not box.is_dynamic(threshold):
                            continue
                        hits = returns_in_box(points[k], box)
                        near |= near_cells(geometry.transform_points(t_from_global, hits), grid)
                        rows, cols = footprint_cells(target_from_box(box, t_from_global), box.size_wlh, grid)
                        if len(rows) == 0:
                            continue
                        covered = bool(o_dyn[f][rows, cols].any())
                        agents[cls][:, f] += (1, covered, hits.shape[1] > 0, covered and hits.shape[1] > 0)
                    mask = masks[cls][f]
                    cells[cls][:, f] += (mask.sum(), (mask & o_dyn[f]).sum(), (mask & near).sum())

    def share(a, b):
        return round(float(a) / float(b), 4) if b else None

    taus = [f"tau_{s:g}s" for s in FUTURE_S]
    out = {"per_cell": {}, "per_agent": {}, "per_agent_with_returns": {}, "counts": {}}
    for cls in CLASSES:
        c, a = cells[cls], agents[cls]
        out["per_cell"][cls.value] = {
            "o_dyn": share(c[1].sum(), c[0].sum()),
            "near_return": share(c[2].sum(), c[0].sum()),
            "o_dyn_by_tau": dict(zip(taus, (share(c[1, f], c[0, f]) for f in range(N_FUTURE)))),
        }
        out["per_agent"][cls.value] = dict(zip(taus, (share(a[1, f], a[0, f]) for f in range(N_FUTURE))))
        out["per_agent_with_returns"][cls.value] = dict(
            zip(taus, (share(a[3, f], a[2, f]) for f in range(N_FUTURE)))
        )
        out["counts"][cls.value] = {
            "footprint_cells": int(c[0].sum()),
            "agent_steps": int(a[0].sum()),
            "agent_steps_with_returns": int(a[2].sum()),
        }
    out["samples"] = n_samples
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="2 scenes of 8 s instead of the demo's 4 of 20 s"
    )
    parser.add_argument("--scenes", type=int, help="scenes in the world (default 4; --quick 2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2, help="world generation processes")
    parser.add_argument(
        "--workdir", help="keep the world, frames and store here (default: a temporary folder)"
    )
    parser.add_argument(
        "--measure-only", action="store_true", help="measure the store an earlier run left in --workdir"
    )
    args = parser.parse_args()
    n_scenes = args.scenes or (2 if args.quick else 4)
    if n_scenes < 2:
        parser.error("--scenes must be >= 2 (the val split is the last fifth, at least one scene)")
    cfg = SynthConfig(scene_duration_s=8.0) if args.quick else SynthConfig()
    with tempfile.TemporaryDirectory() as tmp:
        workdir = args.workdir or tmp
        os.makedirs(workdir, exist_ok=True)
        start = time.perf_counter()
        if args.measure_only:
            if not args.workdir:
                parser.error("--measure-only needs --workdir")
            built = reopen(workdir)
        else:
            built = build(workdir, n_scenes, args.seed, cfg, args.workers)
        figures = measure(built)
        figures["world"] = {
            "scenes": n_scenes,
            "seed": args.seed,
            "scene_duration_s": cfg.scene_duration_s,
            "val_scenes": built["val_scenes"],
            "mb_on_disk": built["world_mb"],
            "synth_s": built["synth_s"],
            "frames_s": built["frames_s"],
            "shards_s": built["shards_s"],
        }
        figures["seconds"] = round(time.perf_counter() - start, 1)
    for key in ("per_cell", "per_agent", "per_agent_with_returns", "counts", "world"):
        print(f"{key:>24}: {json.dumps(figures[key])}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()

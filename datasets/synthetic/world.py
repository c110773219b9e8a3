"""Write a synthetic world as a real nuScenes dataroot (``dogmflow synth``).

Layout of the output::

    DIR/v1.0-synthetic/*.json         the 13 nuScenes tables
    DIR/v1.0-synthetic/splits.json    {"train": [...], "val": [...]} (custom versions have no split table)
    DIR/v1.0-synthetic/truth/*.json   exact agent and ego states at every sweep
    DIR/samples/, DIR/sweeps/         LIDAR_TOP .pcd.bin (float32 x 5) and CAM_* .jpg
    DIR/maps/*.png                    drivable-area raster, 0.1 m/px (the devkit's map mask)
    DIR/synth_config.json             the resolved config, seed and scene count
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

from tqdm import tqdm

from .config import SynthConfig
from .layout import WORLD_OFFSET, carriageways
from .maps import write_drivable_map
from .scene_writer import SceneJob, generate_scene, sensor_token, token
from .sensors import CAMERAS

log = logging.getLogger(__name__)

#: Categories used by the world, with their nuScenes-lidarseg index.
CATEGORIES = {
    "human.pedestrian.adult": 2,
    "vehicle.bicycle": 14,
    "vehicle.bus.rigid": 16,
    "vehicle.car": 17,
    "vehicle.truck": 23,
}
ATTRIBUTES = (
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "pedestrian.moving",
    "pedestrian.standing",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.sitting_lying_down",
)
VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))


@dataclass(frozen=True)
class WorldSummary:
    dataroot: str
    version: str
    scenes: list[str]
    splits: dict[str, list[str]]
    seconds: float
    bytes_on_disk: int


def split_scene_names(names: list[str]) -> dict[str, list[str]]:
    """Deterministic split: the last fifth of the scenes (at least one, when there are 2+) is val."""
    n_val = 0 if len(names) < 2 else max(1, round(0.2 * len(names)))
    return {"train": names[: len(names) - n_val], "val": names[len(names) - n_val :]}


def generate_world(
    out: str, n_scenes: int = 2, seed: int = 0, cfg: SynthConfig | None = None, workers: int = 2
) -> WorldSummary:
    """Generate ``n_scenes`` scenes into ``out``. The same seed and config give the same bytes."""
    cfg = cfg or SynthConfig()
    if n_scenes < 1:
        raise ValueError(f"need at least one scene, got {n_scenes}")
    start = time.perf_counter()
    table_dir = os.path.join(out, cfg.version)
    os.makedirs(table_dir, exist_ok=True)
    jobs = [SceneJob(out, i, seed, cfg) for i in range(n_scenes)]
    results: list[dict] = []
    with tqdm(total=n_scenes, desc="synth scenes", unit="scene") as bar:
        if workers > 1 and n_scenes > 1:
            # spawn, not fork: a forked child of a process whose Numba threads already ran dies.
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=min(workers, n_scenes), mp_context=ctx) as pool:
                for rows in pool.map(generate_scene, jobs):  # ordered: same bytes whatever the pool
                    results.append(rows)
                    bar.update()
        else:
            for job in jobs:
                results.append(generate_scene(job))
                bar.update()

    tables: dict[str, list[dict]] = {}
    for rows in results:
        for name, recs in rows.items():
            tables.setdefault(name, []).extend(recs)
    crossing_logs = [r["token"] for r in tables["log"] if r["location"] == "synthetic-crossing"]
    tables["sensor"] = [
        {"token": sensor_token(seed, "LIDAR_TOP"), "channel": "LIDAR_TOP", "modality": "lidar"}
    ] + [
        {"token": sensor_token(seed, c.channel), "channel": c.channel, "modality": "camera"}
        for c in (CAMERAS if cfg.cameras else ())
    ]
    tables["category"] = [
        {"token": token("category", n), "name": n, "description": f"synthetic {n}", "index": i}
        for n, i in CATEGORIES.items()
    ]
    tables["attribute"] = [
        {"token": token("attribute", n), "name": n, "description": f"synthetic {n}"} for n in ATTRIBUTES
    ]
    tables["visibility"] = [
        {"token": t, "level": lvl, "description": f"visible share {lvl}"} for t, lvl in VISIBILITY
    ]
    shared = []  # the crossing's map, shared by its scenes; each procedural scene has its own
    if crossing_logs:
        rel = write_drivable_map(
            out, "maps/synthetic-crossing.png", [(p, []) for p in carriageways(world_half=WORLD_OFFSET[0])]
        )
        shared = [
            {
                "token": token(seed, "map"),
                "log_tokens": crossing_logs,
                "category": "semantic_prior",
                "filename": rel,
            }
        ]
    tables["map"] = shared + tables.get("map", [])
    for name, recs in tables.items():
        with open(os.path.join(table_dir, f"{name}.json"), "w") as f:
            json.dump(recs, f, indent=0)

    names = [j.name for j in jobs]
    splits = split_scene_names(names)
    with open(os.path.join(table_dir, "splits.json"), "w") as f:
        json.dump(splits, f, indent=1)
    with open(os.path.join(out, "synth_config.json"), "w") as f:
        json.dump({"seed": seed, "scenes": n_scenes, "config": cfg.to_dict()}, f, indent=1)
    size = sum(os.path.getsize(os.path.join(d, fn)) for d, _, fns in os.walk(out) for fn in fns)
    return WorldSummary(out, cfg.version, names, splits, time.perf_counter() - start, size)


def scene_streets(dataroot: str, version: str) -> dict[str, dict]:
    """``{scene: {"topology", "params"}}`` from the truth sidecars of a generated world."""
    folder = os.path.join(dataroot, version, "truth")
    out = {}
    for name in sorted(os.listdir(folder)):
        if name.endswith(".json"):
            with open(os.path.join(folder, name)) as f:
                out[name[: -len(".json")]] = json.load(f).get("street", {"topology": "crossing"})
    return out


def held_out_by_layout(streets: dict[str, dict], splits: dict[str, list[str]]) -> bool:
    """True when no val scene's street (topology and every drawn dimension) is a train scene's.
    The crossing has one fixed geometry: a world with crossing scenes in both splits is not."""
    key = lambda street: json.dumps(street, sort_keys=True)  # noqa: E731
    train = {key(streets[s]) for s in splits.get("train", [])}
    return all(key(streets[s]) not in train for s in splits.get("val", []))

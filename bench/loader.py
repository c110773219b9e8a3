"""Benchmark of the training DataLoader: samples per second read from a sample store, against the
training step's own rate, so that a run can be shown not to starve on the data.

Figures (the last line is one JSON object):

- ``samples_per_s``: ``{workers: samples/s}`` at batch 2 for 0, 1 and 2 DataLoader workers, as
  ``model/train.py`` reads (``ShardDataset``, shuffled; the workers' start-up excluded: the first
  batch is not timed);
- ``train_samples_per_s``: full training steps of the paper's network (forward with the
  posterior, every loss term, backward, Adam) at batch 2 on this machine, on the store's grid;
- ``loader_over_train``: each loader rate over the training rate (>= 1: the step waits on nothing);
- ``paper_gpu_samples_per_s``: 60, the paper's one-GPU training rate, and ``loader_over_paper_gpu``:
  what a GPU run would need of the loader;
- ``bytes_per_sample`` of the store, ``grid``, ``store``.

Without ``--store`` it writes a store of synthetic scenes in a temporary folder: zeros with moving
blocks, smooth fields and sparse agents, which compress about as the real ones do. With
``--store`` it reads that store's ``train`` split.

Usage: ``python bench/loader.py [--quick] [--store STORE.zarr] [--grid 240|120]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time

import numpy as np
import torch

from dogmflow.datasets.grid import SAMPLE_GRID, GridSpec
from dogmflow.datasets.shards import ShardDataset, array_specs

#: The paper's training rate on one GPU, samples per second.
PAPER_GPU_SAMPLES_PER_S = 60.0


def synthetic_samples(n: int, grid: GridSpec, seed: int) -> dict[str, np.ndarray]:
    """Schema-valid samples that compress as real ones do: mostly free or unknown, walls, a few
    vehicles moving through the frames, velocities on them, flow on their future cells."""
    rng = np.random.default_rng(seed)
    H, W = grid.shape
    out = {name: np.zeros((n,) + shape, dtype) for name, (shape, dtype) in array_specs(grid).items()}
    yy, xx = np.mgrid[0:H, 0:W]
    for i in range(n):
        unk = 0.5 + 0.5 * np.tanh((np.hypot(yy - H / 2, xx - W / 2) - 0.4 * H) / (0.05 * H))
        stat = np.zeros((H, W), np.float32)
        for _ in range(4):  # walls
            r = int(rng.integers(0, H - 4))
            stat[r : r + max(1, H // 120), :] = 0.9
        cars = [(int(rng.integers(H // 4, 3 * H // 4)), int(rng.integers(0, W - 8)), int(rng.integers(1, 4)))]
        cars += [(int(rng.integers(0, H - 16)), int(rng.integers(0, W - 8)), 0) for _ in range(5)]
        for slot in range(8):
            dyn = np.zeros((H, W), np.float32)
            veh = np.zeros((H, W), np.uint8)
            for r0, c0, speed in cars:
                r = max(0, min(H - 16, r0 - speed * (slot - 2)))
                (dyn if speed else stat)[r : r + H // 15, c0 : c0 + W // 30] = 0.9
                veh[r : r + H // 15, c0 : c0 + W // 30] = 1
            u = np.minimum(unk, 1.0 - stat - dyn).astype(np.float32)
            if slot < 3:
                out["inputs"][i, slot, :3] = (u, stat, dyn)
                out["inputs"][i, slot, 3] = np.where(dyn > 0, 2.0, 0.0)
                out["inputs"][i, slot, 5] = veh
                if slot == 2:
                    out["det"][i, 0] = veh
            else:
                f = slot - 3
                out["fut_veh"][i, f] = veh
                out["fut_flow"][i, f, 0] = np.where(dyn > 0, -1.0, 0.0)
                out["fut_ogm"][i, f] = (u, stat, dyn)
        out["meta"][i] = (i, 1_000_000 * i, i)
    return out


def write_store(path: str, grid: GridSpec, scenes: int, per_scene: int) -> None:
    from dogmflow.pipeline.sample_store import create_store, write_scene

    manifest = {f"train/scene-{k:04d}": per_scene for k in range(scenes)}
    create_store(path, dataset="synthetic", config={"bench": "loader"}, grid=grid, manifest=manifest)
    for k in range(scenes):
        write_scene(path, "train", f"scene-{k:04d}", synthetic_samples(per_scene, grid, seed=k))


def loader_rate(data: ShardDataset, workers: int, batches: int) -> float:
    """Samples per second of the training loader over ``batches`` batches of 2, the first untimed."""
    loader = torch.utils.data.DataLoader(
        data, batch_size=2, shuffle=True, num_workers=workers, persistent_workers=False, drop_last=True
    )
    it = iter(loader)
    next(it)  # the workers' start-up and the first batch
    start = time.perf_counter()
    n = 0
    for _ in range(batches):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        n += len(batch["scene"])
    return n / (time.perf_counter() - start)


def train_rate(data: ShardDataset, steps: int) -> float:
    """Samples per second of full training steps of the paper's network at batch 2."""
    from dogmflow.model.config import ForecastConfig
    from dogmflow.model.network import DogmFlowNet

    torch.manual_seed(0)
    net = DogmFlowNet(ForecastConfig(), data.grid).train()
    optimizer = torch.optim.Adam(net.parameters(), lr=3e-4)
    batch = next(iter(torch.utils.data.DataLoader(data, batch_size=2)))

    def step() -> None:
        terms = net.loss(net(batch), batch)
        optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        optimizer.step()

    step()  # warm-up
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return 2 / statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer batches and steps (about 2 minutes here)")
    ap.add_argument("--store", help="a sample store to read (its train split); default: a synthetic one")
    ap.add_argument(
        "--grid", type=int, default=240, help="cells per side of the synthetic store (240: paper)"
    )
    args = ap.parse_args()
    batches, steps = (20, 2) if args.quick else (100, 5)
    with tempfile.TemporaryDirectory() as tmp:
        store = args.store
        if store is None:
            store = os.path.join(tmp, "store.zarr")
            grid = GridSpec(args.grid, args.grid, SAMPLE_GRID.extent_m[0] / args.grid)
            write_store(store, grid, scenes=4, per_scene=10 if args.quick else 30)
        data = ShardDataset(store, "train")
        train = os.path.join(store, "train")
        size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(train) for f in fs)
        figures: dict = {
            "store": "synthetic" if args.store is None else os.path.abspath(store),
            "grid": f"{data.grid.rows}x{data.grid.cols} @ {data.grid.resolution:g} m",
            "samples": len(data),
            "bytes_per_sample": int(size / max(len(data), 1)),
            "threads": torch.get_num_threads(),
            "samples_per_s": {w: round(loader_rate(data, w, batches), 1) for w in (0, 1, 2)},
        }
        figures["train_samples_per_s"] = round(train_rate(data, steps), 2)
        figures["loader_over_train"] = {
            w: round(r / figures["train_samples_per_s"], 1) for w, r in figures["samples_per_s"].items()
        }
        figures["paper_gpu_samples_per_s"] = PAPER_GPU_SAMPLES_PER_S
        figures["loader_over_paper_gpu"] = {
            w: round(r / PAPER_GPU_SAMPLES_PER_S, 2) for w, r in figures["samples_per_s"].items()
        }
    for key, value in figures.items():
        print(f"{key:>24}: {value}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()

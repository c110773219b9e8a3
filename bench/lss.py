"""Benchmark of LSS inference: six cameras at 128 x 352, the fused model at its default size.

Figures (the last line is one JSON object):

- ``ms_per_frame``: median wall milliseconds of one forward pass (one keyframe: 6 images, the
  splat and the BEV encoder; no data loading) over ``--repeats`` runs after a warm-up;
- ``ms_p90``: their 90th percentile; ``lift_ms``: the image trunk + lift alone (median);
- ``params``: parameter count; ``peak_rss_mb``: the process's peak resident set;
- ``device``, ``threads``: where it ran.

Usage: ``python bench/lss.py [--quick] [--threads N] [--device cpu|cuda]`` (``--quick``: 3 timed
runs instead of 10; random inputs with a real nuScenes-like calibration, no weights needed).
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np
import torch

from dogmflow.datasets import geometry
from dogmflow.lss_seg.config import LssConfig
from dogmflow.lss_seg.geometry.frustum import ImageAug, aug_affine
from dogmflow.lss_seg.model import LiftSplatShoot, count_parameters

K = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
CAM_FROM_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # optical axis = ego +x


def inputs(cfg: LssConfig, device: str) -> tuple:
    yaws = np.deg2rad([55.0, 0.0, -55.0, 110.0, 180.0, -110.0])[: len(cfg.cameras)]
    e_from_c = [
        geometry.transform_from_yaw(y, [1.0, 0.0, 1.5])
        @ geometry.transform_from_quaternion(geometry.quaternion_from_rotation(CAM_FROM_AXES), [0, 0, 0])
        for y in yaws
    ]
    rot, trans = aug_affine(
        ImageAug(resize=cfg.test_resize, crop_xy=(0.0, 900 * cfg.test_resize - cfg.image_h)),
        (cfg.image_h, cfg.image_w),
    )
    n = len(yaws)
    f = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32, device=device)[None]  # noqa: E731
    images = torch.rand(1, n, 3, cfg.image_h, cfg.image_w, device=device)
    dogm = torch.rand(1, 3, *cfg.bev_grid.shape, device=device)
    return images, f([K] * n), f(e_from_c), f([rot] * n), f([trans] * n), dogm


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 timed runs (default 10)")
    parser.add_argument("--repeats", type=int)
    parser.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads (default 1: the machine is shared)"
    )
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = LssConfig()
    model = LiftSplatShoot(cfg).to(args.device).eval()
    x = inputs(cfg, args.device)
    repeats = args.repeats or (3 if args.quick else 10)
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    times, lift = [], []
    with torch.no_grad():
        model(*x)  # warm-up: allocations, kernels
        for _ in range(repeats):
            sync()
            t0 = time.perf_counter()
            out = model(*x)
            sync()
            times.append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            model.lift(x[0])
            sync()
            lift.append((time.perf_counter() - t0) * 1e3)
    assert out.shape == (1, 1) + cfg.bev_grid.shape and torch.isfinite(out).all()
    result = {
        "ms_per_frame": round(float(np.median(times)), 1),
        "ms_p90": round(float(np.percentile(times, 90)), 1),
        "lift_ms": round(float(np.median(lift)), 1),
        "params": count_parameters(model),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "device": args.device if args.device == "cpu" else torch.cuda.get_device_name(),
        "threads": args.threads,
        "cameras": len(cfg.cameras),
        "image_hw": [cfg.image_h, cfg.image_w],
        "bev": list(cfg.bev_grid.shape),
        "repeats": repeats,
    }
    print(
        f"LSS inference: {result['ms_per_frame']} ms per frame (median "
        f"of {repeats}), {result['params']:,} parameters"
    )
    print(json.dumps(result))


if __name__ == "__main__":
    main()

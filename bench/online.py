"""Benchmark of the online loop: per-stage latency of sweep in -> forecast out.

A synthetic scene at nuScenes size (34,688 LiDAR rays per sweep, six cameras) is replayed through
:class:`pipeline.online.OnlineForecaster` with a run config's DOGM filter, LSS and network
(default ``configs/demo.json``: the paper's DOGM, 1000 x 1000 cells and 10^6 particles; the demo's
LSS; the paper's network). Without ``--lss`` / ``--model`` the networks are untrained (built
from the config): the latency of a network does not depend on its weights. Sweeps are read from
disk before each step (``preload``), so ``dogm`` is the measurement grid + filter update alone.
The first ``--warmup-s`` seconds of the scene (JIT cache load, the reset's 10^6 births, torch's
first calls) are run but not counted.

Prints one JSON line: ``dogm_ms_p50/p90``, ``lss_ms_p50``, ``assembly_ms_p50``,
``predictor_ms_p50``, ``forecast_ms_p50/p90`` (lss + assembly + predictor, per keyframe),
``total_ms_p50`` (one step, per sweep), ``end_to_end_ms_p50`` (a step that ends in a forecast:
DOGM + forecast), ``misses_10hz`` (steps over 100 ms), ``device``,
``threads``, the goals and which stages miss them, and the counts.

Usage: ``python bench/online.py [--quick] [--device cpu|cuda] [--config demo] [--lss RUN --model RUN]``
(``--quick``: a 5 s scene, about 3 minutes on 2 loaded cores, the world generated once and reused).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile

GOALS_MS = {"dogm_ms_p50": 100.0, "forecast_ms_p50": 1000.0}  # 2 cores: a sweep at 10 Hz; a 0.5 s step
GPU_GOAL_TOTAL_MS = 80.0  # the paper's system on one V100; the goal on one H100


def bench_world(root: str, seconds: float) -> tuple[str, str]:
    """(dataroot, scene) of a one-scene synthetic world of ``seconds``, generated once into ``root``."""
    from dogmflow.datasets.synthetic import SynthConfig, generate_world

    cfg = SynthConfig(scene_duration_s=seconds)
    marker = os.path.join(root, "bench_world.json")
    want = {"seconds": seconds, "seed": 14}
    if not (os.path.isfile(marker) and json.load(open(marker)) == want):
        generate_world(root, n_scenes=1, seed=14, cfg=cfg, workers=1)
        with open(marker, "w") as f:
            json.dump(want, f)
    return root, cfg.version


def untrained(run_cfg):
    """(LSS, network) of ``run_cfg``, randomly initialised."""
    import torch

    from dogmflow.lss_seg.model import LiftSplatShoot
    from dogmflow.model.registry import build_model

    torch.manual_seed(0)
    return LiftSplatShoot(run_cfg.lss.updated(encoder_weights="")), build_model(run_cfg.networks["dogmflow"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a 5 s scene (default 20 s)")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--config", default="demo", help="run config: DOGM, LSS and network (configs/)")
    ap.add_argument("--lss", help="a trained LSS run (default: untrained, from --config)")
    ap.add_argument("--model", help="a trained forecaster run (default: untrained, from --config)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (2: the README machine)")
    ap.add_argument("--warmup-s", type=float, default=1.5)
    ap.add_argument("--world", default=os.path.join(tempfile.gettempdir(), "dogmflow-bench-online"))
    args = ap.parse_args()

    import torch

    from dogmflow.datasets.open import open_adapter
    from dogmflow.pipeline.online import LatencyLog, OnlineForecaster
    from dogmflow.pipeline.online.replay import replay
    from dogmflow.pipeline.run_config import RunConfig

    torch.set_num_threads(args.threads)
    seconds = 5.0 if args.quick else 20.0
    dataroot, version = bench_world(os.path.join(args.world, f"{seconds:g}s"), seconds)
    adapter = open_adapter("nuscenes", dataroot, version)
    scene = adapter.load_scene(adapter.scene_names(adapter.splits()[0])[0])
    cfg = RunConfig.load(args.config)
    lss, net = untrained(cfg)
    fc = OnlineForecaster(cfg.dogm, args.lss or lss, args.model or net, device=args.device)
    frames = scene.at_rate(10.0).frames
    t0 = frames[0].timestamp_us
    warm = [f for f in frames if (f.timestamp_us - t0) * 1e-6 < args.warmup_s]
    timed = frames[len(warm) :]
    replay(fc, warm, preload=True)
    fc.latency = LatencyLog()  # the warm-up is not counted
    rep = replay(fc, timed, preload=True)
    st = rep.latency

    def get(stage: str, key: str):
        return st.get(stage, {}).get(key)

    out = {
        "device": str(fc.device) + (f" ({torch.cuda.get_device_name()})" if fc.device.type == "cuda" else ""),
        "threads": torch.get_num_threads(),
        "config": args.config,
        "weights": "trained" if args.lss and args.model else "untrained (latency only)",
        "dogm_cells": list(cfg.dogm.grid.shape),
        "particles": cfg.dogm.n_particles,
        "dogm_ms_p50": get("dogm", "p50_ms"),
        "dogm_ms_p90": get("dogm", "p90_ms"),
        "dogm_ms_max": get("dogm", "max_ms"),
        "lss_ms_p50": get("lss", "p50_ms"),
        "assembly_ms_p50": get("assembly", "p50_ms"),
        "predictor_ms_p50": get("predictor", "p50_ms"),
        "forecast_ms_p50": get("forecast", "p50_ms"),
        "forecast_ms_p90": get("forecast", "p90_ms"),
        "total_ms_p50": get("total", "p50_ms"),
        "total_ms_p90": get("total", "p90_ms"),
        "end_to_end_ms_p50": get("end_to_end", "p50_ms"),
        "misses_10hz": get("total", "misses_10hz"),
        "sweeps": get("total", "n"),
        "forecasts": get("forecast", "n"),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0),
    }
    if fc.device.type == "cuda":
        out["goal_total_ms"] = GPU_GOAL_TOTAL_MS
        out["total_goal_met"] = bool(
            out["total_ms_p50"] is not None and out["total_ms_p50"] <= GPU_GOAL_TOTAL_MS
        )
    else:
        out["goals_ms"] = GOALS_MS
        out["misses_goal_by_ms"] = {
            k: round(out[k] - goal, 1) for k, goal in GOALS_MS.items() if out[k] is not None and out[k] > goal
        }
    print(json.dumps(out))


if __name__ == "__main__":
    main()

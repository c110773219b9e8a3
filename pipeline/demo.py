"""``dogmflow demo``: the whole pipeline on the built-in synthetic world, end to end.

synth -> devkit load -> adapter summary + overviews -> frames (the DOGM filter over every sweep,
kept at keyframes) + a DOGM GIF of one scene -> LSS train + infer (the S channel) -> shards -> the predictor
and its baselines
-> evaluation tables and figures. Every step reuses what a previous run completed (the world if
its seed and config match, complete frames/shard scenes, finished trainings), so a second run
only redoes what is missing. ``--small`` shrinks every step to seconds, for the tests.
"""

from __future__ import annotations

import argparse
import json
import os
import time

#: The demo's LSS run: light enough for 2 CPU cores (64 x 176 images, a 100 m grid at 1 m).
LSS_DEMO = {
    "image_h": 64,
    "image_w": 176,
    "bev_rows": 100,
    "bev_cols": 100,
    "bev_resolution_m": 1.0,
    "pos_weight": 10.0,
    "lr": 2e-3,
    "bev_channels": 32,
    "threads": 2,
}
#: The baselines at demo size (the defaults are the papers' sizes: 6.9 M and 25 M parameters).
BASELINES_DEMO = {
    "prednet": ["--set", "baseline.layer_channels=[16,32,64]"],
    "predrnn": ["--set", "baseline.hidden=32", "--set", "baseline.layers=2"],
}
BASELINES_TINY = {
    "prednet": ["--set", "baseline.layer_channels=[4,8,8]"],
    "predrnn": ["--set", "baseline.hidden=8", "--set", "baseline.layers=1"],
}
TINY_NETWORK = [
    "--set",
    "network.encoder_channels=[8,8,8,16]",
    "--set",
    "network.hidden=16",
    "--set",
    "network.lstm_layers=1",
    "--set",
    "network.gru_layers=1",
    "--set",
    "network.head_channels=[8,8,8]",
    "--set",
    "network.latent_dim=4",
    "--set",
    "network.future_encoder_channels=[4,4,8,8]",
]


def _world(args: argparse.Namespace, world: str):
    from dogmflow.datasets.synthetic import SynthConfig, generate_world

    cfg = SynthConfig.small() if args.small else SynthConfig()
    wanted = {"seed": args.seed, "scenes": args.scenes, "config": json.loads(json.dumps(cfg.to_dict()))}
    config_path = os.path.join(world, "synth_config.json")
    if os.path.exists(config_path):
        with open(config_path) as f:
            if json.load(f) == wanted:
                print(f"[1/9] reusing the synthetic world in {world} (same seed and config)")
                return cfg
    print(f"[1/9] generating {args.scenes} synthetic scenes (seed {args.seed}) into {world}")
    summary = generate_world(world, n_scenes=args.scenes, seed=args.seed, cfg=cfg, workers=args.workers)
    print(
        f"      {summary.seconds:.1f} s, {summary.bytes_on_disk / 1e6:.1f} MB on disk; "
        f"splits {summary.splits}"
    )
    return cfg


def keyframe_gif(frames_dir: str, scene: str, path: str) -> str:
    """A GIF of a frames scene's keyframe DOGMs (2 Hz), drawn as everywhere in dogmflow."""
    import numpy as np

    from dogmflow.dogm_filter.config import DogmConfig
    from dogmflow.dogm_filter.render import draw_dogm, write_gif
    from dogmflow.pipeline.frames import load_frames_scene, load_keyframe_grids

    doc = load_frames_scene(frames_dir, scene)
    grid = DogmConfig.from_dict(doc["dogm_config"]).grid
    pictures = []
    t0_us = doc["keyframes"][0]["timestamp_us"]
    for k, kf in enumerate(doc["keyframes"]):
        g = load_keyframe_grids(frames_dir, scene, k, names=("P", "V"))
        pictures.append(
            draw_dogm(
                g["P"].astype(np.float32),
                g["V"].astype(np.float32),
                grid,
                title=f"{scene} keyframe {k}  t={(kf['timestamp_us'] - t0_us) / 1e6:.1f} s",
            )
        )
    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_gif(path, pictures, fps=2.0)
    return path


def run_demo(args: argparse.Namespace) -> int:
    from nuscenes.nuscenes import NuScenes

    from dogmflow.pipeline.cli import _inspect, _open_adapter, main

    start = time.perf_counter()
    marks: dict[str, float] = {}

    def mark(step: str) -> None:
        marks[step] = time.perf_counter()

    world = os.path.join(args.out, "world")
    cfg = _world(args, world)
    mark("world")
    print(
        "[2/9] loading it back with the official nuscenes-devkit: "
        f"NuScenes(version={cfg.version!r}, dataroot=...)"
    )
    nusc = NuScenes(version=cfg.version, dataroot=world, verbose=False)
    print(
        "      "
        + ", ".join(
            f"{len(getattr(nusc, t))} {t}"
            for t in ("scene", "sample", "sample_data", "sample_annotation", "instance", "ego_pose")
        )
    )

    print("[3/9] reading every scene through dogmflow's nuScenes adapter")
    adapter = _open_adapter("nuscenes", world, cfg.version)
    rows, failures = [], []
    for split in adapter.splits():
        r, f = _inspect(adapter, split, os.path.join(args.out, "pictures"))
        rows, failures = rows + r, failures + f
    for r in rows:
        print(f"overview picture: {r['overview']}")
    mark("inspect")

    frames, store = os.path.join(args.out, "frames"), os.path.join(args.out, "store.zarr")
    workers = ["--workers", str(args.workers)]
    light = (
        ["--extent", "40", "--resolution", "0.2", "--particles", "60000", "--births", "6000"]
        if args.small
        else []
    )
    print(
        f"[4/9] frames stage: the DOGM filter over every sweep of every scene (1000 x 1000 cells at 0.1 m, "
        f"10^6 particles), kept at keyframes -> {frames}"
    )
    code = main(["frames", "--dataroot", world, "--version", cfg.version, "--out", frames] + workers + light)
    mark("frames")
    first = adapter.scene_names(adapter.splits()[0])[0]
    if not code:
        gif = keyframe_gif(frames, first, os.path.join(args.out, "dogm", f"{first}.gif"))
        print(
            f"[5/9] DOGM GIF of {first}'s keyframes: {gif}  (R = "
            "unknown, G = dynamic, B = static, black = free; "
            "arrows: 0.5 s of velocity; `dogmflow dogm` draws every sweep)"
        )

    lss_run = os.path.join(args.out, "lss")
    print(
        "[6/9] LSS camera -> BEV vehicle segmentation fused with the "
        f"DOGM: train, then S for every keyframe -> {lss_run}"
    )
    lss_cfg = dict(
        LSS_DEMO,
        **({"encoder": "tiny", "image_h": 32, "image_w": 96, "bev_channels": 8} if args.small else {}),
    )
    os.makedirs(lss_run, exist_ok=True)
    with open(os.path.join(lss_run, "demo_lss.json"), "w") as f:
        json.dump(lss_cfg, f)
    lss_steps = "4" if args.small else str(args.lss_steps)
    code = code or main(
        [
            "train-lss",
            "--frames",
            frames,
            "--out",
            lss_run,
            "--config",
            os.path.join(lss_run, "demo_lss.json"),
            "--steps",
            lss_steps,
            "--val-every",
            lss_steps,
            "--resume",
        ]
    )
    code = code or main(["infer-lss", lss_run, "--frames", frames, "--threads", "2"])
    mark("lss")

    print(f"[7/9] shards (S from the LSS output) -> {store}")
    if not code:
        from dogmflow.pipeline.shards import store_config_changes
        from dogmflow.pipeline.stages import frames_scenes, shards_config

        stale = store_config_changes(store, shards_config(frames, frames_scenes(frames), "centroid"))
        code = main(
            ["shards", "--frames", frames, "--out", store] + workers + (["--rebuild"] if stale else [])
        )
    mark("shards")

    runs = os.path.join(args.out, "runs")
    steps = "2" if args.small else str(args.steps)
    common = [
        "--store",
        store,
        "--batch-size",
        "2",
        "--workers",
        "1",
        "--resume",
        "--set",
        "train.image_every=20",
        "--set",
        "train.checkpoint_every=0",
    ]
    trainings = [("dogmflow", ["--max-steps", steps, "--lr", "1e-3"] + (TINY_NETWORK if args.small else []))]
    if args.baselines:
        base_steps = "2" if args.small else str(args.baseline_steps)
        sizes = BASELINES_TINY if args.small else BASELINES_DEMO
        trainings += [
            ("prednet", ["--arch", "prednet", "--max-steps", base_steps, "--lr", "1e-3"] + sizes["prednet"]),
            (
                "predrnn4",
                ["--arch", "predrnn", "--channels", "4", "--max-steps", base_steps, "--lr", "1e-3"]
                + sizes["predrnn"],
            ),
            (
                "predrnn6",
                ["--arch", "predrnn", "--channels", "6", "--max-steps", base_steps, "--lr", "1e-3"]
                + sizes["predrnn"],
            ),
        ]
    print(
        f"[8/9] training the predictor ({steps} steps"
        f"{', and the PredNet / PredRNN baselines' if args.baselines else ''}) -> {runs}"
    )
    for name, extra in trainings:
        code = code or main(["train", "--out", os.path.join(runs, name), "--epochs", "1000"] + common + extra)
    mark("train")

    evaluation = os.path.join(args.out, "evaluation")
    print(f"[9/9] evaluation on the validation split, tables and figures -> {evaluation}")
    checkpoints = [os.path.join(runs, name) for name, _ in trainings]
    code = code or main(
        ["evaluate", *checkpoints, "--store", store, "--out", evaluation, "--samples", "2"]
        + (["--max-batches", "2"] if args.small else [])
    )
    mark("evaluate")

    previous, timing = start, {}
    for step, t in marks.items():
        timing[step] = round(t - previous, 1)
        previous = t
    total = time.perf_counter() - start
    with open(os.path.join(args.out, "demo_timing.json"), "w") as f:
        json.dump(
            {
                "seconds": timing,
                "total_s": round(total, 1),
                "args": {k: v for k, v in vars(args).items() if k != "func"},
            },
            f,
            indent=1,
        )
    print("step times (s): " + ", ".join(f"{k} {v}" for k, v in timing.items()))
    print(f"tables: {os.path.join(evaluation, 'tables.md')}; figures: {os.path.join(evaluation, 'figures')}")
    print(f"demo done in {total:.1f} s")
    return 1 if failures or code else 0


def add_demo_command(sub) -> None:
    p = sub.add_parser("demo", help="the README's demo: the whole pipeline on the built-in synthetic world")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--scenes", type=int, default=4, help="20 s scenes (the last fifth are validation)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--lss-steps", type=int, default=300, help="LSS training steps")
    p.add_argument("--steps", type=int, default=40, help="predictor training steps (batch 2)")
    p.add_argument("--baseline-steps", type=int, default=15, help="training steps of each baseline")
    p.add_argument(
        "--no-baselines", dest="baselines", action="store_false", help="train and evaluate the predictor only"
    )
    p.add_argument("--small", action="store_true", help="a light world and tiny networks, for tests")
    p.set_defaults(func=run_demo)

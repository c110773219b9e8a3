"""``dogmflow run`` (every stage on the user's dataset) and ``dogmflow demo`` (the same on the
synthetic world): :mod:`pipeline.orchestrate`, :mod:`pipeline.demo`."""

from __future__ import annotations

import argparse

from dogmflow.datasets import settings

from .argtypes import nonnegative_int, positive_int


def cmd_run(args: argparse.Namespace) -> int:
    from ..orchestrate import run_pipeline
    from ..run_config import RunConfig

    overrides = settings.parse_sets(args.set)
    if args.workers is not None:
        overrides.update({"frames.workers": args.workers, "shards.workers": args.workers})
    cfg = RunConfig.load(args.config, overrides)
    result = run_pipeline(
        args.dataroot, args.version, args.out, cfg, args.dataset, progress=not args.no_progress
    )
    for name, why in result.failed.items():
        print(f"FAILED {name}: {why}")
    print("step times (s): " + ", ".join(f"{k} {v}" for k, v in result.seconds.items()))
    print(f"run: metrics {result.metrics}; report {args.out}/run_report.json")
    return 0 if result.ok else 1


def cmd_demo(args: argparse.Namespace) -> int:
    from ..demo import demo_config, run_demo

    cfg = demo_config(
        args.small,
        workers=args.workers,
        lss_steps=args.lss_steps,
        steps=args.steps,
        baseline_steps=args.baseline_steps,
        baselines=args.baselines,
        overrides=settings.parse_sets(args.set),
    )
    return run_demo(args.out, scenes=args.scenes, seed=args.seed, cfg=cfg, small=args.small)


def add_commands(sub) -> None:
    p = sub.add_parser(
        "run",
        help="every stage on your dataset: frames, LSS train + infer, shards, train, evaluate (resumable)",
    )
    p.add_argument("--dataroot", required=True, help="as nuscenes-devkit takes it")
    p.add_argument(
        "--version", required=True, help="table folder, e.g. v1.0-mini, v1.0-trainval, v1.01-train"
    )
    p.add_argument("--dataset", choices=("nuscenes", "lyft"), default="nuscenes")
    p.add_argument(
        "--out", required=True, help="output folder (frames/, lss/, store.zarr, runs/, evaluation/)"
    )
    p.add_argument(
        "--config", default="paper", help="a named config of configs/ (paper, demo, tiny) or a JSON file"
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="SECTION.KEY=VALUE",
        help="override one setting, e.g. --set dogm.n_particles=200000 --set model.train.lr=1e-3",
    )
    p.add_argument("--workers", type=positive_int, help="worker processes of frames and shards")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("demo", help="the README's demo: the whole pipeline on the built-in synthetic world")
    p.add_argument("--out", default="runs/demo")
    p.add_argument(
        "--scenes", type=positive_int, default=4, help="20 s scenes (the last fifth are validation)"
    )
    p.add_argument("--seed", type=nonnegative_int, default=0)
    p.add_argument("--workers", type=positive_int, help="worker processes (default: the config's, 2)")
    p.add_argument("--lss-steps", type=positive_int, help="LSS training steps (default: the config's, 300)")
    p.add_argument("--steps", type=positive_int, help="predictor training steps (default: the config's, 40)")
    p.add_argument("--baseline-steps", type=positive_int, help="steps of each baseline (default: 15)")
    p.add_argument(
        "--no-baselines", dest="baselines", action="store_false", help="train and evaluate the predictor only"
    )
    p.add_argument(
        "--small", action="store_true", help="configs/tiny.json: a light world and tiny networks, for tests"
    )
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one setting")
    p.set_defaults(func=cmd_demo)

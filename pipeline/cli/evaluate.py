"""``dogmflow evaluate``, ``dogmflow ablate`` and ``dogmflow curves``: the paper's tables and figures,
and training curves."""

from __future__ import annotations

import argparse

from .argtypes import nonnegative_int, positive_float, positive_int
from .model import NO_VERIFY_HELP

ALLOW_GT_S = "score a store whose S is the ground-truth vehicle raster (its s_source gt or mixed)"


def cmd_curves(args: argparse.Namespace) -> int:
    from dogmflow.model.curves import plot_curves

    runs = {}
    for item in args.run:
        label, sep, run_dir = item.partition("=")
        if not sep or not label or not run_dir:
            raise ValueError(f"--run wants LABEL=RUN_DIR, got {item!r}")
        runs[label] = run_dir
    print(f"curves: {plot_curves(runs, args.out, args.title)}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from dogmflow.model.tables import all_tables

    from ..stages.evaluate import run_evaluate

    report = run_evaluate(
        args.checkpoint,
        args.store,
        args.out,
        split=args.split,
        batch_size=args.batch_size,
        samples=args.samples,
        max_batches=args.max_batches,
        persistence=not args.no_persistence,
        figures=not args.no_figures,
        threads=args.threads,
        workers=args.workers,
        progress=not args.no_progress,
        allow_gt_s=args.allow_gt_s,
        verify=not args.no_verify,
        veh_threshold=args.veh_threshold,
    ).summary
    for table in all_tables(report).values():
        print(table.markdown())
    for name, path in report["files"].items():
        print(f"{name}: {path}")
    for path in report["figures"]:
        print(f"figure: {path}")
    return 0


def cmd_ablate(args: argparse.Namespace) -> int:
    import torch

    from dogmflow.model.ablate import ablate

    from .model import forecast_config

    if args.threads:
        torch.set_num_threads(args.threads)
    result = ablate(
        args.store,
        args.out,
        forecast_config(args),
        rows=args.rows,
        split=args.split,
        batch_size=args.eval_batch_size,
        max_batches=args.max_batches,
        progress=not args.no_progress,
        allow_gt_s=args.allow_gt_s,
    )
    print(result["table"].markdown())
    skipped = [k for k, v in result["rows"].items() if not v["trained"]]
    if skipped:
        print(f"already finished, not retrained: {', '.join(skipped)}")
    for name, path in result["files"].items():
        print(f"{name}: {path}")
    return 0


def add_commands(sub) -> None:
    from dogmflow.model.config import ABLATIONS

    p = sub.add_parser(
        "evaluate", help="the paper's Tables I and II (+ per tau, beyond the paper) and its figures"
    )
    p.add_argument(
        "checkpoint", nargs="+", help="run folders or checkpoint folders (any of dogmflow, prednet, predrnn)"
    )
    p.add_argument("--store", required=True, help="STORE.zarr")
    p.add_argument("--out", required=True, help="folder for metrics.json, tables.md, table_*.csv, figures/")
    p.add_argument("--split", default="val")
    p.add_argument(
        "--samples",
        type=nonnegative_int,
        default=0,
        help="K >= 2: score the diversity of K sampled futures (Ours)",
    )
    p.add_argument("--batch-size", type=positive_int, default=2)
    p.add_argument("--max-batches", type=positive_int, help="stop after this many batches")
    p.add_argument("--workers", type=nonnegative_int, default=0, help="DataLoader workers")
    p.add_argument("--threads", type=positive_int, help="torch CPU threads")
    p.add_argument(
        "--no-persistence", action="store_true", help="leave out the persistence and ground-truth rows"
    )
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--allow-gt-s", action="store_true", help=ALLOW_GT_S)
    p.add_argument("--no-verify", action="store_true", help=NO_VERIFY_HELP)
    p.add_argument(
        "--veh-threshold",
        type=float,
        metavar="T",
        help="also score every network with P^veh binarised at T (rows '<network>, P^veh > T'), as "
        "thresholded persistence binarises S at 0.5",
    )
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("ablate", help="train and evaluate the decoder configurations of Table III")
    p.add_argument("--store", required=True)
    p.add_argument("--out", required=True, help="one run folder per row, and table_3.md / .csv")
    p.add_argument("--rows", nargs="+", choices=list(ABLATIONS), help=f"default all: {' '.join(ABLATIONS)}")
    p.add_argument("--config", help="a saved config.json, or a run config (configs/) whose 'model' is used")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override any setting (repeatable)")
    p.add_argument("--epochs", type=positive_int)
    p.add_argument("--batch-size", type=positive_int, help="training batch")
    p.add_argument("--max-steps", type=positive_int)
    p.add_argument("--lr", type=positive_float)
    p.add_argument("--workers", type=nonnegative_int)
    p.add_argument("--seed", type=nonnegative_int)
    p.add_argument("--split", default="val", help="evaluation split")
    p.add_argument("--eval-batch-size", type=positive_int, default=2)
    p.add_argument("--max-batches", type=positive_int, help="evaluation batches per row")
    p.add_argument("--threads", type=positive_int, help="torch CPU threads")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--allow-gt-s", action="store_true", help=ALLOW_GT_S)
    p.set_defaults(func=cmd_ablate)

    p = sub.add_parser("curves", help="training curves of runs (their TensorBoard scalars) in one PNG")
    p.add_argument("--run", action="append", required=True, metavar="LABEL=RUN_DIR", help="repeatable")
    p.add_argument("--out", required=True, help="the PNG")
    p.add_argument("--title", default="")
    p.set_defaults(func=cmd_curves)

"""``dogmflow evaluate`` and ``dogmflow ablate``: the paper's tables and figures."""

from __future__ import annotations

import argparse
import os


def cmd_evaluate(args: argparse.Namespace) -> int:
    import torch

    from dogmflow.model.evaluate import all_tables, evaluate

    if args.threads:
        torch.set_num_threads(args.threads)
    report = evaluate(
        args.checkpoint,
        args.store,
        args.out,
        split=args.split,
        batch_size=args.batch_size,
        samples=args.samples,
        max_batches=args.max_batches,
        persistence=not args.no_persistence,
        progress=not args.no_progress,
        workers=args.workers,
    )
    for table in all_tables(report).values():
        print(table.markdown())
    for name, path in report["files"].items():
        print(f"{name}: {path}")
    if not args.no_figures:
        from dogmflow.model.figures import draw_figures

        for path in draw_figures(report, os.path.join(args.out, "figures")):
            print(f"figure: {path}")
    return 0


def cmd_ablate(args: argparse.Namespace) -> int:
    import torch

    from dogmflow.model.ablate import ablate
    from dogmflow.pipeline.model_cli import forecast_config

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
    )
    print(result["table"].markdown())
    skipped = [k for k, v in result["rows"].items() if not v["trained"]]
    if skipped:
        print(f"already finished, not retrained: {', '.join(skipped)}")
    for name, path in result["files"].items():
        print(f"{name}: {path}")
    return 0


def add_eval_commands(sub) -> None:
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
        "--samples", type=int, default=0, help="K >= 2: score the diversity of K sampled futures (Ours)"
    )
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--max-batches", type=int, help="stop after this many batches")
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument(
        "--no-persistence", action="store_true", help="leave out the persistence and ground-truth rows"
    )
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("ablate", help="train and evaluate the decoder configurations of Table III")
    p.add_argument("--store", required=True)
    p.add_argument("--out", required=True, help="one run folder per row, and table_3.md / .csv")
    p.add_argument("--rows", nargs="+", choices=list(ABLATIONS), help=f"default all: {' '.join(ABLATIONS)}")
    p.add_argument("--config", help="a saved config.json to start from")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override any setting (repeatable)")
    p.add_argument("--epochs", type=int)
    p.add_argument("--batch-size", type=int, help="training batch")
    p.add_argument("--max-steps", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--workers", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--split", default="val", help="evaluation split")
    p.add_argument("--eval-batch-size", type=int, default=2)
    p.add_argument("--max-batches", type=int, help="evaluation batches per row")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_ablate)

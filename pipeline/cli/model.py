"""``dogmflow train``, ``predict`` and ``model-summary``: the forecasting network's commands (the
stages: :mod:`pipeline.stages.train`, :mod:`pipeline.stages.evaluate`)."""

from __future__ import annotations

import argparse
import os
import sys

from dogmflow.datasets import settings

from .argtypes import nonnegative_int, positive_float, positive_int
from .config_args import config_doc


def forecast_config(args: argparse.Namespace):
    """The config: defaults < ``--config`` (a saved config.json, or a run config's ``model``) <
    the flags < ``--set k=v`` (keys with or without the ``model.`` prefix)."""
    from dogmflow.model.config import ForecastConfig

    doc, where = config_doc(args, "model")
    cfg = ForecastConfig.from_dict(doc, where)
    overrides = {}
    if getattr(args, "arch", None):
        overrides["arch"] = args.arch
    if getattr(args, "channels", None):
        overrides["baseline.frame_channels"] = args.channels
    for flag, key in (
        ("epochs", "train.epochs"),
        ("batch_size", "train.batch_size"),
        ("lr", "train.lr"),
        ("max_steps", "train.max_steps"),
        ("workers", "train.workers"),
        ("seed", "train.seed"),
    ):
        if getattr(args, flag, None) is not None:
            overrides[key] = getattr(args, flag)
    overrides.update(settings.strip_prefix(settings.parse_sets(getattr(args, "set", None)), "model"))
    return cfg.with_overrides(overrides)


def cmd_train(args: argparse.Namespace) -> int:
    from dogmflow.model.train import NonFiniteLoss

    from ..stages.train import run_train

    cfg = forecast_config(args)
    try:
        result = run_train(
            cfg,
            args.store,
            args.out,
            resume=args.resume,
            progress=not args.no_progress,
            verify=not args.no_verify,
        ).summary
    except NonFiniteLoss as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 3
    if result["val_metrics"]:
        m = result["val_metrics"]["metrics"].get("metrics", {})
        figures = {k: m[k]["mean"] for k in ("veh/soft_iou", "veh/soft_recall", "flow/epe") if k in m}
        print(
            "validation: "
            + ", ".join(f"{k} {v:.4f}" if v is not None else f"{k} n/a" for k, v in figures.items())
        )
    print(
        f"trained {cfg.arch} for {result['steps']} steps in {result['seconds']:.1f} s; last loss "
        f"{result['last_terms'].get('total', float('nan')):.4f}; checkpoint {result['checkpoint']}; "
        f"TensorBoard: tensorboard --logdir {os.path.join(args.out, 'tb')}"
    )
    return 0


def cmd_predict(args: argparse.Namespace) -> int:
    from ..stages.evaluate import run_predict

    written = run_predict(
        args.checkpoint,
        args.store,
        args.out,
        split=args.split,
        scene=args.scene,
        index=args.index,
        samples=args.samples,
    )
    for path in written:
        print(path)
    return 0


def cmd_model_summary(args: argparse.Namespace) -> int:
    from dogmflow.model.checkpoint import load_config
    from dogmflow.model.registry import build_model, count_parameters

    cfg = load_config(args.checkpoint) if args.checkpoint else forecast_config(args)
    rows = count_parameters(build_model(cfg.resolve()))
    width = max(len(k) for k in rows)
    print(f"{cfg.arch}: parameters per module")
    for name, n in rows.items():
        print(f"  {name:<{width}}  {n:>11,}  ({n / 1e6:.3f} M)")
    if cfg.arch == "dogmflow":
        print(f"  paper: 9.4 M; this configuration: {100 * (rows['total'] / 9.4e6 - 1):+.1f} %")
    return 0


NO_VERIFY_HELP = (
    "use the store without reading every chunk first (by default a store that fails verify is refused)"
)


def _model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--arch", choices=("dogmflow", "prednet", "predrnn"), help="network (default dogmflow)")
    p.add_argument(
        "--channels", type=int, choices=(4, 6), help="PredRNN frame channels: 4, or 6 (velocity in, flow out)"
    )
    p.add_argument(
        "--config", help="a saved config.json to start from, or a run config (configs/) whose 'model' is used"
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override any setting, e.g. --set network.ogm=false --set loss.flow=50 (repeatable)",
    )


def add_commands(sub) -> None:
    p = sub.add_parser(
        "train", help="train the forecaster (or a baseline) on a sample store; DDP under torchrun"
    )
    p.add_argument("--store", required=True, help="STORE.zarr (train and val splits)")
    p.add_argument("--out", required=True, help="run folder: config, checkpoints, TensorBoard, metrics")
    _model_args(p)
    p.add_argument("--epochs", type=positive_int, help="default 20 (paper)")
    p.add_argument("--batch-size", type=positive_int, help="global batch, default 18 (paper)")
    p.add_argument("--lr", type=positive_float, help="default 3e-4 (paper)")
    p.add_argument("--max-steps", type=positive_int, help="stop after this many steps")
    p.add_argument("--workers", type=nonnegative_int, help="DataLoader workers per process (default 2)")
    p.add_argument("--seed", type=nonnegative_int, help="default 0")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's latest checkpoint")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-verify", action="store_true", help=NO_VERIFY_HELP)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("predict", help="predicted grids of one sample, and a Fig. 5-like panel (PNG + GIF)")
    p.add_argument("checkpoint", help="run folder or checkpoint folder")
    p.add_argument("--store", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--split", default="val")
    p.add_argument(
        "--scene", help="a scene of the split (--index then counts within it; default its middle sample)"
    )
    p.add_argument("--index", type=nonnegative_int, help="sample index in the split (or in --scene)")
    p.add_argument(
        "--samples", type=nonnegative_int, default=0, help="also draw K futures from the present distribution"
    )
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("model-summary", help="parameters per module of a configuration or checkpoint")
    p.add_argument("--checkpoint", help="read the config of this run/checkpoint")
    _model_args(p)
    p.set_defaults(func=cmd_model_summary)

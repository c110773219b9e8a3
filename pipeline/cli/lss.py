"""Commands of the LSS stage: ``train-lss`` and ``infer-lss`` (the stage: :mod:`pipeline.stages.lss`)."""

from __future__ import annotations

import argparse
import sys

from .argtypes import image_size, nonnegative_int, positive_float, positive_int
from .config_args import add_config_args, stage_config


def lss_config(args: argparse.Namespace):
    """The LSS config: defaults < ``--config`` < the flags < ``--set``."""
    from dogmflow.lss_seg.config import LssConfig

    def flags(_base) -> dict:
        changes = {
            "steps": args.steps,
            "batch_size": args.batch_size,
            "lr": args.lr,
            "seed": args.seed,
            "val_every": args.val_every,
            "encoder": args.encoder,
            "encoder_weights": args.encoder_weights,
            "threads": args.threads,
            "bev_channels": args.bev_channels,
        }
        if args.image_size:
            h, w = args.image_size
            changes.update(
                image_h=h,
                image_w=w,
                test_resize=w / 1600.0,
                aug_resize=(0.88 * w / 1600.0, 1.02 * w / 1600.0),
            )
        if args.no_dogm:
            changes["use_dogm"] = False
        return {k: v for k, v in changes.items() if v is not None}

    return stage_config(args, "lss", LssConfig, flags, ignore=("bev_grid",))


def cmd_train_lss(args: argparse.Namespace) -> int:
    from ..stages.lss import run_lss_train

    summary = run_lss_train(
        args.frames,
        args.out,
        lss_config(args),
        resume=args.resume,
        train_split=args.train_split,
        val_split=args.val_split,
        val_stride=args.val_stride,
        progress=not args.no_progress,
    ).summary
    for scene, why in summary["skipped"].items():
        print(f"SKIPPED {scene}: {why}", file=sys.stderr)
    print(
        f"train-lss: {summary['n_train']} train keyframes, {summary['n_val']} val; "
        f"{'fused with DOGM' if summary['use_dogm'] else 'cameras only'}; "
        f"{summary['steps']} steps in {summary['seconds']:.0f} s; val IoU {summary['final_iou']} "
        f"(best {summary['best_iou']}); checkpoint {summary['checkpoint']}; best "
        f"{summary['best_checkpoint'] or 'none (no validation)'}"
    )
    return 0


def cmd_infer_lss(args: argparse.Namespace) -> int:
    from dogmflow.datasets.grid import GridSpec

    from ..stages.lss import run_lss_infer

    report = run_lss_infer(
        args.checkpoint,
        args.frames,
        scenes=args.scenes,
        rebuild=args.rebuild,
        threads=args.threads,
        progress=not args.no_progress,
    )
    for scene, n in report.summary["written"].items():
        print(f"infer-lss: {scene}: {n} keyframes written")
    for scene, why in report.failed.items():
        print(f"FAILED {scene}: {why}", file=sys.stderr)
    grid = GridSpec.from_dict(report.summary["grid"])
    print(
        f"infer-lss: {len(report.done)} scenes done, {len(report.skipped)} already complete, "
        f"{len(report.failed)} failed; S grid {grid.rows}x{grid.cols} @ {grid.resolution} m -> {args.frames}"
    )
    return 0 if report.ok else 1


def add_commands(sub) -> None:
    """Register ``train-lss`` and ``infer-lss``."""
    p = sub.add_parser(
        "train-lss", help="train the LSS camera->BEV vehicle segmentation fused with DOGM states"
    )
    p.add_argument(
        "--frames", required=True, help="FRAMES store (dogmflow frames); cameras come from its dataroot"
    )
    p.add_argument("--out", required=True, help="run folder: checkpoints/, tb/ (TensorBoard), summary.json")
    add_config_args(p, "lss", "LssConfig")
    p.add_argument("--steps", type=positive_int, help="optimiser steps (default 2000)")
    p.add_argument("--batch-size", type=positive_int)
    p.add_argument("--lr", type=positive_float)
    p.add_argument("--seed", type=nonnegative_int)
    p.add_argument("--val-every", type=positive_int, help="steps between validations + checkpoints")
    p.add_argument("--val-stride", type=positive_int, default=1, help="validate on every n-th val keyframe")
    p.add_argument(
        "--image-size", type=image_size, help="network input HxW, e.g. 128x352 (default) or 64x176"
    )
    p.add_argument("--encoder", choices=("efficientnet-b0", "tiny"))
    p.add_argument(
        "--encoder-weights", help="local EfficientNet-B0 weights (.safetensors or a weights_only state dict)"
    )
    p.add_argument("--bev-channels", type=positive_int)
    p.add_argument("--threads", type=positive_int, help="torch threads (default 1)")
    p.add_argument("--no-dogm", action="store_true", help="ablation: cameras only, as the original LSS")
    p.add_argument("--train-split", default="train")
    p.add_argument("--val-split", default="val")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's latest checkpoint")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_train_lss)

    p = sub.add_parser(
        "infer-lss", help="write the LSS S channel of every keyframe into a frames store (resumable)"
    )
    p.add_argument("checkpoint", help="checkpoint folder (step_*) or run folder (its latest)")
    p.add_argument("--frames", required=True)
    p.add_argument("--scenes", nargs="*", help="only these scenes")
    p.add_argument("--rebuild", action="store_true", help="redo scenes and keyframes already written")
    p.add_argument("--threads", type=positive_int, default=1)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_infer_lss)

"""The LSS stage's commands: ``dogmflow train-lss`` and ``dogmflow infer-lss``, and the S files
they leave in the frames store.

Per frames scene, ``infer-lss`` adds (the existing files stay untouched):

    lss_<k>.npz    S <float16: H, W> vehicle probability on the LSS BEV grid, ego frame of keyframe k
    lss.json       the S GridSpec, the checkpoint, its config and ``complete`` (true once every
                   keyframe is written; a scene without it, or made by another checkpoint, is redone)

Each file is written under a temporary name and renamed, so an interrupted run keeps every
keyframe it finished and the next run skips them.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

import numpy as np

from dogmflow.datasets.errors import DatasetError

log = logging.getLogger(__name__)
LSS_JSON = "lss.json"


def lss_path(frames_dir: str, scene: str, k: int) -> str:
    return os.path.join(frames_dir, scene, f"lss_{k:03d}.npz")


def lss_scene_status(frames_dir: str, scene: str) -> dict | None:
    """``lss.json`` of a scene whose S is complete, else None."""
    path = os.path.join(frames_dir, scene, LSS_JSON)
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        doc = json.load(f)
    return doc if doc.get("complete") else None


def load_lss_s(frames_dir: str, scene: str, k: int) -> np.ndarray:
    """<np.float32: H, W> S of keyframe k (on the grid of the scene's ``lss.json``)."""
    with np.load(lss_path(frames_dir, scene, k)) as z:
        return z["S"].astype(np.float32)


def describe_s_source(frames_dir: str, scenes: list[str]) -> str | dict:
    """What the S channel of a store built from ``frames_dir`` comes from (``s_source`` in its config)."""
    status = {s: lss_scene_status(frames_dir, s) for s in scenes}
    lss = {s: d for s, d in status.items() if d}
    if not lss:
        return "ground-truth vehicle raster (no LSS output in the frames store: run dogmflow infer-lss)"
    checkpoints = sorted({d["checkpoint"] for d in lss.values()})
    if len(lss) == len(scenes):
        return {"source": "lss", "checkpoints": checkpoints, "grid": next(iter(lss.values()))["grid"]}
    return {
        "source": "mixed",
        "lss_scenes": sorted(lss),
        "ground_truth_scenes": sorted(set(scenes) - set(lss)),
        "checkpoints": checkpoints,
    }


def _write_json(path: str, doc: dict) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(tmp, path)


def frame_records(
    frames_dir: str, split: str | None = None, scenes: list[str] | None = None
) -> tuple[dict, dict]:
    """KeyframeRecords of the complete frames scenes (of ``split`` / named ``scenes``).

    Camera records come from the dataset adapter named in ``frames_config.json``, matched to
    the keyframes by token. A scene that cannot be read is reported and skipped.

    :return: ({scene: [KeyframeRecord]}, {scene: error message} of the skipped ones).
    """
    from dogmflow.dogm_filter.config import DogmConfig
    from dogmflow.lss_seg.data import KeyframeRecord

    from .frames import load_frames_scene
    from .stages import _adapter, frames_scenes

    cfg_path = os.path.join(frames_dir, "frames_config.json")
    if not os.path.isfile(cfg_path):
        raise FileNotFoundError(f"{cfg_path} not found: is {frames_dir} a frames store (dogmflow frames)?")
    with open(cfg_path) as f:
        fc = json.load(f)
    adapter = _adapter(fc["dataset"], fc["dataroot"], fc["version"])
    out, failed = {}, {}
    for scene, head in frames_scenes(frames_dir).items():
        if (split and head["split"] != split) or (scenes and scene not in scenes):
            continue
        try:
            doc = load_frames_scene(frames_dir, scene)
            dogm_grid = DogmConfig.from_dict(doc["dogm_config"]).grid
            frames = {fr.token: fr for fr in adapter.load_scene(scene).keyframes}
            recs = []
            for kf in doc["keyframes"]:
                fr = frames.get(kf["token"])
                if fr is None:
                    raise DatasetError(
                        f"scene {scene}: keyframe {kf['index']} token "
                        f"{kf['token']} is not in {fc['dataroot']}"
                    )
                recs.append(
                    KeyframeRecord(
                        scene=scene,
                        index=kf["index"],
                        token=kf["token"],
                        global_from_ego=kf["global_from_ego"],
                        cameras=dict(fr.cameras),
                        grids_path=os.path.join(frames_dir, scene, f"kf_{kf['index']:03d}.npz"),
                        dogm_grid=dogm_grid,
                    )
                )
            out[scene] = recs
        except (DatasetError, OSError, KeyError, ValueError) as exc:
            failed[scene] = str(exc)
            log.error("skipping scene %s: %s", scene, exc)
    return out, failed


def _config_from_args(args: argparse.Namespace):
    from dogmflow.lss_seg.config import LssConfig

    cfg = LssConfig()
    if args.config:
        with open(args.config) as f:
            cfg = LssConfig.from_dict({**cfg.to_dict(), **json.load(f)})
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
        h, w = (int(v) for v in args.image_size.lower().split("x"))
        changes.update(
            image_h=h, image_w=w, test_resize=w / 1600.0, aug_resize=(0.88 * w / 1600.0, 1.02 * w / 1600.0)
        )
    if args.no_dogm:
        changes["use_dogm"] = False
    return cfg.updated(**changes)


def cmd_train_lss(args: argparse.Namespace) -> int:
    from dogmflow.lss_seg.data import KeyframeDataset
    from dogmflow.lss_seg.train import train

    cfg = _config_from_args(args)
    if args.resume and os.path.isfile(os.path.join(args.out, "config.json")):
        from dogmflow.lss_seg.config import LssConfig

        with open(os.path.join(args.out, "config.json")) as f:
            saved = LssConfig.from_dict(json.load(f))
        cfg = saved.updated(steps=args.steps)  # a resumed run keeps its config; only --steps may grow
    train_recs, failed = frame_records(args.frames, split=args.train_split)
    val_recs, failed_val = frame_records(args.frames, split=args.val_split)
    for scene, why in {**failed, **failed_val}.items():
        print(f"SKIPPED {scene}: {why}", file=sys.stderr)
    train_list = [r for recs in train_recs.values() for r in recs]
    val_list = [r for recs in val_recs.values() for r in recs][:: max(1, args.val_stride)]
    if not train_list:
        print(f"error: no training keyframes in split {args.train_split!r} of {args.frames}", file=sys.stderr)
        return 2
    print(
        f"train-lss: {len(train_list)} train keyframes ({len(train_recs)} scenes), {len(val_list)} val; "
        f"{'fused with DOGM' if cfg.use_dogm else 'cameras only'}; {cfg.steps} steps -> {args.out}"
    )
    summary = train(
        cfg,
        KeyframeDataset(train_list, cfg, train=True, seed=cfg.seed),
        KeyframeDataset(val_list, cfg, train=False),
        args.out,
        resume=args.resume,
        progress=not args.no_progress,
    )
    print(
        f"train-lss: {summary['steps']} steps in {summary['seconds']:.0f} s; val IoU {summary['final_iou']} "
        f"(best {summary['best_iou']}); checkpoint {summary['checkpoint']}"
    )
    return 0


def infer_scene(
    model,
    records: list,
    frames_dir: str,
    scene: str,
    checkpoint: str,
    rebuild: bool = False,
    progress: bool = False,
) -> int:
    """Write S for every keyframe of one scene; returns how many were computed (not skipped)."""
    from tqdm import tqdm

    from dogmflow.dogm_filter.run import save_npz
    from dogmflow.lss_seg.data import ImageCache
    from dogmflow.lss_seg.infer import predict_keyframe

    cfg = model.cfg
    head = {
        "grid": cfg.bev_grid.to_dict(),
        "checkpoint": checkpoint,
        "config": cfg.to_dict(),
        "s": "vehicle probability <float16: H, W>, ego frame of the keyframe",
        "n_keyframes": len(records),
    }
    path = os.path.join(frames_dir, scene, LSS_JSON)
    old = None
    if os.path.isfile(path):
        with open(path) as f:
            old = json.load(f)
    redo = rebuild or old is None or old.get("checkpoint") != checkpoint
    _write_json(path, {**head, "complete": False})
    cache, done = ImageCache(cfg.cache_scale), 0
    for rec in tqdm(records, desc=f"infer-lss {scene}", unit="kf", disable=not progress):
        out = lss_path(frames_dir, scene, rec.index)
        if not redo and os.path.isfile(out):
            continue
        s = predict_keyframe(model, rec, cache)
        tmp = f"{out}.tmp-{os.getpid()}.npz"
        save_npz(tmp, S=s.astype(np.float16))
        os.replace(tmp, out)
        done += 1
    _write_json(path, {**head, "complete": True})
    return done


def cmd_infer_lss(args: argparse.Namespace) -> int:
    import torch

    from dogmflow.lss_seg.train import load_checkpoint

    model, cfg, state = load_checkpoint(args.checkpoint)
    torch.set_num_threads(args.threads)
    records, failed = frame_records(args.frames, scenes=args.scenes)
    n_done = n_skipped = 0
    for scene, recs in records.items():
        status = lss_scene_status(args.frames, scene)
        if status and status["checkpoint"] == state["path"] and not args.rebuild:
            n_skipped += 1
            continue
        try:
            n = infer_scene(
                model,
                recs,
                args.frames,
                scene,
                state["path"],
                rebuild=args.rebuild,
                progress=not args.no_progress,
            )
            print(f"infer-lss: {scene}: {n} keyframes written ({len(recs) - n} already there)")
            n_done += 1
        except (DatasetError, OSError, FloatingPointError) as exc:
            failed[scene] = str(exc)
    for scene, why in failed.items():
        print(f"FAILED {scene}: {why}", file=sys.stderr)
    print(
        f"infer-lss: {n_done} scenes done, {n_skipped} already complete, {len(failed)} failed; S grid "
        f"{cfg.bev_rows}x{cfg.bev_cols} @ {cfg.bev_resolution_m} m -> {args.frames}"
    )
    return 1 if failed else 0


def add_lss_commands(sub) -> None:
    """Register ``train-lss`` and ``infer-lss`` on the CLI's subparsers."""
    p = sub.add_parser(
        "train-lss", help="train the LSS camera->BEV vehicle segmentation fused with DOGM states"
    )
    p.add_argument(
        "--frames", required=True, help="FRAMES store (dogmflow frames); cameras come from its dataroot"
    )
    p.add_argument("--out", required=True, help="run folder: checkpoints/, tb/ (TensorBoard), summary.json")
    p.add_argument("--config", help="JSON of LssConfig settings over the defaults")
    p.add_argument("--steps", type=int, help="optimiser steps (default 2000)")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--seed", type=int)
    p.add_argument("--val-every", type=int, help="steps between validations + checkpoints")
    p.add_argument("--val-stride", type=int, default=1, help="validate on every n-th val keyframe")
    p.add_argument("--image-size", help="network input HxW, e.g. 128x352 (default) or 64x176")
    p.add_argument("--encoder", choices=("efficientnet-b0", "tiny"))
    p.add_argument(
        "--encoder-weights", help="local EfficientNet-B0 weights (.safetensors or a weights_only state dict)"
    )
    p.add_argument("--bev-channels", type=int)
    p.add_argument("--threads", type=int, help="torch threads (default 1)")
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
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_infer_lss)

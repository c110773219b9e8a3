"""Training: BCE with a positive weight, Adam, image augmentation, validation IoU, TensorBoard,
checkpoints that resume exactly.

A checkpoint is a folder ``RUN/checkpoints/step_<n>/`` holding ``model.safetensors`` (weights),
``optimizer.pt`` (a ``torch.load(weights_only=True)``-loadable state dict), ``rng.pt`` (torch
RNG), ``trainer_state.json`` (step, seed, validation history) and ``config.json`` (the resolved
:class:`LssConfig`): the layout of :mod:`model.checkpoint` too (:mod:`datasets.publish`). It is
written under a temporary name and renamed; ``RUN/checkpoints/latest`` names the newest.
Batches and augmentations are functions of (seed, step), so a resumed run draws the same ones as
an uninterrupted run.
"""

from __future__ import annotations

import json
import logging
import os
import random
import time
from dataclasses import dataclass

import numpy as np
import torch

from dogmflow.datasets import publish
from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.threads import torch_threads

from .config import LssConfig
from .data import KeyframeDataset, to_model_args
from .model import LiftSplatShoot

log = logging.getLogger(__name__)


@dataclass
class IouCounts:
    """Running vehicle IoU over cells: predicted = probability >= 0.5."""

    intersection: float = 0.0
    union: float = 0.0

    def add(self, logits: torch.Tensor, target: torch.Tensor) -> None:
        pred, true = logits >= 0.0, target >= 0.5
        self.intersection += float((pred & true).sum())
        self.union += float((pred | true).sum())

    @property
    def iou(self) -> float:
        return self.intersection / self.union if self.union else 0.0


def collate(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def loss_fn(cfg: LssConfig) -> torch.nn.Module:
    return torch.nn.BCEWithLogitsLoss(pos_weight=torch.tensor(cfg.pos_weight))


@torch.no_grad()
def evaluate(model: LiftSplatShoot, ds: KeyframeDataset, cfg: LssConfig) -> dict[str, float]:
    """Validation loss and vehicle IoU over every keyframe of ``ds`` (test-time augmentation)."""
    model.eval()
    counts, total, bce = IouCounts(), 0.0, loss_fn(cfg)
    for i in range(0, len(ds), cfg.batch_size):
        batch = collate([ds[j] for j in range(i, min(i + cfg.batch_size, len(ds)))])
        logits = model(*to_model_args(batch))
        target = batch["vehicle"][:, None]
        total += float(bce(logits, target)) * len(target)
        counts.add(logits, target)
    model.train()
    return {"iou": counts.iou, "loss": total / max(1, len(ds))}


LEGACY_STATE = "state.json"  # the trainer state's name before the layouts were shared


def save_checkpoint(
    run_dir: str, step: int, model: torch.nn.Module, opt: torch.optim.Optimizer, cfg: LssConfig, extra: dict
) -> str:
    """Write ``RUN/checkpoints/step_<step>/`` atomically and point ``latest`` at it; returns its path."""
    from safetensors.torch import save_file

    def write(tmp: str) -> None:
        weights = {k: v.contiguous() for k, v in model.state_dict().items()}
        save_file(weights, os.path.join(tmp, publish.WEIGHTS))
        torch.save(opt.state_dict(), os.path.join(tmp, "optimizer.pt"))
        # torch's RNG (EfficientNet's drop-connect); batches and augmentations derive from (seed, step).
        torch.save({"torch": torch.get_rng_state()}, os.path.join(tmp, "rng.pt"))
        with open(os.path.join(tmp, publish.TRAINER_STATE), "w") as f:
            json.dump({"step": step, "seed": cfg.seed, **extra}, f, indent=1)
        with open(os.path.join(tmp, publish.CONFIG), "w") as f:
            json.dump(cfg.to_dict(), f, indent=1)

    return publish.publish_checkpoint(run_dir, f"step_{step:07d}", write)


def resolve_checkpoint(path: str) -> str:
    """A checkpoint folder from itself, its run folder or the run's ``checkpoints`` folder."""
    return publish.resolve_checkpoint(path, what="LSS checkpoint")


def read_trainer_state(ckpt: str) -> dict:
    """``trainer_state.json`` of a checkpoint folder (``state.json`` in older ones)."""
    for name in (publish.TRAINER_STATE, LEGACY_STATE):
        path = os.path.join(ckpt, name)
        if os.path.isfile(path):
            return publish.read_trainer_state(path)
    raise DatasetError(f"no {publish.TRAINER_STATE} in the LSS checkpoint", path=ckpt)


def read_weights(ckpt: str, device: str = "cpu") -> dict[str, torch.Tensor]:
    """The checkpoint's weights; a missing or truncated file is a :class:`DatasetError` naming it."""
    from safetensors.torch import load_file

    path = os.path.join(ckpt, publish.WEIGHTS)
    try:
        return load_file(path, device=device)
    except Exception as exc:  # OSError, or safetensors' own error on a truncated header/body
        raise DatasetError(f"cannot read the LSS weights: {exc}", path=path) from exc


def load_checkpoint(path: str, map_location: str = "cpu") -> tuple[LiftSplatShoot, LssConfig, dict]:
    """(model in eval mode, its config, trainer state) of a checkpoint (see :func:`resolve_checkpoint`)."""
    ckpt = resolve_checkpoint(path)
    config_path = os.path.join(ckpt, publish.CONFIG)
    try:
        with open(config_path) as f:
            cfg = LssConfig.from_dict(json.load(f), f"the LSS config {config_path}")
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"cannot read the LSS config: {exc}", path=config_path) from exc
    state = read_trainer_state(ckpt)
    model = LiftSplatShoot(cfg.updated(encoder_weights=""))  # the trunk's weights are in the checkpoint
    try:
        model.load_state_dict(read_weights(ckpt, map_location))
    except RuntimeError as exc:
        raise DatasetError(
            f"the weights do not fit the checkpoint's config: {str(exc).splitlines()[0]}", path=ckpt
        ) from exc
    state["path"] = os.path.abspath(ckpt)
    return model.eval(), cfg, state


def _bev_image(logits: torch.Tensor, target: torch.Tensor, dogm: torch.Tensor | None) -> torch.Tensor:
    """<3, H, W> in [0, 1]: red = predicted probability, green = truth, blue = DOGM occupied (stat + dyn)."""
    blue = (dogm[1] + dogm[2]).clamp(0, 1) if dogm is not None else torch.zeros_like(target)
    return torch.stack([logits.sigmoid(), target, blue * 0.5])


def train(
    cfg: LssConfig,
    train_ds: KeyframeDataset,
    val_ds: KeyframeDataset | None,
    run_dir: str,
    resume: bool = False,
    progress: bool = True,
) -> dict:
    """Train for ``cfg.steps`` optimiser steps (from the latest checkpoint with ``resume``), on
    ``cfg.threads`` torch threads (the caller's count is restored after).

    :return: summary: steps, seconds, train loss (first/last), validation IoU history, checkpoint
        (the last), best_checkpoint (the best validation IoU's; "" without validation).
    """
    if len(train_ds) == 0:
        raise ValueError("no training keyframes")
    with torch_threads(cfg.threads):
        return _train(cfg, train_ds, val_ds, run_dir, resume, progress)


def _train(cfg, train_ds, val_ds, run_dir: str, resume: bool, progress: bool) -> dict:
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    model = LiftSplatShoot(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, history, best, best_name = 0, [], -1.0, ""
    if resume and publish.read_latest(os.path.join(run_dir, publish.CHECKPOINTS)):
        # Everything is read and checked before anything of the run is written.
        ckpt = resolve_checkpoint(run_dir)
        state = read_trainer_state(ckpt)
        try:
            model.load_state_dict(read_weights(ckpt))
        except RuntimeError as exc:
            raise DatasetError(
                f"the run's checkpoint does not fit this config: {str(exc).splitlines()[0]}", path=ckpt
            ) from exc
        opt.load_state_dict(publish.load_tensors(os.path.join(ckpt, "optimizer.pt")))
        torch.set_rng_state(publish.load_tensors(os.path.join(ckpt, "rng.pt"))["torch"])
        step, history, best = state["step"], state.get("val_history", []), state.get("best_iou", -1.0)
        best_name = state.get("best_checkpoint", "")
        log.info("resumed from %s at step %d", ckpt, step)
    os.makedirs(run_dir, exist_ok=True)
    publish.write_json(os.path.join(run_dir, publish.CONFIG), cfg.to_dict())
    writer = SummaryWriter(os.path.join(run_dir, "tb"))
    bce = loss_fn(cfg)
    n = len(train_ds)
    per_epoch = max(1, n // cfg.batch_size)
    losses: list[float] = []
    start = time.perf_counter()
    ckpt_path = ""
    model.train()
    bar = tqdm(total=cfg.steps, initial=step, desc="train-lss", unit="step", disable=not progress)
    while step < cfg.steps:
        epoch, j = divmod(step, per_epoch)
        perm = np.random.default_rng([cfg.seed, epoch]).permutation(n)
        idx = perm[j * cfg.batch_size : (j + 1) * cfg.batch_size]
        train_ds.rng = np.random.default_rng([cfg.seed, 1, step])  # augmentation: a function of the step
        batch = collate([train_ds[int(i)] for i in idx])
        logits = model(*to_model_args(batch))
        target = batch["vehicle"][:, None]
        loss = bce(logits, target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        step += 1
        losses.append(loss.item())
        writer.add_scalar("train/loss", losses[-1], step)
        bar.update(1)
        bar.set_postfix(loss=f"{losses[-1]:.4f}")
        if step % cfg.bev_image_every == 0 or step == cfg.steps:
            writer.add_image(
                "train/bev_pred_truth_dogm",
                _bev_image(logits[0, 0].detach(), target[0, 0], batch.get("dogm", [None])[0]),
                step,
            )
        if step % cfg.val_every == 0 or step == cfg.steps:
            extra: dict = {}
            if val_ds is not None and len(val_ds):
                val = evaluate(model, val_ds, cfg)
                history.append({"step": step, **val})
                if val["iou"] > best:  # this checkpoint, written below, is the best so far
                    best, best_name = val["iou"], f"step_{step:07d}"
                writer.add_scalar("val/iou", val["iou"], step)
                writer.add_scalar("val/loss", val["loss"], step)
                sample = collate([val_ds[0]])
                with torch.no_grad():
                    model.eval()
                    vlog = model(*to_model_args(sample))
                    model.train()
                writer.add_image(
                    "val/bev_pred_truth_dogm",
                    _bev_image(vlog[0, 0], sample["vehicle"][0], sample.get("dogm", [None])[0]),
                    step,
                )
                bar.write(f"step {step}: val IoU {val['iou']:.4f}, val loss {val['loss']:.4f}")
            extra = {"val_history": history, "best_iou": best, "best_checkpoint": best_name}
            ckpt_path = save_checkpoint(run_dir, step, model, opt, cfg, extra)
    bar.close()
    writer.close()
    summary = {
        "steps": step,
        "seconds": time.perf_counter() - start,
        "first_loss": losses[0] if losses else None,
        "last_loss": float(np.mean(losses[-10:])) if losses else None,
        "val_history": history,
        "final_iou": history[-1]["iou"] if history else None,
        "best_iou": best,
        "checkpoint": ckpt_path,
        # an LSS overfits a small world: the pipeline infers S with the best val checkpoint
        "best_checkpoint": os.path.join(run_dir, publish.CHECKPOINTS, best_name) if best_name else "",
    }
    publish.write_json(os.path.join(run_dir, "summary.json"), summary)
    return summary

"""Training: BCE with a positive weight, Adam, image augmentation, validation IoU, TensorBoard,
checkpoints that resume exactly.

A checkpoint is a folder ``RUN/checkpoints/step_<n>/`` holding ``model.safetensors`` (weights),
``optimizer.pt`` (a ``torch.load(weights_only=True)``-loadable state dict), ``rng.pt`` (torch
RNG), ``state.json`` (step, seed, validation history) and ``config.json`` (the resolved
:class:`LssConfig`). It is written under a temporary name and renamed; ``RUN/checkpoints/latest``
names the newest. Batches and augmentations are functions of (seed, step), so a resumed run
draws the same ones as an uninterrupted run.
"""

from __future__ import annotations

import json
import logging
import os
import random
import shutil
import time
from dataclasses import dataclass

import numpy as np
import torch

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


def save_checkpoint(
    run_dir: str, step: int, model: torch.nn.Module, opt: torch.optim.Optimizer, cfg: LssConfig, extra: dict
) -> str:
    """Write ``RUN/checkpoints/step_<step>/`` atomically; returns its path."""
    from safetensors.torch import save_file

    root = os.path.join(run_dir, "checkpoints")
    final = os.path.join(root, f"step_{step:07d}")
    tmp = os.path.join(root, f".step_{step:07d}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    save_file(
        {k: v.contiguous() for k, v in model.state_dict().items()}, os.path.join(tmp, "model.safetensors")
    )
    torch.save(opt.state_dict(), os.path.join(tmp, "optimizer.pt"))
    torch.save({"torch": torch.get_rng_state()}, os.path.join(tmp, "rng.pt"))
    # torch's RNG (EfficientNet's drop-connect) is in rng.pt; batches and augmentations derive from
    # (seed, step).
    state = {"step": step, "seed": cfg.seed, **extra}
    with open(os.path.join(tmp, "state.json"), "w") as f:
        json.dump(state, f, indent=1)
    with open(os.path.join(tmp, "config.json"), "w") as f:
        json.dump(cfg.to_dict(), f, indent=1)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    with open(os.path.join(root, "latest.tmp"), "w") as f:
        f.write(os.path.basename(final))
    os.replace(os.path.join(root, "latest.tmp"), os.path.join(root, "latest"))
    return final


def resolve_checkpoint(path: str) -> str:
    """A checkpoint folder from itself, its run folder or the run's ``checkpoints`` folder."""
    for root in (path, os.path.join(path, "checkpoints")):
        latest = os.path.join(root, "latest")
        if os.path.isfile(latest):
            with open(latest) as f:
                return os.path.join(root, f.read().strip())
    if os.path.isfile(os.path.join(path, "model.safetensors")):
        return path
    raise FileNotFoundError(
        f"no LSS checkpoint at {path} (want a step_* folder holding model.safetensors, or a run folder)"
    )


def load_checkpoint(path: str, map_location: str = "cpu") -> tuple[LiftSplatShoot, LssConfig, dict]:
    """(model in eval mode, its config, state.json) of a checkpoint (see :func:`resolve_checkpoint`)."""
    from safetensors.torch import load_file

    ckpt = resolve_checkpoint(path)
    with open(os.path.join(ckpt, "config.json")) as f:
        cfg = LssConfig.from_dict(json.load(f))
    with open(os.path.join(ckpt, "state.json")) as f:
        state = json.load(f)
    model = LiftSplatShoot(cfg.updated(encoder_weights=""))  # the trunk's weights are in the checkpoint
    model.load_state_dict(load_file(os.path.join(ckpt, "model.safetensors"), device=map_location))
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
    """Train for ``cfg.steps`` optimiser steps (from the latest checkpoint with ``resume``).

    :return: summary: steps, seconds, train loss (first/last), validation IoU history, checkpoint.
    """
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    if len(train_ds) == 0:
        raise ValueError("no training keyframes")
    torch.set_num_threads(cfg.threads)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    model = LiftSplatShoot(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, history, best = 0, [], -1.0
    if resume and os.path.isfile(os.path.join(run_dir, "checkpoints", "latest")):
        from safetensors.torch import load_file

        ckpt = resolve_checkpoint(run_dir)
        model.load_state_dict(load_file(os.path.join(ckpt, "model.safetensors")))
        opt.load_state_dict(torch.load(os.path.join(ckpt, "optimizer.pt"), weights_only=True))
        torch.set_rng_state(torch.load(os.path.join(ckpt, "rng.pt"), weights_only=True)["torch"])
        with open(os.path.join(ckpt, "state.json")) as f:
            state = json.load(f)
        step, history, best = state["step"], state.get("val_history", []), state.get("best_iou", -1.0)
        log.info("resumed from %s at step %d", ckpt, step)
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(cfg.to_dict(), f, indent=1)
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
                best = max(best, val["iou"])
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
            extra = {"val_history": history, "best_iou": best}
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
    }
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary

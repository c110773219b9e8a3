"""Checkpoint folders (LeRobot-style), written atomically, loaded without unpickling objects.

    RUN/checkpoints/step_00001200/
        model.safetensors     weights (safetensors: tensors only, no code on load)
        optimizer.pt          optimizer state dict, read with torch.load(weights_only=True)
        rng.pt                torch CPU (and CUDA) generator states, weights_only as well
        trainer_state.json    step, epoch, batch within the epoch, last metrics
        config.json           the resolved ForecastConfig
    RUN/checkpoints/latest    the name of the newest complete folder

A folder is built under a temporary name and renamed when complete, then ``latest`` is
replaced atomically: a run killed mid-write leaves the previous checkpoint intact.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass

import torch
from safetensors.torch import load_file, save_file

from .config import ForecastConfig


@dataclass
class TrainerState:
    step: int = 0  # optimizer steps done
    epoch: int = 0  # the epoch in progress
    batch_in_epoch: int = 0  # batches of that epoch already consumed
    metrics: dict | None = None  # the last validation figures


def _replace_text(path: str, text: str) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def save_checkpoint(
    run_dir: str,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    state: TrainerState,
    cfg: ForecastConfig,
    keep: int = 3,
) -> str:
    """Write a checkpoint of ``state.step``; keep the newest ``keep``; return its folder."""
    root = os.path.join(run_dir, "checkpoints")
    os.makedirs(root, exist_ok=True)
    name = f"step_{state.step:08d}"
    final, tmp = os.path.join(root, name), os.path.join(root, f".{name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    weights = {k: v.detach().contiguous().cpu() for k, v in unwrap(model).state_dict().items()}
    save_file(weights, os.path.join(tmp, "model.safetensors"))
    torch.save(optimizer.state_dict(), os.path.join(tmp, "optimizer.pt"))
    rng = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng["cuda"] = torch.cuda.get_rng_state_all()
    torch.save(rng, os.path.join(tmp, "rng.pt"))
    with open(os.path.join(tmp, "trainer_state.json"), "w") as f:
        json.dump(state.__dict__, f, indent=1)
    with open(os.path.join(tmp, "config.json"), "w") as f:
        json.dump(cfg.to_dict(), f, indent=1)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    _replace_text(os.path.join(root, "latest"), name)
    done = sorted(d for d in os.listdir(root) if d.startswith("step_"))
    for old in done[:-keep] if keep > 0 else []:
        shutil.rmtree(os.path.join(root, old), ignore_errors=True)
    return final


def resolve_checkpoint(path: str) -> str:
    """A checkpoint folder from itself, a run folder or a ``checkpoints`` folder (-> its latest)."""
    for candidate in (path, os.path.join(path, "checkpoints")):
        latest = os.path.join(candidate, "latest")
        if os.path.isfile(latest):
            with open(latest) as f:
                return os.path.join(candidate, f.read().strip())
    if os.path.isfile(os.path.join(path, "model.safetensors")):
        return path
    raise FileNotFoundError(
        f"no checkpoint at {path} (expected a run folder, its checkpoints/ or a step_* folder)"
    )


def load_config(checkpoint: str) -> ForecastConfig:
    with open(os.path.join(resolve_checkpoint(checkpoint), "config.json")) as f:
        return ForecastConfig.from_dict(json.load(f))


def load_weights(model: torch.nn.Module, checkpoint: str) -> None:
    """Weights only (inference): strict, so a config/weights mismatch fails loudly."""
    unwrap(model).load_state_dict(
        load_file(os.path.join(resolve_checkpoint(checkpoint), "model.safetensors")), strict=True
    )


def load_checkpoint(
    checkpoint: str, model: torch.nn.Module, optimizer: torch.optim.Optimizer
) -> TrainerState:
    """Everything needed to continue exactly: weights, optimizer, RNG and the trainer's position."""
    folder = resolve_checkpoint(checkpoint)
    load_weights(model, folder)
    optimizer.load_state_dict(
        torch.load(os.path.join(folder, "optimizer.pt"), weights_only=True, map_location="cpu")
    )
    rng = torch.load(os.path.join(folder, "rng.pt"), weights_only=True)
    torch.set_rng_state(rng["torch"])
    if "cuda" in rng and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    with open(os.path.join(folder, "trainer_state.json")) as f:
        return TrainerState(**json.load(f))


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The module inside DDP / torch.compile wrappers."""
    while hasattr(model, "module") or hasattr(model, "_orig_mod"):
        model = getattr(model, "module", None) or model._orig_mod
    return model

"""Checkpoint folders (LeRobot-style), written atomically, loaded without unpickling objects.

    RUN/checkpoints/step_00001200/
        model.safetensors     weights (safetensors: tensors only, no code on load)
        optimizer.pt          optimizer state dict, read with torch.load(weights_only=True)
        rng.pt                torch CPU (and CUDA) generator states, weights_only as well
        trainer_state.json    step, epoch, batch within the epoch, last metrics
        config.json           the resolved ForecastConfig
    RUN/checkpoints/latest    the name of the newest complete folder

A folder is built under a temporary name and renamed when complete, then ``latest`` is
replaced atomically: a run killed mid-write leaves the previous checkpoint intact. The layout (and
its file names) is shared with the LSS stage's checkpoints: :mod:`datasets.publish`.

Every reader here fails with a :class:`CheckpointError` (one line, naming the file) on a missing
or truncated file, and :func:`check_resumable` says, before a resumed run writes anything, whether
the run's checkpoint fits the configuration it is resumed with.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass

import torch
from safetensors.torch import load_file, save_file

from dogmflow.datasets import publish
from dogmflow.datasets.errors import DatasetError

from .config import ForecastConfig


class CheckpointError(DatasetError):
    """A checkpoint that cannot be read, or does not fit the configuration it is used with."""


@dataclass
class TrainerState:
    step: int = 0  # optimizer steps done
    epoch: int = 0  # the epoch in progress
    batch_in_epoch: int = 0  # batches of that epoch already consumed
    metrics: dict | None = None  # the last validation figures
    seconds: float = 0.0  # wall time spent in training (and validation) so far, across resumes
    projected_steps: int = 0  # with a time budget, the run length that PredRNN's schedule follows
    #                           (kept so that a resumed run keeps the same schedule)


def save_checkpoint(
    run_dir: str,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    state: TrainerState,
    cfg: ForecastConfig,
    keep: int = 3,
) -> str:
    """Write a checkpoint of ``state.step``; keep the newest ``keep``; return its folder."""
    name = f"step_{state.step:08d}"

    def write(tmp: str) -> None:
        weights = {k: v.detach().contiguous().cpu() for k, v in unwrap(model).state_dict().items()}
        save_file(weights, os.path.join(tmp, publish.WEIGHTS))
        torch.save(optimizer.state_dict(), os.path.join(tmp, "optimizer.pt"))
        rng = {"torch": torch.get_rng_state()}
        if torch.cuda.is_available():
            rng["cuda"] = torch.cuda.get_rng_state_all()
        torch.save(rng, os.path.join(tmp, "rng.pt"))
        with open(os.path.join(tmp, publish.TRAINER_STATE), "w") as f:
            json.dump(state.__dict__, f, indent=1)
        with open(os.path.join(tmp, publish.CONFIG), "w") as f:
            json.dump(cfg.to_dict(), f, indent=1)

    final = publish.publish_checkpoint(run_dir, name, write)
    root = os.path.dirname(final)
    done = sorted(d for d in os.listdir(root) if d.startswith("step_"))
    for old in done[:-keep] if keep > 0 else []:
        shutil.rmtree(os.path.join(root, old), ignore_errors=True)
    return final


def resolve_checkpoint(path: str) -> str:
    """A checkpoint folder from itself, a run folder or a ``checkpoints`` folder (-> its latest)."""
    try:
        return publish.resolve_checkpoint(path)
    except FileNotFoundError as exc:
        raise CheckpointError(str(exc)) from exc


def load_config(checkpoint: str) -> ForecastConfig:
    path = os.path.join(resolve_checkpoint(checkpoint), publish.CONFIG)
    try:
        with open(path) as f:
            return ForecastConfig.from_dict(json.load(f), f"the checkpoint config {path}")
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"cannot read the checkpoint's config: {exc}", path=path) from exc


def trained_store(checkpoint: str) -> str | None:
    """The store a run trained on, as its run folder's ``config.json`` records it (None if not)."""
    folder = resolve_checkpoint(checkpoint)
    for run_config in (
        os.path.join(checkpoint, publish.CONFIG),
        os.path.join(folder, "..", "..", publish.CONFIG),
    ):
        try:
            with open(run_config) as f:
                store = json.load(f).get("store")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(store, str):
            return store
    return None


def read_weights(checkpoint: str) -> dict[str, torch.Tensor]:
    """The weights of a checkpoint; a missing or truncated file is one :class:`CheckpointError`."""
    path = os.path.join(resolve_checkpoint(checkpoint), publish.WEIGHTS)
    try:
        return load_file(path)
    except Exception as exc:  # OSError, or safetensors' error on a truncated header or body
        raise CheckpointError(f"cannot read the weights ({type(exc).__name__}: {exc})", path=path) from exc


def load_weights(model: torch.nn.Module, checkpoint: str) -> None:
    """Weights only (inference): strict, so a config/weights mismatch fails loudly (in one line)."""
    weights = read_weights(checkpoint)
    try:
        unwrap(model).load_state_dict(weights, strict=True)
    except RuntimeError as exc:
        theirs, ours = set(weights), set(unwrap(model).state_dict())
        raise CheckpointError(
            f"the weights do not fit the network ({len(ours - theirs)} missing, "
            f"{len(theirs - ours)} unexpected, or differently shaped tensors)",
            path=resolve_checkpoint(checkpoint),
        ) from exc


def load_checkpoint(
    checkpoint: str, model: torch.nn.Module, optimizer: torch.optim.Optimizer
) -> TrainerState:
    """Everything needed to continue exactly: weights, optimizer, RNG and the trainer's position."""
    folder = resolve_checkpoint(checkpoint)
    load_weights(model, folder)
    try:
        optimizer_state = publish.load_tensors(os.path.join(folder, "optimizer.pt"))
        rng = publish.load_tensors(os.path.join(folder, "rng.pt"))
        doc = publish.read_trainer_state(os.path.join(folder, publish.TRAINER_STATE))
    except DatasetError as exc:
        raise CheckpointError(f"cannot restore the training state: {exc}") from exc
    try:
        optimizer.load_state_dict(optimizer_state)
        state = TrainerState(**doc)
    except (RuntimeError, ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"cannot restore the training state: {exc}", path=folder) from exc
    torch.set_rng_state(rng["torch"])
    if "cuda" in rng and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    return state


def check_trained_grid(checkpoint: str, grid) -> None:
    """Refuse a network trained on another sample grid than ``grid`` (a store's): convolutions
    load on any grid, so nothing else would notice.

    :raises CheckpointError: naming both grids.
    """
    trained = load_config(checkpoint).sample_grid
    if trained != grid:
        said = lambda g: f"{g.rows} x {g.cols} at {g.resolution:g} m"  # noqa: E731
        raise CheckpointError(
            f"{checkpoint} was trained on the grid {said(trained)}; the store's is {said(grid)}"
        )


def check_resumable(run_dir: str, cfg: ForecastConfig) -> str | None:
    """Before a resumed run writes anything: its latest checkpoint, checked to fit ``cfg``.

    :return: the checkpoint folder, or None when the run has none yet (a fresh start).
    :raises CheckpointError: ``RUN was trained with --arch prednet; this is dogmflow``, or the
        weights do not fit ``cfg``'s network, or a file of the checkpoint is unreadable.
    """
    from .registry import build_model

    try:
        if publish.read_latest(os.path.join(run_dir, publish.CHECKPOINTS)) is None:
            return None
    except DatasetError as exc:  # a pointer that leaves the checkpoints folder
        raise CheckpointError(str(exc)) from exc
    folder = resolve_checkpoint(run_dir)
    saved = load_config(folder)
    if saved.arch != cfg.arch:
        raise CheckpointError(f"{run_dir} was trained with --arch {saved.arch}; this is {cfg.arch}")
    load_weights(build_model(cfg), folder)
    try:  # the rest of the state too: a resume that fails later would have rewritten the run's config
        for name in ("optimizer.pt", "rng.pt"):
            publish.load_tensors(os.path.join(folder, name))
        publish.read_trainer_state(os.path.join(folder, publish.TRAINER_STATE))
    except DatasetError as exc:
        raise CheckpointError(f"cannot restore the training state: {exc}") from exc
    return folder


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The module inside DDP / torch.compile wrappers."""
    while hasattr(model, "module") or hasattr(model, "_orig_mod"):
        model = getattr(model, "module", None) or model._orig_mod
    return model

"""Training (``dogmflow train``): Adam over the shards, checkpoints, TensorBoard, validation, DDP.

One process on a CPU or GPU, or several under ``torchrun`` (DDP): the global batch is split over
the processes as evenly as possible (18 on 8 GPUs: 3, 3, 2, 2, 2, 2, 2, 2) and each process's loss
is weighted by its share (:func:`model.data.loss_weight`), so the gradient is the mean over all
samples of the batch. Run folder::

    RUN/config.json        the resolved config      RUN/tb/            TensorBoard events
    RUN/checkpoints/...    see model.checkpoint     RUN/metrics.jsonl  validation per epoch
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import torch
import torch.distributed as dist

from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.provenance import provenance
from dogmflow.datasets.shards import ShardDataset, open_store, store_grid

from .checkpoint import (
    TrainerState,
    check_trained_grid,
    load_checkpoint,
    resolve_checkpoint,
    save_checkpoint,
    unwrap,
)
from .config import ForecastConfig
from .data import EpochBatches, describe_batch, loss_weight, make_loader, rank_share, to_device
from .evaluate import check_s_source, metric_config_for
from .registry import build_model

if TYPE_CHECKING:
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    from .metrics import MetricConfig

log = logging.getLogger("dogmflow.train")


class NonFiniteLoss(RuntimeError):
    """A loss term became NaN or inf; the message names the step, the terms and the samples."""


@dataclass
class TrainResult:
    run_dir: str
    steps: int
    seconds: float
    last_terms: dict
    val_metrics: dict | None
    checkpoint: str | None


def dataset_of_store(store: str) -> str:
    """'nuscenes' or 'lyft' from the store's attributes (the synthetic world is nuScenes-format)."""
    name = str(open_store(store).attrs.get("dataset", "nuscenes")).lower()
    return "lyft" if ("lyft" in name or "woven" in name) else "nuscenes"


def _distributed() -> tuple[int, int, torch.device]:
    """(rank, world, device); initialises the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    rank = dist.get_rank() if world > 1 else 0
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        return rank, world, torch.device("cuda", local)
    return rank, world, torch.device("cpu")


def _check_finite(terms: dict, state: TrainerState, batch: dict) -> None:
    bad = [k for k, v in terms.items() if not torch.isfinite(v).all()]
    if bad:
        figures = ", ".join(f"{k}={v.item():.4g}" for k, v in terms.items())
        raise NonFiniteLoss(
            f"non-finite loss ({', '.join(bad)}) at step {state.step}, epoch {state.epoch}, "
            f"batch {state.batch_in_epoch}: samples {describe_batch(batch)}; terms: {figures}. "
            "The last checkpoint is intact."
        )


@torch.no_grad()
def validate(
    model: torch.nn.Module, loader, device: torch.device, max_batches: int | None = None, metric_config=None
) -> dict:
    """Mean loss terms (without KL: no posterior in evaluation) and the paper's metrics
    (``metric_config``: :func:`model.evaluate.metric_config_for` the store; None: the defaults)."""
    from .metrics import MetricAccumulator

    net = unwrap(model)
    was_training = net.training
    net.eval()
    sums: dict[str, float] = {}
    acc, n = MetricAccumulator(metric_config), 0
    for k, batch in enumerate(loader):
        if max_batches is not None and k >= max_batches:
            break
        batch = to_device(batch, device)
        out = net(batch)
        for name, value in net.loss(out, batch).items():
            sums[name] = sums.get(name, 0.0) + float(value)
        acc.update(out, batch)
        n += 1
    net.train(was_training)
    return {"loss": {k: v / max(n, 1) for k, v in sums.items()}, "metrics": acc.result(), "batches": n}


def validate_and_log(model, val_set, batch_size, tc, device, metric_config, run_dir, writer, state) -> dict:
    """:func:`validate` on ``val_set``; the result into ``state.metrics``, a line of
    ``metrics.jsonl`` and the TensorBoard scalars ``val_loss/*``, ``val/*`` at ``state.step``."""
    val = validate(
        model, make_loader(val_set, batch_size, tc.workers), device, tc.val_max_batches, metric_config
    )
    state.metrics = val
    with open(os.path.join(run_dir, "metrics.jsonl"), "a") as f:
        f.write(json.dumps({"epoch": state.epoch, "step": state.step, **val}) + "\n")
    for name, value in val["loss"].items():
        writer.add_scalar(f"val_loss/{name}", value, state.step)
    for name, value in _flat_numbers(val["metrics"]["metrics"]).items():  # not its config
        writer.add_scalar(f"val/{name}", value, state.step)
    return val


def _log_images(writer, net: torch.nn.Module, batch: dict, step: int) -> None:
    import numpy as np

    from .panels import prediction_rows

    net.eval()
    with torch.no_grad():
        out = net({k: (v[:1] if torch.is_tensor(v) else v[:1]) for k, v in batch.items()})
    net.train()
    sample = {k: v[0].float().cpu().numpy() for k, v in batch.items() if torch.is_tensor(v)}
    pred = {k: v[0].float().cpu().numpy() for k, v in out.items() if v.ndim >= 3}
    writer.add_image("panel", np.vstack(prediction_rows(sample, pred)), step, dataformats="HWC")


def train(
    cfg: ForecastConfig, store: str, run_dir: str, resume: bool = False, progress: bool = True
) -> TrainResult:
    """Train ``cfg.arch`` on ``store``'s train split; validate on its val split after each epoch."""
    from tqdm import tqdm

    rank, world, device = _distributed()
    cfg, grid = _config_for_store(cfg, store)
    tc = cfg.train
    s_source = check_s_source(store, tc.allow_gt_s)
    per_rank = rank_share(tc.batch_size, world, rank)[1]  # raises when a process would get none
    use_bf16 = device.type == "cuda" and tc.bf16
    os.makedirs(run_dir, exist_ok=True)
    if rank == 0:
        # what actually ran: bf16 is a request that only CUDA honours
        ran = {
            "device": device.type,
            "bf16_autocast": use_bf16,
            "torch_threads": torch.get_num_threads(),
            "s_source": s_source,
        }
        _write_run_config(run_dir, cfg, store, world, ran)
    model, optimizer, state = _model_and_state(cfg, run_dir, resume, grid, device, rank, world)
    train_set = ShardDataset(store, tc.train_split)
    val_set = ShardDataset(store, tc.val_split) if tc.val_every_epoch or tc.val_every_steps else None
    per_epoch = len(EpochBatches(len(train_set), tc.seed, 0, tc.batch_size, rank, world))
    total = min(tc.max_steps or tc.epochs * per_epoch, tc.epochs * per_epoch)
    writer = None
    if rank == 0:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(os.path.join(run_dir, "tb"))
    run = _Session(cfg, run_dir, model, optimizer, state, device, rank, world, per_rank, use_bf16)
    run.start(train_set, val_set, per_epoch, total, writer)
    run.out_of_time = run.spend()  # True on a rerun of a finished race
    run.metric_config = metric_config_for(store)
    bar = tqdm(
        total=total,
        initial=state.step,
        desc=f"train {cfg.arch}",
        unit="step",
        disable=not progress or rank != 0,
    )
    model.train()
    while state.step < total and state.epoch < tc.epochs and not run.out_of_time:
        if not run.train_epoch(bar):
            break  # stopped mid-epoch by max_steps or max_minutes: the checkpoint below resumes inside it
        run.end_epoch()
    return run.finish(bar)


def _config_for_store(cfg: ForecastConfig, store: str) -> tuple[ForecastConfig, GridSpec]:
    """``cfg`` resolved for ``store``: its dataset (for lambda_flow, unless set) and its sample grid.

    :raises ValueError: ``cfg`` names a grid other than the store's.
    """
    if cfg.loss.flow is None:
        cfg = replace(cfg, dataset=dataset_of_store(store))
    grid = store_grid(store)
    if cfg.grid is not None and cfg.sample_grid != grid:
        raise ValueError(f"the config's grid {cfg.grid} is not the store's {grid.to_dict()} ({store})")
    return replace(cfg, grid=grid.to_dict()).resolve(), grid


def _write_run_config(run_dir: str, cfg: ForecastConfig, store: str, world: int, ran: dict) -> None:
    """``RUN/config.json``: the resolved config, the store, how the batch was split, what ran."""
    tc = cfg.train
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        shares = [rank_share(tc.batch_size, world, r)[1] for r in range(world)]
        doc = {**cfg.to_dict(), "store": os.path.abspath(store), "world_size": world}
        doc["rank_batches"] = shares  # each process's part of the global batch
        doc["ran"] = ran
        doc["provenance"] = provenance(store=os.path.abspath(store))
        json.dump(doc, f, indent=1)


def _model_and_state(
    cfg: ForecastConfig,
    run_dir: str,
    resume: bool,
    grid: GridSpec,
    device: torch.device,
    rank: int,
    world: int,
) -> tuple[torch.nn.Module, torch.optim.Optimizer, TrainerState]:
    """The network (DDP-wrapped under torchrun), its optimizer and the trainer state: fresh, or
    from the run's latest checkpoint when ``resume``."""
    tc = cfg.train
    torch.manual_seed(tc.seed)  # the same initial weights in every process
    model = build_model(cfg).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    state = TrainerState()
    ckpt_root = os.path.join(run_dir, "checkpoints")
    if resume and os.path.isfile(os.path.join(ckpt_root, "latest")):
        check_trained_grid(ckpt_root, grid)
        state = load_checkpoint(ckpt_root, model, optimizer)
        log.info("resumed from step %d (epoch %d, batch %d)", state.step, state.epoch, state.batch_in_epoch)
    if world > 1:  # each process draws its own latents (exact resume is promised for one process)
        torch.manual_seed(tc.seed * 1000 + rank + state.step)
        # the baselines leave some parameters unused on some steps (PredRNN's scheduled sampling)
        model = torch.nn.parallel.DistributedDataParallel(
            model,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=cfg.arch != "dogmflow",
        )
    return model, optimizer, state


class _Session:
    """One process's part of a training run, from its set-up to its last checkpoint: the steps,
    what follows each (logs, checkpoints, validation), the end of an epoch and the wall-time budget.
    """

    def __init__(
        self,
        cfg: ForecastConfig,
        run_dir: str,
        model: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        state: TrainerState,
        device: torch.device,
        rank: int,
        world: int,
        per_rank: int,
        use_bf16: bool,
    ) -> None:
        self.cfg, self.tc, self.run_dir = cfg, cfg.train, run_dir
        self.model, self.optimizer, self.state = model, optimizer, state
        self.device, self.rank, self.world = device, rank, world
        self.per_rank, self.use_bf16 = per_rank, use_bf16  # this process's part of the global batch
        self.ckpt_root = os.path.join(run_dir, "checkpoints")
        self.metric_config: MetricConfig | None = None  # None: the defaults
        self.terms: dict[str, torch.Tensor] = {}
        self.val: dict | None = None
        self.last_ckpt: str | None = None
        self.out_of_time = False

    def start(
        self,
        train_set: ShardDataset,
        val_set: ShardDataset | None,
        per_epoch: int,
        total: int,
        writer: SummaryWriter | None,
    ) -> None:
        """The data, the run's length (``total`` steps, ``per_epoch`` batches an epoch) and its
        TensorBoard writer (rank 0; None elsewhere); the clock starts."""
        self.train_set, self.val_set, self.per_epoch, self.total = train_set, val_set, per_epoch, total
        net = unwrap(self.model)
        self.curriculum = hasattr(net, "set_total_steps")  # PredRNN's follows the run's length
        if self.curriculum:
            net.set_total_steps(max(total, 1))
        self.writer = writer
        self.t0 = time.perf_counter()
        self.spent_before, self.first_step = self.state.seconds, self.state.step  # earlier sessions (resume)
        self.budget_s = self.tc.max_minutes * 60.0 if self.tc.max_minutes else None
        if self.curriculum and self.state.projected_steps:  # a resumed budgeted run keeps its schedule
            net.set_total_steps(max(1, min(total, self.state.projected_steps)))

    def spend(self) -> bool:
        """Count the wall time into ``state.seconds``; True when the budget is spent (the same
        answer in every process: rank 0's clock decides, or DDP would wait on a stopped process)."""
        state = self.state
        state.seconds = self.spent_before + time.perf_counter() - self.t0
        if self.budget_s is None:
            return False
        spent = torch.tensor([state.seconds >= self.budget_s], dtype=torch.float32, device=self.device)
        if self.world > 1:
            dist.broadcast(spent, 0)
        if self.curriculum and state.step > self.first_step:  # the rate of this session, never shrinking
            rate = (state.step - self.first_step) / max(state.seconds - self.spent_before, 1e-9)
            projected = state.step + round(rate * max(self.budget_s - state.seconds, 0.0))
            state.projected_steps = max(state.projected_steps, projected)
            unwrap(self.model).set_total_steps(max(1, min(self.total, state.projected_steps)))
        return bool(spent.item())

    def train_epoch(self, bar: tqdm) -> bool:
        """The epoch's batches from ``state.batch_in_epoch`` on; False when the run stopped inside
        the epoch (``max_steps`` or the budget), True when the epoch is done."""
        state, tc, world = self.state, self.tc, self.world
        batches = EpochBatches(
            len(self.train_set), tc.seed, state.epoch, tc.batch_size, self.rank, world, state.batch_in_epoch
        )
        # this process's share of the global batch (of the split, if smaller than one batch)
        weight = loss_weight(batches.count, batches.global_batch, world) if world > 1 else 1.0
        for batch in make_loader(
            self.train_set, self.per_rank, tc.workers, batches, seed=tc.seed + state.epoch
        ):
            batch = to_device(batch, self.device)
            self._step(batch, weight)
            self.out_of_time = self.spend()
            bar.update(1)
            bar.set_postfix(loss=f"{self.terms['total'].item():.4f}")
            self._after_step(batch)
            if state.step >= self.total or self.out_of_time:
                break
        stopped = state.step >= self.total or self.out_of_time
        return not (stopped and state.batch_in_epoch < self.per_epoch)

    def _step(self, batch: dict, weight: float) -> None:
        """One optimizer step on ``batch``, its loss weighted by this process's share of the batch."""
        state, tc, model = self.state, self.tc, self.model
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.use_bf16):
            out = model(batch, step=state.step)
        self.terms = unwrap(model).loss(out, batch)  # float32, outside autocast
        _check_finite(self.terms, state, batch)
        self.optimizer.zero_grad(set_to_none=True)
        (self.terms["total"] * weight).backward()
        if tc.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        self.optimizer.step()
        state.step += 1
        state.batch_in_epoch += 1

    def _after_step(self, batch: dict) -> None:
        """What is due at this step: the loss scalars, a panel, a checkpoint, a validation."""
        state, tc, writer = self.state, self.tc, self.writer
        if writer is not None and state.step % tc.log_every == 0:
            for name, value in self.terms.items():
                writer.add_scalar(f"loss/{name}", value.item(), state.step)
            writer.add_scalar("time/minutes", state.seconds / 60.0, state.step)  # across resumes
        if writer is not None and tc.image_every and state.step % tc.image_every == 0:
            _log_images(writer, unwrap(self.model), batch, state.step)
        if (
            self.rank == 0
            and tc.checkpoint_every
            and state.step % tc.checkpoint_every == 0
            and state.step < self.total
        ):
            self._checkpoint()
        if (
            self.val_set is not None
            and self.rank == 0
            and tc.val_every_steps
            and state.step % tc.val_every_steps == 0
        ):
            self._validate()
            self.model.train()

    def end_epoch(self) -> None:
        """After an epoch's last batch: validation, the time, a checkpoint; the processes meet."""
        state = self.state
        state.epoch, state.batch_in_epoch = state.epoch + 1, 0
        if self.val_set is not None and self.tc.val_every_epoch and self.rank == 0:
            self._validate()
        self.out_of_time = self.spend()  # validation counts too
        if self.writer is not None:
            self.writer.add_scalar("time/minutes", state.seconds / 60.0, state.step)
        if self.rank == 0:
            self._checkpoint()
        if self.world > 1:
            dist.barrier()

    def _checkpoint(self) -> None:
        tc = self.tc
        self.last_ckpt = save_checkpoint(
            self.run_dir, self.model, self.optimizer, self.state, self.cfg, tc.keep_checkpoints
        )

    def _validate(self) -> None:
        self.val = validate_and_log(
            self.model,
            self.val_set,
            self.per_rank,
            self.tc,
            self.device,
            self.metric_config,
            self.run_dir,
            self.writer,
            self.state,
        )

    def finish(self, bar: tqdm) -> TrainResult:
        """The last checkpoint (unless this step has one, or a finished run was only resumed), the
        writers closed, the process group left."""
        state = self.state
        resumed_done = state.step == self.first_step and os.path.isfile(
            os.path.join(self.ckpt_root, "latest")
        )
        last = self.last_ckpt
        if self.rank == 0 and not resumed_done and (last is None or not last.endswith(f"{state.step:08d}")):
            self._checkpoint()
        bar.close()
        if self.writer is not None:
            self.writer.close()
        if self.world > 1:
            dist.barrier()
            dist.destroy_process_group()
        return TrainResult(
            self.run_dir,
            state.step,
            time.perf_counter() - self.t0,
            {k: v.item() for k, v in self.terms.items()},
            self.val,
            self.last_ckpt or resolve_checkpoint(self.ckpt_root),
        )


def _flat_numbers(tree: dict, prefix: str = "") -> dict[str, float]:
    """Nested metric dicts -> {"a/b/c": value} for the finite numbers in them."""
    flat = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flat_numbers(value, name + "/"))
        elif isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            flat[name] = float(value)
    return flat

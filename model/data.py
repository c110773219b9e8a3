"""Loading shards for training: a seeded, resumable sample order and the DataLoader around it.

The order of epoch ``e`` is a permutation drawn from ``(seed, e)`` alone, so a resumed run
that skips the batches it already consumed sees exactly the samples an uninterrupted run would.
Under DDP each global batch is split over the processes as evenly as possible (:func:`rank_share`)
and each process's loss is weighted by its share (:func:`loss_weight`), so any global batch works
on any number of processes and every sample weighs the same.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from dogmflow.datasets.shards import ShardDataset


def rank_share(batch: int, world: int, rank: int) -> tuple[int, int]:
    """``(offset, count)`` of process ``rank``'s part of a global batch of ``batch`` samples.

    The batch is split as evenly as possible: the first ``batch % world`` processes take one sample
    more (18 over 8 processes: 3, 3, 2, 2, 2, 2, 2, 2). Every process needs at least one sample.
    """
    if not 0 <= rank < world:
        raise ValueError(f"rank {rank} is not in a world of {world} processes")
    if batch < world:
        raise ValueError(f"a batch of {batch} samples cannot give each of {world} processes one")
    base, extra = divmod(batch, world)
    return rank * base + min(rank, extra), base + (rank < extra)


def loss_weight(count: int, batch: int, world: int) -> float:
    """The factor on a process's batch-mean loss so that DDP's gradient (the mean over the
    processes) is the gradient of the mean over all ``batch`` samples: ``count * world / batch``.

    With ``n_r`` samples on process r, ``(1 / world) sum_r (n_r world / batch) grad mean_r
    = (1 / batch) sum over all samples``: each sample weighs the same whatever its process.
    """
    return count * world / batch


class EpochBatches(Sampler[list[int]]):
    """The batches of one epoch for one process, from batch ``start_batch`` on.

    Global batch j is samples ``order[j B : (j + 1) B]`` of the epoch's permutation; process
    ``rank`` takes its :func:`rank_share` of it. A ragged tail shorter than B is dropped (a split
    smaller than B is one batch of all its samples).

    :param n: samples in the split; :param batch: the global batch B (all processes together).
    """

    def __init__(
        self, n: int, seed: int, epoch: int, batch: int, rank: int = 0, world: int = 1, start_batch: int = 0
    ) -> None:
        order = np.random.default_rng([seed, epoch]).permutation(n)
        self.global_batch = min(batch, n)
        n_batches = n // self.global_batch if self.global_batch else 0
        offset, count = rank_share(self.global_batch, world, rank) if n_batches else (0, 0)
        self.count = count
        self.batches = [
            order[j * self.global_batch + offset : j * self.global_batch + offset + count].tolist()
            for j in range(start_batch, n_batches)
        ]

    def __iter__(self):
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


def make_loader(
    dataset: ShardDataset, batch: int, workers: int, batches: Sampler | None = None, seed: int = 0
) -> DataLoader:
    """A DataLoader with its own generator: it never draws from the global RNG (which holds the
    model's latent draws and is checkpointed).

    :param batches: a batch sampler (e.g. :class:`EpochBatches`), which then sets the batch size;
        None: the split in order, ``batch`` samples at a time.
    """
    if batches is not None:
        return DataLoader(
            dataset,
            batch_sampler=batches,
            num_workers=workers,
            pin_memory=torch.cuda.is_available(),
            generator=torch.Generator().manual_seed(seed),
            persistent_workers=False,
        )
    return DataLoader(
        dataset,
        batch_size=batch,
        shuffle=False,
        num_workers=workers,
        pin_memory=torch.cuda.is_available(),
        generator=torch.Generator().manual_seed(seed),
        persistent_workers=False,
        drop_last=False,
    )


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


def describe_batch(batch: dict) -> str:
    """'scene-0001#12, scene-0002#3': which samples a batch holds (for error messages)."""
    idx = batch["meta"][:, 2].tolist() if "meta" in batch else ["?"] * len(batch["scene"])
    return ", ".join(f"{s}#{int(i)}" for s, i in zip(batch["scene"], idx))

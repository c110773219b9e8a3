"""Loading shards for training: a seeded, resumable sample order and the DataLoader around it.

The order of epoch ``e`` is a permutation drawn from ``(seed, e)`` alone, so a resumed run
that skips the batches it already consumed sees exactly the samples an uninterrupted run would.
Under DDP each process takes every ``world``-th sample of that order.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from dogmflow.datasets.shards import ShardDataset


class EpochOrder(Sampler[int]):
    """Sample indices of one epoch for one process, from batch ``start_batch`` on.

    :param n: samples in the split; :param batch: per-process batch size.
    """

    def __init__(
        self, n: int, seed: int, epoch: int, batch: int, rank: int = 0, world: int = 1, start_batch: int = 0
    ) -> None:
        order = np.random.default_rng([seed, epoch]).permutation(n)
        mine = order[rank::world]
        usable = (len(mine) // batch) * batch if len(mine) >= batch else len(mine)  # drop a ragged tail
        self.indices = mine[:usable][start_batch * batch :].tolist()

    def __iter__(self):
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def make_loader(
    dataset: ShardDataset, batch: int, workers: int, sampler: Sampler | None = None, seed: int = 0
) -> DataLoader:
    """A DataLoader with its own generator: it never draws from the global RNG (which holds the
    model's latent draws and is checkpointed)."""
    return DataLoader(
        dataset,
        batch_size=batch,
        sampler=sampler,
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

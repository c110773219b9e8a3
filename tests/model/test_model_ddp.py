"""DDP with a global batch that does not divide by the processes: the split and the loss weights."""

from __future__ import annotations

import pytest
import torch
from helpers import free_port

from dogmflow.model.data import EpochBatches, loss_weight, rank_share


def test_an_indivisible_batch_is_split_as_evenly_as_possible():
    shares = [rank_share(18, 8, r) for r in range(8)]
    assert [c for _, c in shares] == [3, 3, 2, 2, 2, 2, 2, 2]
    assert [o for o, _ in shares] == [0, 3, 6, 8, 10, 12, 14, 16]  # contiguous, no gap, no overlap
    assert [rank_share(4, 3, r) for r in range(3)] == [(0, 2), (2, 1), (3, 1)]
    with pytest.raises(ValueError, match="cannot give each of 3 processes"):
        rank_share(2, 3, 0)


def test_the_ranks_batches_together_are_the_single_process_batches():
    one = EpochBatches(23, seed=5, epoch=2, batch=7)
    parts = [EpochBatches(23, seed=5, epoch=2, batch=7, rank=r, world=3) for r in range(3)]
    assert len(one) == 3 and all(len(p) == 3 for p in parts)  # 23 // 7 batches, the tail of 2 dropped
    for j in range(3):
        assert sum((p.batches[j] for p in parts), []) == one.batches[j]
    resumed = EpochBatches(23, seed=5, epoch=2, batch=7, rank=1, world=3, start_batch=2)
    assert resumed.batches == parts[1].batches[2:]


def test_the_loss_weights_make_the_mean_over_processes_the_mean_over_samples():
    losses = torch.tensor([0.3, 1.1, 2.0, 5.0])  # per sample, batch 4 over 3 processes: 2, 1, 1
    per_rank = []
    for r in range(3):
        off, n = rank_share(4, 3, r)
        per_rank.append(losses[off : off + n].mean() * loss_weight(n, 4, 3))
    assert float(sum(per_rank) / 3) == pytest.approx(float(losses.mean()))  # DDP averages over 3


def _ddp_worker(rank: int, world: int, port: int, path: str) -> None:
    import os

    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 1)
    ddp = torch.nn.parallel.DistributedDataParallel(net)
    x = torch.arange(12, dtype=torch.float32).view(4, 3) / 7
    y = torch.tensor([[1.0], [-2.0], [0.5], [3.0]])
    off, n = rank_share(4, world, rank)
    loss = ((ddp(x[off : off + n]) - y[off : off + n]) ** 2).mean()
    (loss * loss_weight(n, 4, world)).backward()
    if rank == 0:
        torch.save([p.grad.clone() for p in net.parameters()], path)
    dist.barrier()
    dist.destroy_process_group()


@pytest.mark.slow
def test_three_processes_with_batch_4_give_the_full_batch_gradient(tmp_path):
    """Real gloo DDP: 2 + 1 + 1 samples, weighted, all-reduced = the gradient of the 4-sample mean."""
    import torch.multiprocessing as mp

    path = str(tmp_path / "grads.pt")
    mp.start_processes(_ddp_worker, args=(3, free_port(), path), nprocs=3, start_method="spawn")
    ddp_grads = torch.load(path)
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 1)
    x = torch.arange(12, dtype=torch.float32).view(4, 3) / 7
    y = torch.tensor([[1.0], [-2.0], [0.5], [3.0]])
    ((net(x) - y) ** 2).mean().backward()
    for got, want in zip(ddp_grads, (p.grad for p in net.parameters())):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    # without the weights the 1-sample processes would count twice as much: a different gradient
    unweighted = (
        sum(
            torch.autograd.grad(((net(x[o : o + n]) - y[o : o + n]) ** 2).mean(), net.weight)[0]
            for o, n in (rank_share(4, 3, r) for r in range(3))
        )
        / 3
    )
    assert not torch.allclose(unweighted, ddp_grads[0], atol=1e-4)

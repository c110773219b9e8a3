"""Which heads learn: per head, the gradient of the training loss on its last convolution, over
N training batches, at one or more checkpoints of a run.

For every head (``veh_head``, ``flow_head``, ``det_head``, ``ogm_head``), at each checkpoint, the
gradient with respect to that head's last convolution (weight and bias) on each of N batches of 2
training samples (drawn at random, seed 0, the same batches at every checkpoint), on the
posterior path as in training. Reported per head and checkpoint:

- ``agreement``: the norm of the mean gradient over the mean of the norms (1: every batch pushes
  the same way; about 1/sqrt(N): the pushes cancel);
- ``weight_abs_mean``: how far the last convolution has moved from its start (0 for a residual
  head, ``network.prior``);
- between consecutive checkpoints, ``cos_mean_grad``: the cosine of their mean gradients. Near -1
  with a strong agreement: the batches agree, yet the direction reverses from one checkpoint to
  the next, so Adam is stepping back and forth across a minimum of that layer.

Usage: ``python docs/results/ladder/head_gradients.py STORE CHECKPOINT [CHECKPOINT ...]
[--batches 8] [--out F.json]`` (one torch thread).
"""

from __future__ import annotations

import argparse
import json
import subprocess

import torch
from torch.utils.data import default_collate

from dogmflow.datasets.shards import ShardDataset
from dogmflow.model.checkpoint import resolve_checkpoint
from dogmflow.model.predict import load_forecaster

HEADS = ("veh_head", "flow_head", "det_head", "ogm_head")


def _last_conv(model: torch.nn.Module, head: str) -> list[torch.Tensor]:
    out = getattr(model, head).out
    return [out.weight, out.bias]


def mean_gradients(checkpoint: str, batches: list[dict]) -> dict[str, dict]:
    """Per head: the mean gradient <parameters> over the batches, the agreement, the weights' size."""
    model = load_forecaster(checkpoint).train()
    torch.manual_seed(0)  # the same latent draws at every checkpoint
    heads = [h for h in HEADS if getattr(model, h, None) is not None]  # a head switched off has none
    grads: dict[str, list[torch.Tensor]] = {h: [] for h in heads}
    for batch in batches:
        model.zero_grad(set_to_none=True)
        model.loss(model(batch), batch)["total"].backward()
        for h in heads:
            grads[h].append(torch.cat([p.grad.flatten() for p in _last_conv(model, h)]))
    report = {}
    for h, g in grads.items():
        g = torch.stack(g)  # <N, parameters>
        mean = g.mean(0)
        report[h] = {
            "mean_grad": mean,
            "agreement": float(mean.norm() / g.norm(dim=1).mean().clamp_min(1e-30)),
            "weight_abs_mean": float(_last_conv(model, h)[0].detach().abs().mean()),
        }
    return report


def head_gradients(store: str, checkpoints: list[str], n_batches: int) -> dict:
    data = ShardDataset(store, "train")
    if len(data) < 2 * n_batches:
        raise ValueError(f"{store}: {len(data)} train samples, too few for {n_batches} batches of 2")
    picks = torch.randperm(len(data), generator=torch.Generator().manual_seed(0))[: 2 * n_batches]
    batches = [default_collate([data[i] for i in pair]) for pair in picks.view(-1, 2).tolist()]
    per_ckpt = [mean_gradients(c, batches) for c in checkpoints]
    heads = {}
    for h in per_ckpt[0]:
        rows = [
            {"agreement": r[h]["agreement"], "weight_abs_mean": r[h]["weight_abs_mean"]} for r in per_ckpt
        ]
        for prev, cur, row in zip(per_ckpt, per_ckpt[1:], rows[1:]):
            row["cos_mean_grad"] = float(
                torch.nn.functional.cosine_similarity(prev[h]["mean_grad"], cur[h]["mean_grad"], dim=0)
            )
        heads[h] = rows
    return {"batches": n_batches, "chance_agreement": n_batches**-0.5, "heads": heads}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store")
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--batches", type=int, default=8)
    parser.add_argument("--out")
    args = parser.parse_args()
    torch.set_num_threads(1)
    checkpoints = [resolve_checkpoint(c) for c in args.checkpoints]
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    result = {"commit": commit, "store": args.store, "checkpoints": checkpoints}
    result.update(head_gradients(args.store, checkpoints, args.batches))
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()

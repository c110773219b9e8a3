"""Benchmark of the forecasting network: size, forward latency, training throughput, memory.

Figures (the last line is one JSON object):

- ``params``: trainable parameters (paper: 9.4 M);
- ``forward_ms_b1``: median forward pass at batch 1 on 240 x 240 (eval, mean of P, warps
  included); the goal is <= 400 ms on this CPU and <= 10 ms on an H100 (paper: 35 ms on a V100);
- ``train_samples_per_s``: samples per second of full training steps (forward with the
  posterior, all loss terms, backward, Adam) at batch 2 on CPU, 18 on a GPU (goal >= 60 there);
- ``peak_rss_mb`` (process), ``peak_gpu_mb`` (GPU only), ``device``;
- per-stage forward times (encoder + ConvLSTMs, sGRU rollout, heads + warps) to see where it goes;
- ``peak_matmul_gflop_per_s``, ``peak_conv_gflop_per_s``: the same torch on a 2048^2 matmul and a
  large 3x3 convolution, in the same run, and ``train_share_of_conv_peak``: the training step's
  GFLOP/s against the latter. A shared VM's speed changes from day to day, so compare figures
  of one run, or ratios.

On a GPU, forwards run in bf16 autocast; ``--compile`` wraps the model in ``torch.compile`` and
``--channels-last`` switches the memory format, so that each can be reported against the plain run.

``--grid 120`` runs the same network on a 120 x 120 grid of 0.5 m cells (the same 60 m; every
convolution then covers a quarter of the cells, so about a quarter of the work): a CPU-sized
variant, reported under its own ``grid``; the paper's 240 x 240 at 0.25 m is the default.
``flops_*`` count the multiply-adds x 2 of one forward at batch 1 and one training step
(torch.utils.flop_counter), so that a time can be read against the machine's peak (the figures
measured on the project's machines: docs/results/model-throughput/).

Usage: ``python bench/model.py [--quick] [--device cuda] [--compile] [--channels-last] [--grid N]``.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time

import torch

from dogmflow.datasets.grid import SAMPLE_GRID, GridSpec
from dogmflow.model.config import ForecastConfig
from dogmflow.model.network import DogmFlowNet
from dogmflow.model.registry import count_parameters


def random_batch(B: int, device: torch.device, n: int = 240) -> dict:
    g = torch.Generator().manual_seed(0)
    P = torch.rand(B, 3, 4, n, n, generator=g)
    P = P / P.sum(2, keepdim=True)
    fut = (torch.rand(B, 5, n, n, generator=g) > 0.98).float()
    ogm = torch.rand(B, 5, 4, n, n, generator=g)
    batch = {
        "inputs": torch.cat(
            [
                P[:, :, [3, 1, 2]],
                torch.randn(B, 3, 2, n, n, generator=g),
                torch.rand(B, 3, 1, n, n, generator=g),
            ],
            2,
        ),
        "det": (torch.rand(B, 2, n, n, generator=g) > 0.98).float(),
        "fut_veh": fut,
        "fut_flow": torch.randn(B, 5, 2, n, n, generator=g) * fut[:, :, None],
        "fut_ogm": (ogm / ogm.sum(2, keepdim=True))[:, :, :3],
    }
    return {k: v.to(device) for k, v in batch.items()}


def count_flops(net: torch.nn.Module, batch: dict, backward: bool = False) -> int:
    """FLOPs (2 per multiply-add) of one forward, or one forward + backward, of ``net``."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        if backward:
            net.loss(net(batch), batch)["total"].backward()
            net.zero_grad(set_to_none=True)
        else:
            with torch.no_grad():
                net(batch)
    return counter.get_total_flops()


def timed(fn, reps: int, device: torch.device) -> list[float]:
    out = []
    for _ in range(reps):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        out.append(time.perf_counter() - start)
    return out


def machine_peak_gflop_per_s(device: torch.device, reps: int) -> dict:
    """What this machine's torch reaches on work that suits it best, in the same run: a 2048^2
    fp32 matmul, and a 3x3 convolution of 128 -> 128 channels on 2 x 60 x 60 (a shape of the
    network's middle levels, big enough for oneDNN's best kernels). The network's GFLOP/s read
    against these say how much a rewrite that computes the same could still gain."""
    a = torch.randn(2048, 2048, device=device)
    conv = torch.nn.Conv2d(128, 128, 3, padding=1).to(device)
    x = torch.randn(2, 128, 60, 60, device=device)
    conv_flop = 2 * 128 * 128 * 9 * 2 * 60 * 60
    with torch.inference_mode():
        for _ in range(2):
            a @ a
            conv(x)
        mm = statistics.median(timed(lambda: a @ a, reps, device))
        cv = statistics.median(timed(lambda: conv(x), reps, device))
    return {
        "peak_matmul_gflop_per_s": round(2 * 2048**3 / mm / 1e9, 1),
        "peak_conv_gflop_per_s": round(conv_flop / cv / 1e9, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (about a minute on 2 CPU cores)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--compile", action="store_true", help="torch.compile the model")
    ap.add_argument("--channels-last", action="store_true", help="channels-last memory format")
    ap.add_argument("--grid", type=int, default=240, help="cells per side over the same 60 m (240: paper)")
    args = ap.parse_args()
    device = torch.device(args.device)
    gpu = device.type == "cuda"
    reps, warm = (3, 1) if args.quick else (10, 2)
    torch.manual_seed(0)
    n = args.grid
    grid = GridSpec(n, n, SAMPLE_GRID.extent_m[0] / n)
    net = DogmFlowNet(ForecastConfig(), grid).to(device)
    params = count_parameters(net)["total"]
    if args.channels_last:
        net = net.to(memory_format=torch.channels_last)
    model = torch.compile(net) if args.compile else net
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=gpu)

    figures: dict = {
        "params": params,
        "device": torch.cuda.get_device_name(device) if gpu else f"cpu ({torch.get_num_threads()} threads)",
        "compile": args.compile,
        "channels_last": args.channels_last,
        "grid": f"{n}x{n} @ {grid.resolution:g} m",
        "threads": torch.get_num_threads(),
    }
    b1 = random_batch(1, device, n)
    figures["flops_forward_b1_g"] = round(count_flops(net.eval(), b1) / 1e9, 1)
    net.eval()
    with torch.inference_mode(), autocast:
        for _ in range(warm):
            model(b1)
        figures["forward_ms_b1"] = round(1e3 * statistics.median(timed(lambda: model(b1), reps, device)), 1)
        # where the time goes (eager, not compiled)
        h, skips = net.encode_past(b1["inputs"])
        z = net.present(h)[0]
        fut = net.rollout(h, z)
        stages = {
            "encode_ms": lambda: net.encode_past(b1["inputs"]),
            "rollout_ms": lambda: net.rollout(h, z),
            "heads_warps_ms": lambda: net.decode(fut, skips, net.prior(b1)),
        }
        for name, fn in stages.items():
            figures[name] = round(1e3 * statistics.median(timed(fn, reps, device)), 1)

    B = 18 if gpu else 2
    batch = random_batch(B, device, n)
    net.train()
    figures["flops_train_step_g"] = round(count_flops(net, batch, backward=True) / 1e9, 1)
    optimizer = torch.optim.Adam(net.parameters(), lr=3e-4, weight_decay=3e-7)

    def step() -> None:
        with autocast:
            out = model(batch)
        terms = net.loss(out, batch)
        optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        optimizer.step()

    for _ in range(warm):
        step()
    if gpu:
        torch.cuda.reset_peak_memory_stats(device)
    step_s = statistics.median(timed(step, reps, device))
    figures["train_batch"] = B
    figures["train_step_s"] = round(step_s, 3)
    figures["train_samples_per_s"] = round(B / step_s, 2)
    figures["train_gflop_per_s"] = round(figures["flops_train_step_g"] / step_s, 1)
    forward_s = figures["forward_ms_b1"] / 1e3
    figures["forward_gflop_per_s"] = round(figures["flops_forward_b1_g"] / forward_s, 1)
    figures.update(machine_peak_gflop_per_s(device, max(reps, 5)))
    figures["train_share_of_conv_peak"] = round(
        figures["train_gflop_per_s"] / figures["peak_conv_gflop_per_s"], 2
    )
    if gpu:
        figures["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated(device) / 2**20, 1)
    figures["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    for key, value in figures.items():
        print(f"{key:>22}: {value}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()

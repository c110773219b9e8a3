"""``python -m dogmflow.model.baselines [--time]``: parameter counts (and CPU forward time) at the
default configs."""

from __future__ import annotations

import argparse
import time

import torch

from . import build_prednet, build_predrnn, n_parameters


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--time", action="store_true", help="time one eval forward at batch 1 on 240 x 240")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    models = {
        "prednet (4 ch)": build_prednet(),
        "predrnn (4 ch)": build_predrnn(channels=4),
        "predrnn (6 ch)": build_predrnn(channels=6),
    }
    batch = {"inputs": torch.rand(1, 3, 6, 240, 240, device=args.device)}
    for name, model in models.items():
        line = f"{name}: {n_parameters(model) / 1e6:.2f} M parameters"
        if args.time:
            model = model.to(args.device).eval()
            with torch.no_grad():
                model(batch)  # warm-up
                if args.device.startswith("cuda"):
                    torch.cuda.synchronize()
                start = time.perf_counter()
                model(batch)
                if args.device.startswith("cuda"):
                    torch.cuda.synchronize()
            line += f", forward {1000 * (time.perf_counter() - start):.0f} ms ({args.device})"
        print(line, flush=True)


if __name__ == "__main__":
    main()

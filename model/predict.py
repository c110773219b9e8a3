"""Inference on stored samples (``dogmflow predict``): grids as .npz, the Fig. 5 panel and a GIF."""

from __future__ import annotations

import json
import os

import numpy as np
import torch

from dogmflow.datasets.shards import ShardDataset, store_grid

from .checkpoint import check_trained_grid, load_config, load_weights, resolve_checkpoint
from .panels import write_panel
from .registry import build_model

OUTPUT_KEYS = ("det", "veh", "flow", "ogm", "w_veh", "w_dyn")


def load_forecaster(checkpoint: str, device: str | torch.device = "cpu") -> torch.nn.Module:
    """The network of a run or checkpoint folder, weights loaded (safetensors), in eval mode."""
    model = build_model(load_config(checkpoint))
    load_weights(model, checkpoint)
    return model.to(device).eval()


def pick_index(data: ShardDataset, scene: str | None, index: int | None) -> int:
    """A split-wide sample index from ``--scene`` / ``--index``."""
    if scene is None:
        if index is None:
            raise ValueError("give --index or --scene")
        if not 0 <= index < len(data):
            raise IndexError(f"--index {index} outside the split's {len(data)} samples")
        return index
    members = [k for k, entry in enumerate(data._index) if entry.scene == scene]
    if not members:
        raise ValueError(f"scene {scene!r} is not in split {data.split!r}")
    k = len(members) // 2 if index is None else index
    if not 0 <= k < len(members):
        raise IndexError(f"--index {k} outside scene {scene}'s {len(members)} samples")
    return members[k]


@torch.no_grad()
def predict(
    checkpoint: str,
    store: str,
    out_dir: str,
    split: str = "val",
    scene: str | None = None,
    index: int | None = None,
    samples: int = 0,
) -> list[str]:
    """Predict one sample; write ``<scene>_<i>.npz`` (+ ``.png``, ``.gif``) and K sampled futures.

    :return: the paths written.
    """
    check_trained_grid(checkpoint, store_grid(store))
    model = load_forecaster(checkpoint)
    arch = getattr(model, "arch", load_config(checkpoint).arch)
    data = ShardDataset(store, split)
    k = pick_index(data, scene, index)
    item = data[k]
    batch = {key: (v[None] if torch.is_tensor(v) else [v]) for key, v in item.items()}
    out = model(batch)
    os.makedirs(out_dir, exist_ok=True)
    stem = os.path.join(out_dir, f"{item['scene']}_{int(item['meta'][2]):03d}")
    pred = {key: out[key][0].float().numpy() for key in OUTPUT_KEYS if key in out}
    np.savez_compressed(stem + ".npz", **pred)
    sample = {key: v.numpy() for key, v in item.items() if torch.is_tensor(v)}
    title = f"{arch} on {split}/{item['scene']} sample {int(item['meta'][2])} (mean of P)"
    write_panel(stem + ".png", sample, pred, title=title, gif=stem + ".gif")
    written = [stem + ".npz", stem + ".png", stem + ".gif"]
    if samples and getattr(model, "arch", "") == "dogmflow":  # the baselines are deterministic
        draws = model.draw_futures(batch, samples)
        np.savez_compressed(
            stem + f"_samples{samples}.npz",
            **{
                key: torch.stack([d[key][0] for d in draws]).numpy() for key in OUTPUT_KEYS if key in draws[0]
            },
        )
        written.append(stem + f"_samples{samples}.npz")
        for s, d in enumerate(draws[:3]):  # pictures of the first few draws
            path = stem + f"_sample{s}.png"
            write_panel(
                path,
                sample,
                {key: d[key][0].numpy() for key in OUTPUT_KEYS if key in d},
                title=f"{title[:-11]}(z ~ P, draw {s})",
            )
            written.append(path)
    with open(os.path.join(out_dir, "predict_config.json"), "w") as f:
        json.dump(
            {
                "checkpoint": resolve_checkpoint(checkpoint),
                "store": os.path.abspath(store),
                "split": split,
                "sample": k,
                "scene": item["scene"],
                "samples": samples,
                "model": load_config(checkpoint).to_dict(),
            },
            f,
            indent=1,
        )
    return written

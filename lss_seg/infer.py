"""Inference: S, the vehicle probability of every keyframe on the model's BEV grid."""

from __future__ import annotations

import numpy as np
import torch

from .data import ImageCache, KeyframeRecord, camera_inputs, load_bev_grids, to_model_args
from .model import LiftSplatShoot


@torch.no_grad()
def predict_keyframe(model: LiftSplatShoot, record: KeyframeRecord, cache: ImageCache) -> np.ndarray:
    """S of one keyframe (test-time image geometry).

    :return: <np.float32: H, W> vehicle probability on ``model.cfg.bev_grid`` (ego frame of the keyframe).
    """
    cfg = model.cfg
    batch = {k: torch.from_numpy(v)[None] for k, v in camera_inputs(record, cfg, cache, rng=None).items()}
    if cfg.use_dogm:
        batch["dogm"] = torch.from_numpy(load_bev_grids(record, cfg)[0])[None]
    model.eval()
    logits = model(*to_model_args(batch))
    s = logits[0, 0].sigmoid().numpy().astype(np.float32)
    if not np.isfinite(s).all():
        raise FloatingPointError(f"scene {record.scene}, keyframe {record.index}: non-finite S")
    return s

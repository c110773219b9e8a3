"""S online: the LSS network on one keyframe's cameras (and, if it was trained with them, its DOGM).

The same inputs as ``dogmflow infer-lss`` (:func:`lss_seg.infer.predict_keyframe`): the test-time
camera geometry of :func:`lss_seg.data.camera_inputs`, the DOGM block-averaged onto the BEV grid
as :func:`lss_seg.data.load_bev_grids` does, but from the filter's grids in memory, not a file.
Images are decoded into a cache that lives for one keyframe only: nothing grows with the log.
"""

from __future__ import annotations

import numpy as np
import torch

from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.records import Frame
from dogmflow.lss_seg.data import DOGM_FILL, ImageCache, KeyframeRecord, block_average, camera_inputs


def load_lss(lss_run: str | torch.nn.Module, device: torch.device):
    """(model in eval mode on ``device``, its LssConfig) from a run / checkpoint folder, or a model."""
    if isinstance(lss_run, torch.nn.Module):
        return lss_run.to(device).eval(), lss_run.cfg
    from dogmflow.lss_seg.train import load_checkpoint

    model, cfg, _ = load_checkpoint(lss_run)
    return model.to(device).eval(), cfg


def missing_cameras(frame: Frame, cameras: tuple[str, ...]) -> list[str]:
    """The channels of ``cameras`` that ``frame`` has no record of."""
    return [c for c in cameras if c not in frame.cameras]


@torch.no_grad()
def s_of_keyframe(
    model, cfg, frame: Frame, P: np.ndarray, dogm_grid: GridSpec, device: torch.device
) -> np.ndarray:
    """S of one keyframe.

    :param P: <np.float32: 4, H, W> the filter's [free, stat, dyn, unk] at this sweep (used when
        the LSS was trained with the DOGM).
    :return: <np.float32: h, w> vehicle probability on ``cfg.bev_grid``, ego frame of the keyframe.
    :raises DatasetError: a camera record or image is missing or unreadable (named).
    """
    record = KeyframeRecord(
        scene=frame.scene,
        index=-1,
        token=frame.token,
        global_from_ego=frame.global_from_ego,
        cameras=dict(frame.cameras),
    )
    try:
        inputs = camera_inputs(record, cfg, ImageCache(cfg.cache_scale), rng=None)
    except (DatasetError, OSError) as exc:  # an image file missing, truncated or undecodable
        raise DatasetError(f"scene {frame.scene}, keyframe {frame.token}: camera image: {exc}") from exc
    names = ("images", "intrinsics", "ego_from_camera", "post_rot", "post_trans")
    args = [torch.from_numpy(inputs[n])[None].to(device) for n in names]
    dogm = None
    if cfg.use_dogm:
        bev = block_average(P, dogm_grid, cfg.bev_grid, DOGM_FILL)[[3, 1, 2]]
        dogm = torch.from_numpy(bev)[None].to(device)
    logits = model(*args, dogm)
    s = logits[0, 0].sigmoid().float().cpu().numpy().astype(np.float32)
    if not np.isfinite(s).all():
        raise FloatingPointError(f"scene {frame.scene}, keyframe {frame.token}: non-finite S")
    return s

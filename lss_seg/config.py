"""The LSS stage's settings: ONE dataclass of defaults, saved whole (JSON) with every checkpoint.

Defaults follow Philion & Fidler (2020) where the paper (Asghar et al., §IV-A.2) says nothing:
128 x 352 input images, depth bins 4-45 m at 1 m, a 200 x 200 BEV grid at 0.5 m (100 m: the 60 m
sample crop plus a second of ego motion fits with room to spare).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from dogmflow.datasets import settings
from dogmflow.datasets.grid import GridSpec

CAMERAS = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")


@dataclass(frozen=True)
class LssConfig:
    # -- input images ---------------------------------------------------------------------------
    cameras: tuple[str, ...] = CAMERAS  # channels fed to the network, in this order
    image_h: int = 128  # network input height, pixels (after resize + crop)
    image_w: int = 352  # network input width, pixels
    cache_scale: float = 0.25  # images are decoded once and kept at this fraction of the original size
    # -- augmentation (training only; the frustum follows every one of these) --------------------
    aug_resize: tuple[float, float] = (
        0.193,
        0.225,
    )  # resize factor range w.r.t. the original image (352/1600 = 0.22)
    aug_rotate_deg: float = 5.4  # rotation range +- degrees, about the crop's centre
    aug_flip: bool = True  # random horizontal flip
    aug_crop_h_frac: tuple[float, float] = (0.0, 0.22)  # share of the resized height cut from the top (sky)
    test_resize: float = 0.22  # validation / inference resize factor
    test_crop_h_frac: float = 0.11  # validation / inference top cut (centre of the training range)
    # -- lift -----------------------------------------------------------------------------------
    depth_min_m: float = 4.0  # first depth bin centre along the optical axis, metres
    depth_max_m: float = 45.0  # last depth bin centre, metres (exclusive upper bound)
    depth_step_m: float = 1.0  # bin width, metres
    context_channels: int = 64  # C: per-pixel feature channels that are lifted
    encoder: str = "efficientnet-b0"  # image trunk: 'efficientnet-b0' (the paper's) or 'tiny' (tests only)
    encoder_weights: str = ""  # optional local weights file for the trunk (never downloaded)
    downsample: int = 16  # feature stride of the image trunk: the frustum is sampled at this stride
    # -- splat / BEV ----------------------------------------------------------------------------
    bev_rows: int = 200  # BEV grid rows (along x, forward = row 0)
    bev_cols: int = 200  # BEV grid columns (along y, left = column 0)
    bev_resolution_m: float = 0.5  # BEV cell edge, metres
    z_min_m: float = -10.0  # points below this height (ego frame) are dropped
    z_max_m: float = 10.0  # and above this one: one vertical bin, as LSS
    # -- fusion ---------------------------------------------------------------------------------
    use_dogm: bool = (
        True  # concatenate DOGM [unk, stat, dyn] to the pooled camera features (False: --no-dogm)
    )
    bev_channels: int = 64  # width of the BEV encoder's first stage (doubles per stage)
    # -- training -------------------------------------------------------------------------------
    pos_weight: float = 2.13  # BCE weight of vehicle cells (LSS's value)
    lr: float = 1e-3  # Adam learning rate
    weight_decay: float = 1e-7  # Adam weight decay
    batch_size: int = 2  # keyframes per step
    steps: int = 2000  # optimiser steps
    grad_clip: float = 5.0  # max gradient norm
    val_every: int = 200  # steps between validations (and checkpoints)
    bev_image_every: int = 100  # steps between BEV images in TensorBoard
    seed: int = 0  # torch / numpy / python RNG seed
    threads: int = 1  # torch intra-op threads (the machine is shared)

    def __post_init__(self) -> None:
        if self.image_h % self.downsample or self.image_w % self.downsample:
            raise ValueError(
                f"image {self.image_h}x{self.image_w} must divide by the trunk stride {self.downsample}"
            )
        if not self.depth_max_m > self.depth_min_m > 0 or not self.depth_step_m > 0:
            raise ValueError(f"need 0 < depth_min_m < depth_max_m and depth_step_m > 0, got {self}")
        if self.encoder not in ("efficientnet-b0", "tiny"):
            raise ValueError(f"encoder must be 'efficientnet-b0' or 'tiny', got {self.encoder!r}")
        if not self.cameras:
            raise ValueError("at least one camera is needed")
        if self.encoder_weights and self.encoder != "efficientnet-b0":
            raise ValueError(
                f"encoder weights {self.encoder_weights!r} are EfficientNet-B0's, and the encoder is "
                f"{self.encoder!r}: give --set lss.encoder=efficientnet-b0, or no weights"
            )

    @property
    def bev_grid(self) -> GridSpec:
        """The S grid (its own GridSpec: ego-centric, as every BEV grid in dogmflow)."""
        return GridSpec(self.bev_rows, self.bev_cols, self.bev_resolution_m)

    @property
    def n_depth(self) -> int:
        """D, number of depth bins."""
        return len(self.depth_bins())

    def depth_bins(self) -> list[float]:
        """Bin centres in metres: depth_min_m, depth_min_m + step, ... < depth_max_m."""
        n = int(round((self.depth_max_m - self.depth_min_m) / self.depth_step_m))
        return [self.depth_min_m + i * self.depth_step_m for i in range(n)]

    @property
    def feature_hw(self) -> tuple[int, int]:
        """(h, w) of the trunk's feature map = of the frustum's pixel lattice."""
        return (self.image_h // self.downsample, self.image_w // self.downsample)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["bev_grid"] = self.bev_grid.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "the LSS config") -> LssConfig:
        """Rejects an unknown key; ``bev_grid`` (derived, saved by :meth:`to_dict`) is dropped."""
        return settings.from_dict(cls, d, where, ignore=("bev_grid",))

    def updated(self, **changes: Any) -> LssConfig:
        """A copy with ``changes`` (None values are ignored: unset CLI options)."""
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

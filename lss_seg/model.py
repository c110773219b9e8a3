"""The network: image trunk -> lift (depth distribution x context) -> splat -> BEV encoder fused
with the DOGM states [unk, stat, dyn] -> vehicle logits on the BEV grid.

Philion & Fidler (2020), with the fusion of Asghar et al. §IV-A.2: the pooled camera features and
the DOGM states, both on :attr:`LssConfig.bev_grid`, are concatenated channel-wise before the BEV
encoder. ``use_dogm=False`` is the cameras-only ablation (the original LSS).
"""

from __future__ import annotations

import logging
import os

import torch
import torch.nn.functional as F
from torch import nn

from .config import LssConfig
from .geometry.frustum import frustum_lattice, frustum_to_ego
from .splat import splat

log = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
N_DOGM = 3  # [unk, stat, dyn]


def conv_block(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    """3x3 conv, GroupNorm (steady at batch sizes of 1-2, unlike BatchNorm), ReLU."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False),
        nn.GroupNorm(min(8, c_out), c_out),
        nn.ReLU(inplace=True),
    )


def load_weights_file(path: str) -> dict[str, torch.Tensor]:
    """A state dict from a local file, loaded safely (safetensors, or ``torch.load(weights_only=True)``)."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"encoder weights file not found: {path}")
    if path.endswith(".safetensors"):
        from safetensors.torch import load_file

        return load_file(path)
    return torch.load(path, map_location="cpu", weights_only=True)


class ImageTrunk(nn.Module):
    """Per-pixel depth logits and context features at stride 16.

    ``efficientnet-b0``: EfficientNet-B0 (built from its architecture, never downloaded), its
    stride-32 endpoint upsampled and joined with the stride-16 one, as LSS does. ``tiny``: four
    strided convolutions, for tests.
    """

    def __init__(self, cfg: LssConfig) -> None:
        super().__init__()
        self.kind = cfg.encoder
        out = cfg.n_depth + cfg.context_channels
        if cfg.encoder == "efficientnet-b0":
            from efficientnet_pytorch import EfficientNet

            self.net = EfficientNet.from_name("efficientnet-b0")
            del self.net._conv_head, self.net._bn1, self.net._fc  # the classifier head is not used
            if cfg.encoder_weights:
                missing, unexpected = self.net.load_state_dict(
                    load_weights_file(cfg.encoder_weights), strict=False
                )
                log.info(
                    "encoder weights %s: %d missing, %d unexpected keys",
                    cfg.encoder_weights,
                    len(missing),
                    len(unexpected),
                )
            self.up = nn.Sequential(conv_block(320 + 112, 256), conv_block(256, 256))
            self.head = nn.Conv2d(256, out, 1)
        else:
            self.net = nn.Sequential(
                conv_block(3, 16, 2), conv_block(16, 32, 2), conv_block(32, 32, 2), conv_block(32, 64, 2)
            )
            self.head = nn.Conv2d(64, out, 1)

    def _effnet(self, x: torch.Tensor) -> torch.Tensor:
        net = self.net
        x = net._swish(net._bn0(net._conv_stem(x)))
        ends, prev = [], x
        for i, block in enumerate(net._blocks):
            rate = net._global_params.drop_connect_rate * i / len(net._blocks)
            x = block(x, drop_connect_rate=rate)
            if prev.shape[2] > x.shape[2]:  # resolution drops: keep the last map of each stride
                ends.append(prev)
            prev = x
        ends.append(x)
        s16, s32 = ends[-2], ends[-1]
        s32 = F.interpolate(s32, size=s16.shape[2:], mode="bilinear", align_corners=False)
        return self.up(torch.cat([s16, s32], dim=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """<B, 3, H, W> normalised images -> <B, D + C, H/16, W/16>."""
        return self.head(self._effnet(x) if self.kind == "efficientnet-b0" else self.net(x))


class BevEncoder(nn.Module):
    """A small U-Net on the BEV grid: two downsamplings, skip connections, one logit per cell."""

    def __init__(self, c_in: int, width: int) -> None:
        super().__init__()
        self.stem = nn.Sequential(conv_block(c_in, width), conv_block(width, width))
        self.down1 = nn.Sequential(conv_block(width, 2 * width, 2), conv_block(2 * width, 2 * width))
        self.down2 = nn.Sequential(conv_block(2 * width, 4 * width, 2), conv_block(4 * width, 4 * width))
        self.up1 = conv_block(4 * width + 2 * width, 2 * width)
        self.up0 = conv_block(2 * width + width, width)
        self.out = nn.Conv2d(width, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x0 = self.stem(x)
        x1 = self.down1(x0)
        x2 = self.down2(x1)
        y = self.up1(
            torch.cat([F.interpolate(x2, size=x1.shape[2:], mode="bilinear", align_corners=False), x1], 1)
        )
        y = self.up0(
            torch.cat([F.interpolate(y, size=x0.shape[2:], mode="bilinear", align_corners=False), x0], 1)
        )
        return self.out(y)


class LiftSplatShoot(nn.Module):
    """Camera images (+ DOGM states) -> vehicle logits <B, 1, H, W> on ``cfg.bev_grid``."""

    def __init__(self, cfg: LssConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.bev_grid
        self.trunk = ImageTrunk(cfg)
        self.register_buffer("lattice", frustum_lattice(cfg), persistent=False)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.bev = BevEncoder(cfg.context_channels + (N_DOGM if cfg.use_dogm else 0), cfg.bev_channels)

    def lift(self, images: torch.Tensor) -> torch.Tensor:
        """<B, N, 3, H, W> float images in [0, 1] -> features <B, N, D, h, w, C> (depth prob x context)."""
        b, n = images.shape[:2]
        x = (images.flatten(0, 1) - self.mean) / self.std
        y = self.trunk(x)
        d = self.cfg.n_depth
        depth = y[:, :d].softmax(dim=1)
        context = y[:, d:]
        feats = depth[:, :, None] * context[:, None]  # BN, D, C, h, w
        return feats.view(b, n, d, self.cfg.context_channels, *feats.shape[3:]).permute(0, 1, 2, 4, 5, 3)

    def forward(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        ego_from_camera: torch.Tensor,
        post_rot: torch.Tensor,
        post_trans: torch.Tensor,
        dogm: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Vehicle logits.

        :param images: <torch.float32: B, N, 3, H, W> RGB in [0, 1] (augmented network input).
        :param intrinsics, ego_from_camera, post_rot, post_trans: see
            :func:`~lss_seg.geometry.frustum.frustum_to_ego`.
        :param dogm: <torch.float32: B, 3, H_bev, W_bev> [unk, stat, dyn] on the BEV grid
            (required when ``cfg.use_dogm``, ignored otherwise).
        :return: <torch.float32: B, 1, H_bev, W_bev> logits.
        """
        cfg = self.cfg
        if images.dim() != 5 or images.shape[2] != 3 or tuple(images.shape[3:]) != (cfg.image_h, cfg.image_w):
            raise ValueError(
                f"images must be <B, N, 3, {cfg.image_h}, {cfg.image_w}>, got {tuple(images.shape)}"
            )
        feats = self.lift(images)
        points = frustum_to_ego(self.lattice, intrinsics, ego_from_camera, post_rot, post_trans)
        bev = splat(feats, points, self.grid, (cfg.z_min_m, cfg.z_max_m))
        if cfg.use_dogm:
            want = (images.shape[0], N_DOGM) + self.grid.shape
            if dogm is None or tuple(dogm.shape) != want:
                raise ValueError(
                    f"the fused model needs dogm <{', '.join(map(str, want))}>, got "
                    f"{None if dogm is None else tuple(dogm.shape)}"
                )
            bev = torch.cat([bev, dogm.to(bev.dtype)], dim=1)
        return self.bev(bev)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())

"""Splat: sum-pool lifted camera features into the BEV grid's cells ("voxel pooling", one z bin).

Cell indices come from :meth:`datasets.grid.GridSpec.cell_index` (the one axis convention), on
the points' float64 coordinates; the features are summed with ``index_add_`` (the same result as
LSS's cumulative-sum trick, and differentiable w.r.t. the features). :func:`splat_reference` is
the naive per-point loop the fast path is tested against.
"""

from __future__ import annotations

import numpy as np
import torch

from dogmflow.datasets.grid import GridSpec


def bev_flat_index(points: torch.Tensor, grid: GridSpec, z_range: tuple[float, float]) -> torch.Tensor:
    """Flat BEV index ``b * H * W + r * W + c`` of every point, -1 where it falls outside.

    :param points: <torch.float: B, ..., 3> ego (x, y, z) metres, batch first.
    :param z_range: (z_min, z_max) metres: points outside [z_min, z_max) are dropped.
    :return: <torch.int64: B * prod(...)> in the order of ``points.reshape(-1, 3)``.
    """
    if points.shape[-1] != 3:
        raise ValueError(f"points must end in 3 (x, y, z), got {tuple(points.shape)}")
    b = points.shape[0]
    p = points.detach().reshape(b, -1, 3).to(torch.float64).cpu().numpy()
    r, c, inside = grid.cell_index(p[..., 0], p[..., 1])
    inside &= (p[..., 2] >= z_range[0]) & (p[..., 2] < z_range[1])
    h, w = grid.shape
    flat = np.arange(b)[:, None] * (h * w) + r * w + c
    flat = np.where(inside, flat, -1)
    return torch.from_numpy(flat.reshape(-1)).to(points.device)


def splat(
    features: torch.Tensor, points: torch.Tensor, grid: GridSpec, z_range: tuple[float, float]
) -> torch.Tensor:
    """Sum of the features of the points in every BEV cell.

    :param features: <torch.float32: B, N, D, h, w, C> lifted features.
    :param points: <torch.float: B, N, D, h, w, 3> their ego-frame positions, metres.
    :return: <torch.float32: B, C, H, W> on ``grid``.
    """
    if features.shape[:-1] != points.shape[:-1]:
        raise ValueError(
            f"features {tuple(features.shape)} and points "
            f"{tuple(points.shape)} must agree but for the last axis"
        )
    b, c = features.shape[0], features.shape[-1]
    h, w = grid.shape
    flat = bev_flat_index(points, grid, z_range)
    keep = flat >= 0
    src = features.reshape(-1, c)[keep]
    out = features.new_zeros((b * h * w, c)).index_add_(0, flat[keep], src)
    return out.reshape(b, h, w, c).permute(0, 3, 1, 2).contiguous()


def splat_reference(
    features: torch.Tensor, points: torch.Tensor, grid: GridSpec, z_range: tuple[float, float]
) -> torch.Tensor:
    """The naive loop: every point, one by one, added to the cell containing it. Tests only (slow).

    Shapes as :func:`splat`. Deliberately shares nothing with it but :class:`GridSpec`.
    """
    b, c = features.shape[0], features.shape[-1]
    out = torch.zeros((b, c) + grid.shape, dtype=torch.float64)
    f = features.detach().reshape(b, -1, c).to(torch.float64)
    p = points.detach().reshape(b, -1, 3).to(torch.float64)
    for bi in range(b):
        for i in range(p.shape[1]):
            x, y, z = (float(v) for v in p[bi, i])
            if not (z_range[0] <= z < z_range[1]):
                continue
            r, col, inside = grid.cell_index(np.array([x]), np.array([y]))
            if inside[0]:
                out[bi, :, int(r[0]), int(col[0])] += f[bi, i]
    return out.to(features.dtype)

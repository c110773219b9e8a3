"""Flow-guided warping (paper §IV-D): ``W_tau(p) = W_{tau-1}(p + flow_tau(p))``, differentiable.

Backward flow is in metres, (x, y) of the grid's frame (docs/design.md). It becomes a sampling grid
for ``torch.nn.functional.grid_sample`` through the grid spec's own ego -> pixel map, so the
axis convention is never restated here. Bilinear, zero outside the grid, ``align_corners=False``
(pixel centres at (2i + 1) / n - 1), which is the convention of the NumPy/OpenCV reference
:func:`datasets.flow.backward_warp`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from dogmflow.datasets.grid import SAMPLE_GRID, GridSpec


class FlowWarp(torch.nn.Module):
    """Pull each cell's value from where its occupancy was one step earlier.

    :param grid: the BEV grid the flows and grids live on.
    """

    def __init__(self, grid: GridSpec = SAMPLE_GRID) -> None:
        super().__init__()
        self.grid = grid
        H, W = grid.shape
        pixel_from_ego = torch.tensor(grid.pixel_from_ego()[:2, :2], dtype=torch.float32)  # (u, v) per (x, y)
        # d(normalised u, v) / d(x, y): grid_sample's coordinates are 2 / n per pixel.
        self.register_buffer(
            "norm_from_metres", pixel_from_ego * torch.tensor([[2.0 / W], [2.0 / H]]), persistent=False
        )
        v, u = torch.meshgrid(
            torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij"
        )
        base = torch.stack([(2 * u + 1) / W - 1, (2 * v + 1) / H - 1], dim=-1)  # <H, W, 2> cell centres
        self.register_buffer("base", base, persistent=False)

    def forward(self, previous: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
        """One warp step.

        :param previous: <torch.float32: B, C, H, W> the grid at tau - 1.
        :param flow: <torch.float32: B, 2, H, W> backward flow at tau, metres (x, y).
        :return: <torch.float32: B, C, H, W> the grid at tau.
        """
        if previous.shape[-2:] != self.grid.shape or flow.shape[1:] != (2,) + self.grid.shape:
            raise ValueError(
                f"expected grids [B, C, {self.grid.shape}] and flow [B, 2, {self.grid.shape}], "
                f"got {tuple(previous.shape)} and {tuple(flow.shape)}"
            )
        offset = torch.einsum("ij,bjhw->bhwi", self.norm_from_metres.to(flow.dtype), flow)
        sample_at = self.base.to(flow.dtype) + offset
        return F.grid_sample(
            previous, sample_at.to(previous.dtype), mode="bilinear", padding_mode="zeros", align_corners=False
        )

    def rollout(self, start: torch.Tensor, flows: torch.Tensor) -> torch.Tensor:
        """The recursive sequence ``W_1..W_T`` from ``W_0 = start``.

        :param start: <torch.float32: B, H, W> e.g. D^veh or D^dyn (probabilities).
        :param flows: <torch.float32: B, T, 2, H, W> P^flow_1..T.
        :return: <torch.float32: B, T, H, W>.
        """
        out, current = [], start.unsqueeze(1)
        for tau in range(flows.shape[1]):
            current = self(current, flows[:, tau])
            out.append(current)
        return torch.cat(out, dim=1)

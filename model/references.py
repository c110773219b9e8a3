"""The references every forecaster is scored against, computed from a batch's inputs alone.

What a user would use instead of a trained network (``model.scoring`` scores each in the same
pass as the checkpoints, and every table and figure has a row for each):

* **Persistence**: the present repeated: ``veh_tau = S_t``, ``ogm_tau = O_t``, ``flow_tau = 0``.
* **Thresholded persistence**: the same with the vehicle grid binarised, ``veh_tau = [S_t > 0.5]``:
  a deployed system keeps the detections, not a soft map, and on the binary and soft metrics
  alike this is the stronger of the two persistences.
* **Constant velocity**: the DOGM's own motion at t carried forward, ``tau`` steps of ``dt_s``,
  by forward bilinear splatting (each cell's mass is shared among the four cells around where it
  lands, so mass is kept). The LiDAR marks only a car's visible faces dynamic, so motion is read
  locally, by normalised convolution with a Gaussian: the local velocity is the Gaussian mean of
  ``O^dyn V`` over that of ``O^dyn``, and a neighbourhood moves where its dynamic mass outweighs
  its static mass (the DOGM's own test ``dyn > stat``, at that scale) and its dynamic density
  passes ``min_density``.

  - ``O^dyn`` moves with its own ``V`` (the velocity of the cell's dynamic mass);
  - ``S`` moves with the local velocity (Gaussian of ``motion_spread_m``) where the neighbourhood
    moves, else stays: the whole car goes with its seen faces, a parked car beside a passing one
    stays;
  - ``O^unk`` and ``O^stat`` stay;
  - the flow at tau is ``-v dt`` (the backward flow of docs/design.md), ``v`` the local velocity
    (Gaussian of ``flow_spread_m``) of the dynamic mass where it lands at tau, so that a car's
    unseen cells get the motion of its seen faces; 0 where its density is below ``min_density``.

  The spreads were chosen on the demo world's train split (docs/results/constant-velocity/);
  spreads of 0 are the plain per-cell version. It is the baseline of every DOGM forecasting
  paper.

Inputs are the contract's ``inputs <B, 3, 6, H, W>`` (``X = [O_unk, O_stat, O_dyn, vx, vy, S]``,
``datasets.shards.INPUT_CHANNELS``), velocities in m/s of ego(t)'s frame; outputs are the
architectures' ``veh <B, T, H, W>``, ``ogm <B, T, 3, H, W>`` and ``flow <B, T, 2, H, W>`` (metres).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.shards import INPUT_CHANNELS, STEP_S

#: Where each channel of X sits, looked up by name.
_UNK = INPUT_CHANNELS.index("O_unk")
_STAT = INPUT_CHANNELS.index("O_stat")
_DYN = INPUT_CHANNELS.index("O_dyn")
_VX = INPUT_CHANNELS.index("vx")
_VY = INPUT_CHANNELS.index("vy")
_S = INPUT_CHANNELS.index("S")


@dataclass(frozen=True)
class ConstantVelocity:
    """The constant-velocity reference's settings (see the module docstring)."""

    dt_s: float = STEP_S  # one future step, seconds
    motion_spread_m: float = 2.0  # sigma of the Gaussian that says which S moves, and how (0: per
    #                               cell); a wall within about this holds a car's front back
    flow_spread_m: float = 2.0  # sigma of the Gaussian that spreads the landed velocity (the flow)
    min_density: float = 1e-3  # local dynamic density (Gaussian mean of O^dyn) below which
    #                            nothing moves there and the flow is 0


def present_frame(batch: dict) -> torch.Tensor:
    """<B, 6, H, W> the input frame at t, float32."""
    inputs = batch["inputs"]
    if inputs.ndim != 5 or inputs.shape[2] != len(INPUT_CHANNELS):
        raise ValueError(
            f"inputs must be <B, T_past, {len(INPUT_CHANNELS)}, H, W>, got {tuple(inputs.shape)}"
        )
    return inputs[:, -1].float()


def persistence_forecast(
    batch: dict, n_future: int, threshold: float | None = None
) -> dict[str, torch.Tensor]:
    """The present repeated over ``n_future`` steps; ``threshold``: ``veh`` is ``S > threshold``
    (thresholded persistence), else S itself."""
    x = present_frame(batch)
    B, _, H, W = x.shape
    s = x[:, _S].clamp(0, 1)
    if threshold is not None:
        s = (s > threshold).float()
    return {
        "veh": s[:, None].expand(B, n_future, H, W),
        "ogm": x[:, None, :3].clamp(0, 1).expand(B, n_future, 3, H, W),
        "flow": torch.zeros(B, n_future, 2, H, W, dtype=x.dtype, device=x.device),
    }


def splat(values: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """Forward bilinear splatting: each cell's values added to the four cells around where it lands.

    :param values: <B, C, H, W> what each cell carries (mass, or mass-weighted vectors).
    :param rows, cols: <B, H, W> where each cell lands, in (fractional) cell coordinates.
    :return: <B, C, H, W>; what lands outside the grid is dropped.
    """
    B, C, H, W = values.shape
    r0, c0 = torch.floor(rows), torch.floor(cols)
    fr, fc = rows - r0, cols - c0
    out = torch.zeros(B, C, H * W, dtype=values.dtype, device=values.device)
    flat = values.reshape(B, C, H * W)
    for dr, dc, w in (
        (0, 0, (1 - fr) * (1 - fc)),
        (0, 1, (1 - fr) * fc),
        (1, 0, fr * (1 - fc)),
        (1, 1, fr * fc),
    ):
        r, c = (r0 + dr).long(), (c0 + dc).long()
        inside = (r >= 0) & (r < H) & (c >= 0) & (c < W) & (w > 0)
        index = (r.clamp(0, H - 1) * W + c.clamp(0, W - 1)).reshape(B, 1, H * W).expand(B, C, H * W)
        out.scatter_add_(2, index, flat * (w * inside).reshape(B, 1, H * W))
    return out.reshape(B, C, H, W)


def gaussian_mean(values: torch.Tensor, sigma_cells: float) -> torch.Tensor:
    """<B, C, H, W> the Gaussian-weighted mean of each channel around every cell (zero padding, so
    the grid's edge counts as empty); ``sigma_cells <= 0``: the values themselves."""
    if sigma_cells <= 0:
        return values
    radius = max(1, int(math.ceil(3 * sigma_cells)))
    t = torch.arange(-radius, radius + 1, dtype=values.dtype, device=values.device)
    g = torch.exp(-(t**2) / (2 * sigma_cells**2))
    g = g / g.sum()
    B, C, H, W = values.shape
    x = values.reshape(B * C, 1, H, W)
    x = F.conv2d(x, g.view(1, 1, 1, -1), padding=(0, radius))
    x = F.conv2d(x, g.view(1, 1, -1, 1), padding=(radius, 0))
    return x.reshape(B, C, H, W)


def local_motion(
    dyn: torch.Tensor,
    vx: torch.Tensor,
    vy: torch.Tensor,
    stat: torch.Tensor,
    sigma_cells: float,
    min_density: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Normalised convolution of the dynamic mass's velocity (all <B, H, W>; ``stat`` the static
    mass it must outweigh, zeros for none).

    :return: (vx, vy, moving): the local mean velocity of the dynamic mass, 0 where the
        neighbourhood does not move; ``moving`` <torch.bool: B, H, W> where its dynamic density
        passes ``min_density`` and its static density.
    """
    local = gaussian_mean(torch.stack([dyn * vx, dyn * vy, dyn, stat], dim=1), sigma_cells)
    density = local[:, 2]
    moving = (density > min_density) & (density > local[:, 3])
    safe, zero = density.clamp_min(1e-12), torch.zeros_like(density)
    return (
        torch.where(moving, local[:, 0] / safe, zero),
        torch.where(moving, local[:, 1] / safe, zero),
        moving,
    )


def constant_velocity_forecast(
    batch: dict, n_future: int, grid: GridSpec, settings: ConstantVelocity = ConstantVelocity()
) -> dict[str, torch.Tensor]:
    """Constant velocity from the DOGM at t (see the module docstring).

    :param grid: the sample grid (its cell edge turns metres into cells).
    """
    x = present_frame(batch)
    B, _, H, W = x.shape
    if (H, W) != grid.shape:
        raise ValueError(f"inputs are {H} x {W} cells, the grid {grid.shape}")
    cell, dt = grid.resolution, settings.dt_s
    vx, vy = x[:, _VX], x[:, _VY]
    s, stat, dyn = x[:, _S].clamp(0, 1), x[:, _STAT].clamp(0, 1), x[:, _DYN].clamp(0, 1)
    car_vx, car_vy, moves = local_motion(
        dyn, vx, vy, stat, settings.motion_spread_m / cell, settings.min_density
    )
    moving_s = torch.where(moves, s, torch.zeros_like(s))
    r = torch.arange(H, dtype=x.dtype, device=x.device)[:, None].expand(H, W)
    c = torch.arange(W, dtype=x.dtype, device=x.device)[None, :].expand(H, W)
    none = torch.zeros_like(dyn)
    veh, ogm, flow = [], [], []
    for k in range(1, n_future + 1):
        # +x is up the grid (row 0 is farthest ahead), +y to the left (column 0)
        s_at = splat(moving_s[:, None], r - car_vx * k * dt / cell, c - car_vy * k * dt / cell)[:, 0]
        landed = splat(
            torch.stack([dyn, dyn * vx, dyn * vy], 1), r - vx * k * dt / cell, c - vy * k * dt / cell
        )
        dyn_at = landed[:, 0]
        at_vx, at_vy = (landed[:, 1:] / dyn_at[:, None].clamp_min(1e-12)).unbind(1)
        fx, fy, _ = local_motion(
            dyn_at, at_vx, at_vy, none, settings.flow_spread_m / cell, settings.min_density
        )
        veh.append((s - moving_s + s_at).clamp(0, 1))
        ogm.append(torch.stack([x[:, _UNK].clamp(0, 1), stat, dyn_at.clamp(0, 1)], dim=1))
        flow.append(-torch.stack([fx, fy], dim=1) * dt)
    return {"veh": torch.stack(veh, 1), "ogm": torch.stack(ogm, 1), "flow": torch.stack(flow, 1)}


#: Every reference by its key (the report's and ``network.prior``'s name for it):
#: ``forecast(batch, n_future, grid) -> {veh, ogm, flow}``.
FORECASTS: dict[str, Callable[[dict, int, GridSpec], dict[str, torch.Tensor]]] = {
    "persistence": lambda batch, n, grid: persistence_forecast(batch, n),
    "persistence_thresholded": lambda batch, n, grid: persistence_forecast(batch, n, threshold=0.5),
    "constant_velocity": lambda batch, n, grid: constant_velocity_forecast(batch, n, grid),
}

"""The references every forecaster is scored against, computed from a batch's inputs alone.

What a user would use instead of a trained network (``model.evaluate`` scores each in the same
pass as the checkpoints, and every table and figure has a row for each):

* **Persistence**: the present repeated: ``veh_tau = S_t``, ``ogm_tau = O_t``, ``flow_tau = 0``.
* **Thresholded persistence**: the same with the vehicle grid binarised, ``veh_tau = [S_t > 0.5]``:
  a deployed system keeps the detections, not a soft map, and on the binary and soft metrics
  alike this is the stronger of the two persistences.
* **Constant velocity**: every cell moved by the DOGM's own velocity ``V_t`` for ``tau`` steps of
  ``dt_s``, by bilinear splatting (each cell's mass is shared among the four cells around where it
  lands, so mass is kept). ``O^dyn`` moves with ``V``; ``S`` moves where the cell is dynamic
  (``O_dyn > O_stat``, the DOGM's own test), and stays elsewhere; ``O^unk`` and ``O^stat`` stay.
  The predicted flow is ``-V dt`` (the backward flow of docs/design.md), carried to where the
  vehicle mass lands. It is the baseline of every DOGM forecasting paper.

Inputs are the contract's ``inputs <B, 3, 6, H, W>`` (``X = [O_unk, O_stat, O_dyn, vx, vy, S]``,
``datasets.shards.INPUT_CHANNELS``), velocities in m/s of ego(t)'s frame; outputs are the
architectures' ``veh <B, T, H, W>``, ``ogm <B, T, 3, H, W>`` and ``flow <B, T, 2, H, W>`` (metres).
"""

from __future__ import annotations

import torch

from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.shards import INPUT_CHANNELS

_UNK, _STAT, _DYN, _VX, _VY, _S = (
    INPUT_CHANNELS.index(c) for c in ("O_unk", "O_stat", "O_dyn", "vx", "vy", "S")
)
#: Where the moved vehicle mass at a cell is below this, the constant-velocity flow there is 0.
MIN_MOVED_MASS = 1e-4


def _present(batch: dict) -> torch.Tensor:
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
    x = _present(batch)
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


def constant_velocity_forecast(
    batch: dict, n_future: int, grid: GridSpec, dt_s: float = 0.5
) -> dict[str, torch.Tensor]:
    """Constant velocity from the DOGM at t (see the module docstring).

    :param grid: the sample grid (its cell edge turns metres into cells).
    :param dt_s: one future step, seconds.
    """
    x = _present(batch)
    B, _, H, W = x.shape
    if (H, W) != grid.shape:
        raise ValueError(f"inputs are {H} x {W} cells, the grid {grid.shape}")
    vx, vy = x[:, _VX], x[:, _VY]
    s, stat, dyn = x[:, _S].clamp(0, 1), x[:, _STAT].clamp(0, 1), x[:, _DYN].clamp(0, 1)
    moving_s = torch.where(dyn > stat, s, torch.zeros_like(s))
    r = torch.arange(H, dtype=x.dtype, device=x.device)[:, None].expand(H, W)
    c = torch.arange(W, dtype=x.dtype, device=x.device)[None, :].expand(H, W)
    # the moved mass of each cell, and its velocity weighted by the vehicle mass (for the flow)
    carried = torch.stack([moving_s, dyn, moving_s * vx, moving_s * vy], dim=1)
    veh, ogm, flow = [], [], []
    for k in range(1, n_future + 1):
        # +x is up the grid (row 0 is farthest ahead), +y to the left (column 0)
        landed = splat(carried, r - vx * k * dt_s / grid.resolution, c - vy * k * dt_s / grid.resolution)
        veh.append((s - moving_s + landed[:, 0]).clamp(0, 1))
        ogm.append(torch.stack([x[:, _UNK].clamp(0, 1), stat, landed[:, 1].clamp(0, 1)], dim=1))
        mass = landed[:, 0:1]
        mean_v = torch.where(mass > MIN_MOVED_MASS, landed[:, 2:4] / mass.clamp_min(MIN_MOVED_MASS), 0.0)
        flow.append(-mean_v * dt_s)
    return {"veh": torch.stack(veh, 1), "ogm": torch.stack(ogm, 1), "flow": torch.stack(flow, 1)}

"""The video frames the baselines see and predict, built from a batch (paper §V-B "Evaluation baselines").

The baselines "predict the same set of channels in the output as in the input", so past and
future must be frames of one meaning:

* 4 channels: ``[veh, O_unk, O_stat, O_dyn]``. Past: S (input channel 5, the LSS vehicle
  probability) and the DOGM states; future: ``fut_veh`` and the annotation-corrected ``fut_ogm``.
* 6 channels: the 4 above plus ``[fx, fy] / flow_scale_m``, a *backward displacement over one
  step* in metres. Future frames carry the ground-truth backward flow ``fut_flow`` (where the
  occupancy at p was 0.5 s earlier). Past frames carry the DOGM cell velocity turned into the same
  quantity under constant velocity, ``f = -v * dt`` (a cell moving at v was at ``p - v dt`` one
  step earlier). One meaning in every frame lets the recurrent net treat its own flow prediction
  as the next input. Two differences remain and are inherent to the data: the past channels cover
  every moving DOGM cell (pedestrians too) while the future flow is set on vehicle cells only, and
  DOGM velocities are noisier than box displacements. The flow is divided by ``flow_scale_m`` so
  that its MSE is on the scale of the probability channels (a 14 m/s car moves 7 m per step).

Frame index k = 0 .. n_past + n_future - 1: frames 0..2 are t-1, t-0.5, t; frames 3..7 are the
futures. Both baselines output the next-frame prediction of frames 1..7 and are trained with MSE
on all of them (the observed-part predictions are the PredNet/PredRNN training signal too).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from dogmflow.datasets.shards import INPUT_CHANNELS

PROB_CHANNELS = 4  # veh, O_unk, O_stat, O_dyn: squashed to [0, 1]; flow channels stay linear


def check_batch(batch: Mapping[str, torch.Tensor], n_past: int, divisor: int) -> tuple[int, int, int]:
    """``(B, H, W)`` of ``batch["inputs"] <B, n_past, 6, H, W>``, with H and W multiples of ``divisor``."""
    if "inputs" not in batch:
        raise ValueError(f"batch has no 'inputs' (keys: {sorted(batch)})")
    x = batch["inputs"]
    if x.dim() != 5 or x.shape[1] != n_past or x.shape[2] != len(INPUT_CHANNELS):
        raise ValueError(
            f"batch['inputs'] must be <B, {n_past}, {len(INPUT_CHANNELS)}, H, W>, got {tuple(x.shape)}"
        )
    B, _, _, H, W = x.shape
    if H % divisor or W % divisor:
        raise ValueError(f"grid {H}x{W} must be a multiple of {divisor} (pooling levels / patch size)")
    return B, H, W


def past_frames(
    batch: Mapping[str, torch.Tensor], channels: int, dt_s: float, flow_scale_m: float
) -> torch.Tensor:
    """Observed frames from the inputs.

    :return: <torch.float32: B, n_past, channels, H, W>.
    """
    x = batch["inputs"].float()
    frames = [x[:, :, 5:6], x[:, :, 0:3]]
    if channels == 6:
        frames.append(-x[:, :, 3:5] * (dt_s / flow_scale_m))  # velocity (m/s) -> backward step (scaled m)
    return torch.cat(frames, dim=2)


def future_frames(batch: Mapping[str, torch.Tensor], channels: int, flow_scale_m: float) -> torch.Tensor:
    """Ground-truth future frames (training targets and scheduled-sampling inputs only).

    :return: <torch.float32: B, n_future, channels, H, W>.
    """
    need = ("fut_veh", "fut_ogm") + (("fut_flow",) if channels == 6 else ())
    missing = [k for k in need if k not in batch]
    if missing:
        raise ValueError(f"batch lacks {missing}, needed for the {channels}-channel future frames")
    frames = [batch["fut_veh"].float().unsqueeze(2), batch["fut_ogm"].float()]
    if channels == 6:
        frames.append(batch["fut_flow"].float() / flow_scale_m)
    return torch.cat(frames, dim=2)


def squash(raw: torch.Tensor) -> torch.Tensor:
    """Network output -> frame: sigmoid on the probability channels, identity on flow.

    :param raw: <torch.float32: ..., C, H, W> pre-activations.
    """
    if raw.shape[-3] == PROB_CHANNELS:
        return torch.sigmoid(raw)
    return torch.cat([torch.sigmoid(raw[..., :PROB_CHANNELS, :, :]), raw[..., PROB_CHANNELS:, :, :]], dim=-3)


def contract_outputs(predicted: torch.Tensor, n_future: int, flow_scale_m: float) -> dict[str, torch.Tensor]:
    """The contract's keys from next-frame predictions of frames 1 .. n_past + n_future - 1.

    :param predicted: <torch.float32: B, S - 1, C, H, W>; the last ``n_future`` are the futures.
    :return: ``veh <B, T, H, W>``, ``ogm <B, T, 3, H, W>`` and, with 6 channels, ``flow <B, T, 2, H, W>``
        (metres), plus ``frames`` (all predicted frames, for the loss).
    """
    fut = predicted[:, -n_future:]
    out = {"veh": fut[:, :, 0], "ogm": fut[:, :, 1:4], "frames": predicted}
    if predicted.shape[2] == 6:
        out["flow"] = fut[:, :, 4:6] * flow_scale_m
    return out


def frame_mse(
    out: Mapping[str, torch.Tensor],
    batch: Mapping[str, torch.Tensor],
    n_past: int,
    dt_s: float,
    flow_scale_m: float,
) -> dict[str, torch.Tensor]:
    """MSE of the predicted frames 1..S-1 against the observed and future frames.

    :return: ``mse`` (all predicted frames and channels), ``mse_past``, ``mse_future`` (logging).
    """
    pred = out["frames"]
    channels = pred.shape[2]
    target = torch.cat(
        [
            past_frames(batch, channels, dt_s, flow_scale_m)[:, 1:],
            future_frames(batch, channels, flow_scale_m),
        ],
        dim=1,
    ).to(pred.device)
    if target.shape != pred.shape:
        raise ValueError(
            f"predicted frames {tuple(pred.shape)} do not match the targets {tuple(target.shape)}"
        )
    sq = (pred - target) ** 2
    return {
        "mse": sq.mean(),
        "mse_past": sq[:, : n_past - 1].mean().detach(),
        "mse_future": sq[:, n_past - 1 :].mean().detach(),
    }

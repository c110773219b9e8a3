"""PredNet baseline (Lotter, Kreiman & Cox 2016, "Deep predictive coding networks for video prediction").

A stack of L layers; layer l keeps a representation R_l (a ConvLSTM), a prediction Ahat_l of its
target A_l and the error E_l = [ReLU(A_l - Ahat_l), ReLU(Ahat_l - A_l)]. A_0 is the frame; A_{l+1}
= MaxPool(ReLU(Conv(E_l))), so each layer predicts the errors of the one below. Per step, R is
updated top-down (R_l from E_l(t-1), R_l(t-1) and upsampled R_{l+1}(t)), then A, Ahat, E bottom-up.
Ahat_0 at step k depends only on frames < k: it is the next-frame prediction.

Extrapolation as in Lotter et al.'s multi-step fine-tuning: after the last observed frame the
model's own prediction Ahat_0 is its input (E_0 = 0 then), in training and evaluation alike, so the
futures are never read by ``forward``. Frames follow :mod:`model.baselines.frames`; Ahat_0 is a
sigmoid on the probability channels (Lotter clips pixels with a SatLU; a sigmoid keeps the
gradient), linear on flow channels. Loss: MSE of the predicted frames (the brief's choice, instead
of Lotter's weighted L1 on E; it trains the same Ahat_0).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dogmflow.datasets.shards import N_FUTURE, N_PAST, STEP_S

from .frames import check_batch, contract_outputs, frame_mse, past_frames, squash


@dataclass(frozen=True)
class PredNetConfig:
    frame_channels: int = 4  # [veh, O_unk, O_stat, O_dyn] (the paper's 4-ch PredNet); 6 adds flow
    layer_channels: tuple[int, ...] = (48, 96, 192)  # A_l = R_l channels of layers 1..L-1 (Lotter
    #                          et al.'s KITTI model: 3, 48, 96, 192); 240 -> 120 -> 60 -> 30 cells
    kernel: int = 3  # every convolution, ConvLSTM included (Lotter et al.)
    n_past: int = N_PAST  # observed frames t-1, t-0.5, t
    n_future: int = N_FUTURE  # predicted frames t+0.5 .. t+2.5
    dt_s: float = STEP_S  # frame step
    flow_scale_m: float = 2.0  # 6-channel frames carry flow / this (model.baselines.frames)

    def __post_init__(self) -> None:
        if self.frame_channels not in (4, 6):
            raise ValueError(f"frame_channels must be 4 or 6, got {self.frame_channels}")
        if not self.layer_channels or min(self.layer_channels) < 1 or self.kernel % 2 == 0:
            raise ValueError(f"need >= 1 upper layer of >= 1 channel and an odd kernel, got {self}")

    def to_dict(self) -> dict:
        return asdict(self)


class ConvLSTMCell(nn.Module):
    """A convolutional LSTM: all four gates from one convolution of [input, hidden]."""

    def __init__(self, in_channels: int, hidden: int, kernel: int) -> None:
        super().__init__()
        self.hidden = hidden
        self.gates = nn.Conv2d(in_channels + hidden, 4 * hidden, kernel, padding=kernel // 2)

    def forward(
        self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:param x: <B, in, h, w>; :param state: (h, c) <B, hidden, h, w>; :return: new (h, c)."""
        h, c = state
        i, f, g, o = self.gates(torch.cat([x, h], dim=1)).chunk(4, dim=1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        return torch.sigmoid(o) * torch.tanh(c), c


class PredNet(nn.Module):
    """PredNet on DOGM frames; ``out = model(batch, step=None)``, ``terms = model.loss(out, batch)``."""

    def __init__(self, config: PredNetConfig = PredNetConfig()) -> None:
        super().__init__()
        self.config = config
        a = (config.frame_channels,) + tuple(config.layer_channels)  # A_l (= R_l) channels
        self.a_channels = a
        k = config.kernel
        L = len(a)
        self.cells = nn.ModuleList(
            ConvLSTMCell(2 * a[l] + (a[l + 1] if l + 1 < L else 0), a[l], k) for l in range(L)
        )
        self.to_ahat = nn.ModuleList(nn.Conv2d(a[l], a[l], k, padding=k // 2) for l in range(L))
        self.to_a = nn.ModuleList(nn.Conv2d(2 * a[l], a[l + 1], k, padding=k // 2) for l in range(L - 1))

    def forward(self, batch: Mapping[str, torch.Tensor], step: int | None = None) -> dict[str, torch.Tensor]:
        """Next-frame predictions over the 3 observed frames, then 5 autoregressive futures.

        :param batch: needs only ``inputs <torch.float32: B, 3, 6, H, W>`` (H, W multiples of
            2^(L-1)); ``step`` is unused (no schedule).
        :return: ``veh <B, 5, H, W>``, ``ogm <B, 5, 3, H, W>`` (probabilities), ``flow <B, 5, 2, H, W>``
            (metres, 6 channels only) and ``frames <B, 7, C, H, W>`` (predictions of frames 1..7).
        """
        cfg = self.config
        L = len(self.a_channels)
        B, H, W = check_batch(batch, cfg.n_past, 2 ** (L - 1))
        device = next(self.parameters()).device
        observed = past_frames(batch, cfg.frame_channels, cfg.dt_s, cfg.flow_scale_m).to(device)
        sizes = [(H // 2**l, W // 2**l) for l in range(L)]
        zeros = [observed.new_zeros(B, c, *s) for c, s in zip(self.a_channels, sizes)]
        r = list(zeros)
        c = list(zeros)
        e = [observed.new_zeros(B, 2 * ch, *s) for ch, s in zip(self.a_channels, sizes)]
        predictions = []
        n_steps = cfg.n_past + cfg.n_future
        for k in range(n_steps):
            for l in reversed(range(L)):  # top-down: representations
                x = (
                    e[l]
                    if l + 1 == L
                    else torch.cat([e[l], F.interpolate(r[l + 1], scale_factor=2, mode="nearest")], dim=1)
                )
                r[l], c[l] = self.cells[l](x, (r[l], c[l]))
            frame_hat = squash(self.to_ahat[0](r[0]))
            if k > 0:  # step 0 predicts from the zero state: no information, not a prediction
                predictions.append(frame_hat)
            if k == n_steps - 1:
                break
            target = observed[:, k] if k < cfg.n_past else frame_hat  # own prediction after t
            for l in range(L):  # bottom-up: errors
                ahat = frame_hat if l == 0 else F.relu(self.to_ahat[l](r[l]))
                e[l] = torch.cat([F.relu(target - ahat), F.relu(ahat - target)], dim=1)
                if l + 1 < L:
                    target = F.max_pool2d(F.relu(self.to_a[l](e[l])), 2)
        return contract_outputs(torch.stack(predictions, dim=1), cfg.n_future, cfg.flow_scale_m)

    def loss(
        self, out: Mapping[str, torch.Tensor], batch: Mapping[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        """``mse`` of all predicted frames (= ``total``), with ``mse_past`` / ``mse_future`` for logs."""
        terms = frame_mse(out, batch, self.config.n_past, self.config.dt_s, self.config.flow_scale_m)
        terms["total"] = terms["mse"]
        return terms


def build_prednet(cfg: PredNetConfig | None = None) -> PredNet:
    """PredNet with ``cfg`` (default: Lotter et al.'s sizes with 4 frame channels)."""
    return PredNet(cfg or PredNetConfig())

"""PredRNN-V2 baseline (Wang et al., TPAMI 2022, "PredRNN: a recurrent neural network for
spatiotemporal predictive learning").

* **ST-LSTM** layers: besides the temporal memory C (per layer, along time) each cell updates a
  spatiotemporal memory M that runs in a **zigzag**: up through the layers at step k, then from the
  top layer at k into the bottom layer at k + 1. The hidden state reads both memories.
* **Memory decoupling**: the increments of C and M pass through one shared 1x1 adapter and their
  per-channel cosine similarity over space is penalised (absolute value, mean over layers and
  steps), weight ``decouple_beta``, so that the two memories learn different things.
* **Patches**: frames of C x H x W are reshaped to C p^2 x H/p x W/p (space-to-depth; 240 -> 60 for
  p = 4), the reference's way to enlarge the receptive field cheaply.
* **Reverse scheduled sampling** (:func:`sampling_probabilities`): while training, each observed
  frame after the first is the true one with probability ``r_eta`` (rising 0.5 -> 1 exponentially),
  and each future input frame the true one with probability ``eta`` (falling 0.5 -> 0 linearly);
  otherwise the model's own prediction. Outside training, or with ``step=None``, observed frames
  are true and futures always predicted, so ``forward`` never reads a future array.
  The reference's points (start 25 k, end 50 k, time constant 5 k iterations) belong to its
  80 k-iteration runs; a 20-epoch run here is far shorter and would never leave the first phase.
  So ``train`` tells the model its run length (:meth:`PredRNN.set_total_steps`) and every point
  is scaled by ``total_steps / rss_reference_steps``: the schedule starts at 31.25 % of the run,
  reaches true context and predicted futures at 62.5 %, with the same shape as the reference's.

Frames, the 6-channel velocity-in / flow-out mapping and the MSE follow :mod:`model.baselines.frames`.
LPIPS, which the reference trainer reports with a downloaded network, is left out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from dogmflow.datasets.shards import N_FUTURE, N_PAST, STEP_S

from .frames import check_batch, contract_outputs, frame_mse, future_frames, past_frames, squash


@dataclass(frozen=True)
class PredRNNConfig:
    frame_channels: int = 4  # 4: [veh, O_unk, O_stat, O_dyn]; 6: + backward flow (paper's two PredRNNs)
    hidden: int = 128  # channels of every ST-LSTM layer (Wang et al. 2022: 4 x 128)
    layers: int = 4  # stacked ST-LSTM layers
    kernel: int = 5  # convolution size inside the cells (Wang et al.: 5 x 5)
    patch: int = 4  # space-to-depth: 240 x 240 x C -> 60 x 60 x 16 C
    forget_bias: float = 1.0  # added to both forget gates (reference value) so memories persist early on
    decouple_beta: float = 0.1  # weight of the memory-decoupling loss (reference value)
    rss_start: int = 25000  # reverse scheduled sampling: iteration where the schedule starts moving
    rss_end: int = 50000  # ... and where it ends (r_eta = 1, eta = 0 from here on)
    rss_alpha: float = 5000.0  # time constant (iterations) of r_eta's exponential rise
    rss_reference_steps: int = 80000  # the run length the three points above belong to (the
    #                          reference's max_iterations); a run of N steps scales them by N / this
    n_past: int = N_PAST  # observed frames t-1, t-0.5, t
    n_future: int = N_FUTURE  # predicted frames t+0.5 .. t+2.5
    dt_s: float = STEP_S  # frame step
    flow_scale_m: float = 2.0  # 6-channel frames carry flow / this (model.baselines.frames)

    def __post_init__(self) -> None:
        if self.frame_channels not in (4, 6):
            raise ValueError(f"frame_channels must be 4 or 6, got {self.frame_channels}")
        if self.hidden < 1 or self.layers < 1 or self.patch < 1 or self.kernel % 2 == 0:
            raise ValueError(f"need hidden, layers, patch >= 1 and an odd kernel, got {self}")
        if not 0 <= self.rss_start <= self.rss_end or self.rss_alpha <= 0 or self.rss_reference_steps < 1:
            raise ValueError(
                f"need 0 <= rss_start <= rss_end, rss_alpha > 0 and rss_reference_steps >= 1, got {self}"
            )

    def to_dict(self) -> dict:
        return asdict(self)


def sampling_probabilities(
    step: int, cfg: PredRNNConfig, total_steps: int | None = None
) -> tuple[float, float]:
    """Reverse scheduled sampling at training iteration ``step``: ``(r_eta, eta)``.

    ``r_eta``: probability that an observed input frame (after the first) is the true frame;
    0.5 before ``start``, ``1 - 0.5 exp(-(step - start) / alpha)`` until ``end``, then 1.
    ``eta``: probability that a future input frame is the true one; 0.5 before ``start``, linear
    to 0 at ``end``, then 0. Early on the encoder learns from its own (bad) predictions, which
    forces it to use long-term context; late in training it sees exactly what it sees at test
    time, true context and predicted futures.

    :param total_steps: the run's optimizer steps. Given, ``start, end, alpha`` are
        ``rss_start, rss_end, rss_alpha`` times ``total_steps / rss_reference_steps`` (the
        reference's schedule shrunk or stretched to this run); None: the unscaled iterations.
    """
    scale = 1.0 if total_steps is None else total_steps / cfg.rss_reference_steps
    start, end, alpha = cfg.rss_start * scale, cfg.rss_end * scale, cfg.rss_alpha * scale
    if step < start:
        return 0.5, 0.5
    if step >= end:
        return 1.0, 0.0
    r_eta = 1.0 - 0.5 * math.exp(-(step - start) / alpha)
    eta = 0.5 - 0.5 * (step - start) / (end - start)
    return r_eta, eta


class STLSTMCell(nn.Module):
    """One spatiotemporal LSTM cell (PredRNN-V2 form, with the increments for decoupling)."""

    def __init__(self, in_channels: int, hidden: int, kernel: int, forget_bias: float) -> None:
        super().__init__()
        p = kernel // 2
        self.hidden, self.forget_bias = hidden, forget_bias
        self.conv_x = nn.Conv2d(in_channels, 7 * hidden, kernel, padding=p)  # i, f, g (C); i', f', g' (M); o
        self.conv_h = nn.Conv2d(hidden, 4 * hidden, kernel, padding=p)  # i, f, g, o
        self.conv_m = nn.Conv2d(hidden, 3 * hidden, kernel, padding=p)  # i', f', g'
        self.conv_o = nn.Conv2d(2 * hidden, hidden, kernel, padding=p)  # output gate reads both memories
        self.conv_last = nn.Conv2d(2 * hidden, hidden, 1)  # fuses [C, M] into H

    def forward(
        self, x: torch.Tensor, h: torch.Tensor, c: torch.Tensor, m: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """:return: (h, c, m, delta_c, delta_m), each <B, hidden, h, w>."""
        xi, xf, xg, xi_m, xf_m, xg_m, xo = self.conv_x(x).chunk(7, dim=1)
        hi, hf, hg, ho = self.conv_h(h).chunk(4, dim=1)
        mi, mf, mg = self.conv_m(m).chunk(3, dim=1)
        delta_c = torch.sigmoid(xi + hi) * torch.tanh(xg + hg)
        c = torch.sigmoid(xf + hf + self.forget_bias) * c + delta_c
        delta_m = torch.sigmoid(xi_m + mi) * torch.tanh(xg_m + mg)
        m = torch.sigmoid(xf_m + mf + self.forget_bias) * m + delta_m
        memory = torch.cat([c, m], dim=1)
        h = torch.sigmoid(xo + ho + self.conv_o(memory)) * torch.tanh(self.conv_last(memory))
        return h, c, m, delta_c, delta_m


class PredRNN(nn.Module):
    """PredRNN-V2 on DOGM frames; ``out = model(batch, step)``, ``terms = model.loss(out, batch)``."""

    def __init__(self, config: PredRNNConfig = PredRNNConfig()) -> None:
        super().__init__()
        self.config = config
        cfg = config
        patch_channels = cfg.frame_channels * cfg.patch**2
        self.cells = nn.ModuleList(
            STLSTMCell(patch_channels if l == 0 else cfg.hidden, cfg.hidden, cfg.kernel, cfg.forget_bias)
            for l in range(cfg.layers)
        )
        self.to_frame = nn.Conv2d(cfg.hidden, patch_channels, 1)
        self.adapter = nn.Conv2d(cfg.hidden, cfg.hidden, 1, bias=False)  # shared by C and M increments
        self.total_steps: int | None = None  # the run's length, set by train (schedule scaling)

    def set_total_steps(self, total_steps: int) -> None:
        """Scale the reverse-scheduled-sampling points to a run of ``total_steps`` optimizer steps."""
        if total_steps < 1:
            raise ValueError(f"total_steps must be >= 1, got {total_steps}")
        self.total_steps = int(total_steps)

    def forward(self, batch: Mapping[str, torch.Tensor], step: int | None = None) -> dict[str, torch.Tensor]:
        """Next-frame predictions of frames 1..7 (frames 3..7 are t+0.5 .. t+2.5).

        :param batch: ``inputs <torch.float32: B, 3, 6, H, W>`` (H, W multiples of ``patch``); in
            training with a ``step`` also the futures (``fut_veh``, ``fut_ogm``, 6 ch: ``fut_flow``).
        :param step: training iteration for reverse scheduled sampling; ``None``: no sampling.
        :return: ``veh <B, 5, H, W>``, ``ogm <B, 5, 3, H, W>`` (probabilities), ``flow <B, 5, 2, H, W>``
            (metres, 6 channels only), ``frames <B, 7, C, H, W>`` and ``decouple`` (scalar).
        """
        cfg = self.config
        B, H, W = check_batch(batch, cfg.n_past, cfg.patch)
        device = next(self.parameters()).device
        observed = past_frames(batch, cfg.frame_channels, cfg.dt_s, cfg.flow_scale_m).to(device)
        training = self.training and step is not None
        r_eta, eta = sampling_probabilities(step, cfg, self.total_steps) if training else (1.0, 0.0)
        truth_future = (
            future_frames(batch, cfg.frame_channels, cfg.flow_scale_m).to(device) if eta > 0 else None
        )

        hw = (H // cfg.patch, W // cfg.patch)
        h = [observed.new_zeros(B, cfg.hidden, *hw) for _ in range(cfg.layers)]
        c = [observed.new_zeros(B, cfg.hidden, *hw) for _ in range(cfg.layers)]
        m = observed.new_zeros(B, cfg.hidden, *hw)
        predictions, decouple = [], []
        for k in range(cfg.n_past + cfg.n_future - 1):
            if k == 0:
                frame = observed[:, 0]
            elif k < cfg.n_past:
                frame = self._mix(observed[:, k], predictions[-1], r_eta)
            else:
                truth = truth_future[:, k - cfg.n_past] if truth_future is not None else None
                frame = self._mix(truth, predictions[-1], eta)
            x = F.pixel_unshuffle(frame, cfg.patch)
            for l, cell in enumerate(self.cells):
                h[l], c[l], m, dc, dm = cell(x if l == 0 else h[l - 1], h[l], c[l], m)  # m: zigzag
                a_c = self.adapter(dc).flatten(2)
                a_m = self.adapter(dm).flatten(2)
                decouple.append(F.cosine_similarity(a_c, a_m, dim=2).abs().mean())
            predictions.append(squash(F.pixel_shuffle(self.to_frame(h[-1]), cfg.patch)))
        out = contract_outputs(torch.stack(predictions, dim=1), cfg.n_future, cfg.flow_scale_m)
        out["decouple"] = torch.stack(decouple).mean()
        return out

    @staticmethod
    def _mix(truth: torch.Tensor | None, predicted: torch.Tensor, p_truth: float) -> torch.Tensor:
        """Per sample, the true frame with probability ``p_truth``, else the prediction."""
        if p_truth >= 1.0:
            return truth
        if p_truth <= 0.0 or truth is None:
            return predicted
        pick = torch.rand(predicted.shape[0], 1, 1, 1, device=predicted.device) < p_truth
        return torch.where(pick, truth, predicted)

    def loss(
        self, out: Mapping[str, torch.Tensor], batch: Mapping[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        """``total = mse + decouple_beta * decouple``; ``mse`` over all predicted frames."""
        terms = frame_mse(out, batch, self.config.n_past, self.config.dt_s, self.config.flow_scale_m)
        terms["decouple"] = out["decouple"]
        terms["total"] = terms["mse"] + self.config.decouple_beta * out["decouple"]
        return terms


def build_predrnn(cfg: PredRNNConfig | None = None, channels: int | None = None) -> PredRNN:
    """PredRNN-V2 with ``cfg`` (default: the reference's sizes); ``channels`` (4 or 6) overrides
    ``cfg.frame_channels``."""
    cfg = cfg or PredRNNConfig()
    if channels is not None:
        cfg = replace(cfg, frame_channels=channels)
    return PredRNN(cfg)

"""Building blocks: conv units, ConvLSTM and ConvGRU cells, the upsampling decoder.

GroupNorm, not BatchNorm: batches are small (1-2 per CPU step, 18 over several GPUs) and
GroupNorm behaves the same in training and evaluation and under DDP without sync.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, channels), channels)


class ConvBlock(nn.Sequential):
    """3x3 conv (optionally strided) + GroupNorm + ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), norm(cout), nn.ReLU(inplace=True))


class ResUnit(nn.Module):
    """x + conv(x): the residual convolutional unit of the encoder and the sGRU cell."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(channels, channels, 3, 1, 1, bias=False), norm(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x + self.body(x))


class ConvLSTMCell(nn.Module):
    """Shi et al. 2015: LSTM gates as 3x3 convolutions over [input, hidden]."""

    def __init__(self, cin: int, hidden: int) -> None:
        super().__init__()
        self.hidden, self.cin = hidden, cin
        self.gates = nn.Conv2d(cin + hidden, 4 * hidden, 3, 1, 1)

    def forward(
        self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:param x: <B, cin, h, w>; :param state: (h, c) <B, hidden, h, w> each, or None (zeros)."""
        return self.step(self.input_gates(x), state)

    def input_gates(self, x: torch.Tensor) -> torch.Tensor:
        """The input's share of the gate pre-activations (bias included): <N, 4 hidden, h, w>.

        The gate convolution over ``[x, h]`` is the sum of a convolution over x and one over h, so
        the x part of a whole sequence can be computed in one batched call, ahead of the recurrence.
        """
        return F.conv2d(x, self.gates.weight[:, : self.cin], self.gates.bias, padding=self.gates.padding)

    def step(
        self, x_gates: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step from :meth:`input_gates`; with ``state`` None (h = c = 0) the convolution over
        h, which would add exactly 0, is skipped."""
        if state is None:
            i, f, o, g = x_gates.chunk(4, dim=1)
            c = torch.sigmoid(i) * torch.tanh(g)  # f * c vanishes with c = 0
            return torch.sigmoid(o) * torch.tanh(c), c
        h, c = state
        gates = x_gates + F.conv2d(h, self.gates.weight[:, self.cin :], padding=self.gates.padding)
        i, f, o, g = gates.chunk(4, dim=1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        return torch.sigmoid(o) * torch.tanh(c), c


class ConvGRUCell(nn.Module):
    """Ballas et al. 2015: GRU gates as 3x3 convolutions; the sGRU of the future rollout."""

    def __init__(self, cin: int, hidden: int) -> None:
        super().__init__()
        self.gates = nn.Conv2d(cin + hidden, 2 * hidden, 3, 1, 1)
        self.candidate = nn.Conv2d(cin + hidden, hidden, 3, 1, 1)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """:param x: <B, cin, h, w>; :param h: <B, hidden, h, w>; returns the new hidden state."""
        update, reset = torch.sigmoid(self.gates(torch.cat([x, h], dim=1))).chunk(2, dim=1)
        candidate = torch.tanh(self.candidate(torch.cat([x, reset * h], dim=1)))
        return (1 - update) * h + update * candidate


class Upsample2x(nn.ConvTranspose2d):
    """A 2x2, stride-2 transposed convolution, computed as a 1x1 convolution + pixel shuffle.

    The two are the same operator (each input cell writes its own 2 x 2 output block), and the
    parameters are the ConvTranspose2d's own; on the CPU this path is ~3x faster than PyTorch's
    transposed-convolution kernel (tests check that both give the same output).
    """

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(cin, cout, 2, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        cin, cout = self.weight.shape[:2]
        w = self.weight.permute(1, 2, 3, 0).reshape(cout * 4, cin, 1, 1)  # out channel o*4 + 2a + b
        return F.pixel_shuffle(F.conv2d(x, w, self.bias.repeat_interleave(4)), 2)


class UpDecoder(nn.Module):
    """Transposed-conv upsampling, 2x per stage, from the core's 1/8 grid to the full grid.

    :param cin: channels of the core features; :param widths: channels after each stage;
    :param cout: output channels (logits / raw regressions, no activation);
    :param skips: channels of the encoder features joined after each stage (the DOGM head's skip
        connections), or None.

    A stage is ``ConvTranspose(2x2, stride 2) (:class:`Upsample2x`) -> 3x3 conv [+ 3x3 conv of the skip]
    -> norm, ReLU``.
    The skip's conv is kept apart from the main one (their sum equals one conv over the
    concatenation) because the skips are the same for all T future steps: ``skip_terms`` computes
    them once per sample instead of once per step.
    """

    def __init__(
        self, cin: int, widths: tuple[int, ...], cout: int, skips: tuple[int, ...] | None = None
    ) -> None:
        super().__init__()
        skips = skips or (0,) * len(widths)
        if len(skips) != len(widths):
            raise ValueError(f"{len(widths)} decoder stages but {len(skips)} skip widths")
        self.ups, self.convs, self.skip_convs, self.norms = (nn.ModuleList() for _ in range(4))
        for width, skip in zip(widths, skips):
            self.ups.append(Upsample2x(cin, width))
            self.convs.append(nn.Conv2d(width, width, 3, 1, 1, bias=False))
            self.skip_convs.append(nn.Conv2d(skip, width, 3, 1, 1, bias=False) if skip else nn.Identity())
            self.norms.append(norm(width))
            cin = width
        self.out = nn.Conv2d(cin, cout, 1)
        self.has_skips = any(skips)

    def skip_terms(self, skips: list[torch.Tensor]) -> list[torch.Tensor]:
        """The skips' contributions, coarse to fine: <B, width_k, h_k, w_k> per stage."""
        return [conv(s) for conv, s in zip(self.skip_convs, skips)]

    def forward(
        self, x: torch.Tensor, skip_terms: list[torch.Tensor] | None = None, repeat: int = 1
    ) -> torch.Tensor:
        """:param x: <B * repeat, cin, h, w>; :param skip_terms: from :meth:`skip_terms` on B samples,
        shared by the ``repeat`` consecutive items of each sample (the T steps)."""
        if self.has_skips != (skip_terms is not None):
            raise ValueError(
                "this decoder was built with skips: pass skip_terms"
                if self.has_skips
                else "this decoder has no skips"
            )
        for k, (up, conv, norm_k) in enumerate(zip(self.ups, self.convs, self.norms)):
            x = conv(up(x))
            if skip_terms is not None:
                x = (x.unflatten(0, (-1, repeat)) + skip_terms[k].unsqueeze(1)).flatten(0, 1)
            x = torch.relu(norm_k(x))
        return self.out(x)

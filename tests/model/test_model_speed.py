"""The speed-ups of the forecaster compute what the plain formulation computes (to float tolerance)."""

from __future__ import annotations

import torch
from helpers import SMALL_GRID, random_batch, tiny_config

from dogmflow.model.network import DogmFlowNet

torch.set_num_threads(1)


def reference_encode_past(net: DogmFlowNet, inputs: torch.Tensor):
    """The ConvLSTM block as first written: step by step, each cell over cat([x, h]) with h = c = 0 at
    the first step (the paper's formulation, before the layer-major, zero-state-skipping version)."""
    B, N = inputs.shape[:2]
    feats = net.encoder(net._scaled_inputs(inputs).flatten(0, 1))
    core = feats[-1].unflatten(0, (B, N))
    states = [None] * len(net.lstms)
    for i in range(N):
        x = core[:, i]
        for k, cell in enumerate(net.lstms):
            if states[k] is None:
                zeros = x.new_zeros(x.shape[0], cell.hidden, *x.shape[-2:])
                states[k] = (zeros, zeros)
            h, c = states[k]
            ig, fg, og, gg = cell.gates(torch.cat([x, h], dim=1)).chunk(4, dim=1)
            c = torch.sigmoid(fg) * c + torch.sigmoid(ig) * torch.tanh(gg)
            states[k] = (torch.sigmoid(og) * torch.tanh(c), c)
            x = states[k][0]
    return x, [f.unflatten(0, (B, N))[:, -1] for f in feats[:-1]]


def test_the_layer_major_convlstm_equals_the_step_by_step_recurrence_with_its_gradients():
    torch.manual_seed(0)
    net = DogmFlowNet(tiny_config(), SMALL_GRID)
    inputs = random_batch(SMALL_GRID, B=2)["inputs"]
    h, skips = net.encode_past(inputs)
    h_ref, skips_ref = reference_encode_past(net, inputs)
    torch.testing.assert_close(h, h_ref, rtol=1e-5, atol=1e-6)
    for a, b in zip(skips, skips_ref):
        torch.testing.assert_close(a, b)
    weight = torch.randn_like(h)
    grads = torch.autograd.grad((h * weight).sum(), list(net.lstms.parameters()))
    grads_ref = torch.autograd.grad((h_ref * weight).sum(), list(net.lstms.parameters()))
    for a, b in zip(grads, grads_ref):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_a_convlstm_step_from_the_zero_state_skips_nothing_that_counts():
    torch.manual_seed(1)
    cell = DogmFlowNet(tiny_config(), SMALL_GRID).lstms[0]
    x = torch.randn(3, cell.gates.in_channels - cell.hidden, 4, 4)
    zeros = torch.zeros(3, cell.hidden, 4, 4)
    h0, c0 = cell(x, None)
    h1, c1 = cell(x, (zeros, zeros))
    torch.testing.assert_close(h0, h1)
    torch.testing.assert_close(c0, c1)

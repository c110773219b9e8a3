"""The residual heads over a reference (model/prior.py): an untrained network is the reference."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from helpers import SMALL_GRID, random_batch, tiny_config

from dogmflow.model.network import DogmFlowNet
from dogmflow.model.prior import PRIOR_EPS
from dogmflow.model.references import constant_velocity_forecast, persistence_forecast


def _net(prior: str) -> DogmFlowNet:
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, prior=prior))
    torch.manual_seed(0)
    return DogmFlowNet(cfg, SMALL_GRID)


@pytest.mark.parametrize("prior", ["constant_velocity", "persistence"])
def test_an_untrained_network_outputs_its_reference(prior):
    net, batch = _net(prior).eval(), random_batch(SMALL_GRID)
    with torch.no_grad():
        out = net(batch)
    if prior == "persistence":
        ref = persistence_forecast(batch, 5)
    else:
        ref = constant_velocity_forecast(batch, 5, SMALL_GRID)
    torch.testing.assert_close(out["veh"], ref["veh"].clamp(PRIOR_EPS, 1 - PRIOR_EPS), rtol=0, atol=1e-5)
    torch.testing.assert_close(out["flow"], ref["flow"], rtol=0, atol=1e-6)
    # the DOGM head's softmax gives the reference's probabilities back (free = 1 - the rest),
    # renormalised where they sum over 1 (dynamic mass landed on a cell that keeps its static mass)
    three = ref["ogm"].clamp_min(PRIOR_EPS)
    free = (1 - ref["ogm"].sum(2, keepdim=True)).clamp_min(PRIOR_EPS)
    torch.testing.assert_close(out["ogm"], three / (three.sum(2, keepdim=True) + free), rtol=0, atol=1e-5)
    assert float(out["ogm"].sum(2).max()) <= 1 + 1e-5
    present = batch["inputs"][:, -1]
    torch.testing.assert_close(
        out["det"][:, 0], present[:, 5].clamp(PRIOR_EPS, 1 - PRIOR_EPS), rtol=0, atol=1e-5
    )
    torch.testing.assert_close(
        out["det"][:, 1], present[:, 2].clamp(PRIOR_EPS, 1 - PRIOR_EPS), rtol=0, atol=1e-5
    )


def test_the_moving_reference_differs_from_persistence_on_a_moving_input():
    """The constant-velocity prior does move something (else the test above proves nothing new)."""
    batch = random_batch(SMALL_GRID)
    with torch.no_grad():
        cv, pt = _net("constant_velocity").eval()(batch), _net("persistence").eval()(batch)
    assert float((cv["veh"] - pt["veh"]).abs().max()) > 0.05
    assert float(cv["flow"].abs().max()) > 0.1 and float(pt["flow"].abs().max()) == 0.0


def test_training_moves_the_network_off_its_reference_and_the_loss_falls():
    net, batch = _net("constant_velocity").train(), random_batch(SMALL_GRID)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(20):
        terms = net.loss(net(batch), batch)
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        losses.append(terms["total"].item())
    assert losses[-1] < 0.95 * losses[0], losses
    assert float(net.encoder.stages[0][0][0].weight.grad.abs().sum()) > 0  # reached the encoder
    assert not torch.equal(net.prior_gain.detach(), torch.ones(3))


def test_an_unknown_prior_is_refused_by_name():
    with pytest.raises(ValueError, match="network.prior must be one of"):
        _net("kalman")

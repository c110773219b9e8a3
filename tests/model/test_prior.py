"""The residual heads over a reference (model/prior.py): an untrained network is the reference."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from helpers import SMALL_GRID, random_batch, tiny_config

from dogmflow.datasets.shards import INPUT_CHANNELS
from dogmflow.model.config import ForecastConfig
from dogmflow.model.network import DogmFlowNet
from dogmflow.model.prior import PRIOR_EPS
from dogmflow.model.references import constant_velocity_forecast, persistence_forecast

S_AND_DYN = [INPUT_CHANNELS.index("S"), INPUT_CHANNELS.index("O_dyn")]  # D^veh's and D^dyn's


def _net(prior: str) -> DogmFlowNet:
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, prior=prior))
    torch.manual_seed(0)
    return DogmFlowNet(cfg, SMALL_GRID)


def _reference(prior: str, batch: dict, n_future: int) -> dict:
    if prior == "persistence":
        return persistence_forecast(batch, n_future)
    return constant_velocity_forecast(batch, n_future, SMALL_GRID)


def _assert_is_reference(out: dict, ref: dict, batch: dict, gain=(1.0, 1.0, 1.0)) -> None:
    def scaled(p: torch.Tensor, g: float) -> torch.Tensor:
        return torch.sigmoid(g * torch.logit(p, eps=PRIOR_EPS))

    torch.testing.assert_close(out["veh"], scaled(ref["veh"], gain[0]), rtol=0, atol=1e-5)
    torch.testing.assert_close(out["flow"], ref["flow"], rtol=0, atol=1e-6)
    # the DOGM head's softmax gives the reference's probabilities back (free = 1 - the rest),
    # renormalised where they sum over 1 (dynamic mass landed on a cell that keeps its static mass)
    three = ref["ogm"].clamp_min(PRIOR_EPS)
    free = (1 - ref["ogm"].sum(2, keepdim=True)).clamp_min(PRIOR_EPS)
    torch.testing.assert_close(out["ogm"], three / (three.sum(2, keepdim=True) + free), rtol=0, atol=1e-5)
    assert float(out["ogm"].sum(2).max()) <= 1 + 1e-5
    present = batch["inputs"][:, -1, S_AND_DYN].clamp(0, 1)  # [S_t, O^dyn_t]
    for k in range(2):
        torch.testing.assert_close(out["det"][:, k], scaled(present[:, k], gain[1 + k]), rtol=0, atol=1e-5)


@pytest.mark.parametrize("prior", ["constant_velocity", "persistence"])
def test_an_untrained_network_outputs_its_reference(prior):
    net, batch = _net(prior).eval(), random_batch(SMALL_GRID)
    inputs = batch["inputs"].clone()
    ref = _reference(prior, batch, net.n.n_future)  # before the forward: it must not alter the batch
    with torch.no_grad():
        out, drawn = net(batch), net.draw_futures(batch, 2)
    assert torch.equal(batch["inputs"], inputs)
    _assert_is_reference(out, ref, batch)
    for future in drawn:  # z moves only the residual heads, which start at 0
        _assert_is_reference(future, ref, batch)


def test_the_gains_scale_the_reference_logits_of_p_veh_d_veh_and_d_dyn_in_that_order():
    net, batch = _net("constant_velocity").eval(), random_batch(SMALL_GRID)
    gain = (2.0, 0.5, 3.0)
    with torch.no_grad():
        net.prior_gain.copy_(torch.tensor(gain))
        out = net(batch)
    _assert_is_reference(out, _reference("constant_velocity", batch, net.n.n_future), batch, gain)


def test_the_moving_reference_differs_from_persistence_on_a_moving_input():
    """The constant-velocity prior does move something (else the tests above prove nothing new)."""
    batch = random_batch(SMALL_GRID)
    with torch.no_grad():
        cv, pt = _net("constant_velocity").eval()(batch), _net("persistence").eval()(batch)
    assert float((cv["veh"] - pt["veh"]).abs().max()) > 0.05
    assert float(cv["flow"].abs().max()) > 0.1 and float(pt["flow"].abs().max()) == 0.0


def test_training_moves_p_veh_off_its_reference_toward_the_target():
    """The residual heads learn: after a few steps P^veh's own BCE is below the reference's."""
    net, batch = _net("persistence").train(), random_batch(SMALL_GRID)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    ref_bce = None
    for step in range(20):
        out = net(batch)
        terms = net.loss(out, batch)
        ref_bce = terms["veh"].item() if step == 0 else ref_bce  # step 0: the net is the reference
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
    assert net.veh_head.out.weight.detach().abs().sum().item() > 0
    net.eval()
    with torch.no_grad():
        after = net.loss(net(batch), batch)["veh"].item()
    assert after < 0.9 * ref_bce, (ref_bce, after)


def test_decode_refuses_a_missing_or_a_spurious_reference():
    batch = random_batch(SMALL_GRID)
    for prior in ("constant_velocity", "none"):
        net = _net(prior).eval()
        with torch.no_grad():
            h, skips = net.encode_past(batch["inputs"])
            future = net.rollout(h, net.present(h)[0])
            wrong = None if prior != "none" else _net("persistence").prior(batch)
            with pytest.raises(ValueError, match="pass decode"):
                net.decode(future, skips, wrong)


def test_an_unknown_prior_is_refused_when_the_config_is_read():
    with pytest.raises(ValueError, match="network.prior must be one of"):
        ForecastConfig.from_dict({"network": {"prior": "kalman"}})

"""The forecasting network: warping, the loss terms by hand, gradients, size, overfitting, checkpoints."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import torch
from helpers import SMALL_GRID, free_port, random_batch, tiny_config

from dogmflow.datasets.flow import backward_warp
from dogmflow.datasets.grid import SAMPLE_GRID, GridSpec
from dogmflow.model.config import ABLATIONS, ForecastConfig, LossConfig, NetworkConfig
from dogmflow.model.losses import forecast_losses
from dogmflow.model.network import DogmFlowNet
from dogmflow.model.registry import count_parameters
from dogmflow.model.warp import FlowWarp

#: ``--set`` arguments for a tiny network (seconds per step on a CPU), for the CLI tests.
TINY_NETWORK_SETS = [
    arg
    for setting in (
        "network.encoder_channels=[8,8,8,16]",
        "network.hidden=16",
        "network.lstm_layers=1",
        "network.gru_layers=1",
        "network.head_channels=[8,8,8]",
        "network.latent_dim=4",
        "network.future_encoder_channels=[4,4,8,8]",
    )
    for arg in ("--set", setting)
]


# -- warping -------------------------------------------------------------------------------------
def test_zero_flow_warps_a_grid_to_itself():
    warp = FlowWarp(SAMPLE_GRID)
    grid = torch.rand(2, 3, 240, 240)
    # up to float32 rounding of the sampling coordinates (2u + 1) / W - 1: ~1e-5 of a cell
    torch.testing.assert_close(warp(grid, torch.zeros(2, 2, 240, 240)), grid, rtol=0, atol=5e-5)


@pytest.mark.parametrize("dx, dy", [(1.0, 0.0), (0.0, -0.5), (-2.25, 0.75)])
def test_a_one_hot_cell_moves_exactly_with_an_integer_cell_flow(dx, dy):
    """Backward flow (dx, dy) at a cell p pulls the value from p + (dx, dy) (docs/design.md)."""
    warp = FlowWarp(SAMPLE_GRID)
    previous = torch.zeros(1, 1, 240, 240)
    x0, y0 = SAMPLE_GRID.metres_from_cell(100, 80)
    previous[0, 0, 100, 80] = 1.0
    flow = torch.zeros(1, 2, 240, 240)
    flow[0, 0], flow[0, 1] = dx, dy
    out = warp(previous, flow)[0, 0]
    r, c, _ = SAMPLE_GRID.cell_index(float(x0) - dx, float(y0) - dy)  # the cell that reads (r0, c0)
    assert out[int(r), int(c)] == pytest.approx(1.0, abs=1e-6) and float(out.sum()) == pytest.approx(
        1.0, abs=1e-5
    )
    reference = backward_warp(previous[0, 0].numpy(), flow[0].numpy(), SAMPLE_GRID)
    np.testing.assert_allclose(out.numpy(), reference, atol=1e-5)


def test_the_warp_matches_the_opencv_reference_on_a_fractional_flow_field():
    rng = np.random.default_rng(0)
    previous = rng.random((240, 240)).astype(np.float32)
    flow = rng.normal(0, 1.5, (2, 240, 240)).astype(np.float32)
    out = FlowWarp(SAMPLE_GRID)(torch.from_numpy(previous)[None, None], torch.from_numpy(flow)[None])[
        0, 0
    ].numpy()
    # exact bilinear with zero padding outside, at the source cells the grid spec gives
    from scipy.ndimage import map_coordinates

    x, y = SAMPLE_GRID.cell_centres()
    r, c = SAMPLE_GRID.cell_from_metres(x + flow[0], y + flow[1])
    exact = map_coordinates(previous.astype(np.float64), [r, c], order=1, mode="grid-constant", cval=0.0)
    np.testing.assert_allclose(out, exact, atol=1e-4)
    # OpenCV's remap interpolates in 1/32-cell fixed point: agreement to that precision
    np.testing.assert_allclose(out, backward_warp(previous, flow, SAMPLE_GRID), atol=0.035)


def test_the_flow_head_receives_gradient_from_the_warped_loss_alone():
    cfg = tiny_config()
    lam = {f: 0.0 for f in ("det", "veh", "flow", "unk", "stat", "dyn", "warp_dyn", "kl")}
    cfg = cfg.with_overrides({f"loss.{k}": v for k, v in lam.items()})
    torch.manual_seed(0)
    net = DogmFlowNet(cfg, SMALL_GRID).train()
    batch = random_batch(SMALL_GRID)
    terms = net.loss(net(batch), batch)
    assert set(k for k in terms if k != "total") >= {"warp_veh"}
    terms["total"].backward()
    assert net.flow_head.out.weight.grad.abs().sum() > 0  # the flow branch of the prediction head
    assert float(terms["total"].detach()) == pytest.approx(0.1 * float(terms["warp_veh"].detach()))


# -- the loss, term by term ------------------------------------------------------------------------
def test_each_loss_term_matches_a_hand_computed_value():
    z = torch.zeros
    out = {
        "det_logits": z(1, 2, 2, 2),
        "veh_logits": z(1, 1, 2, 2),
        "veh": torch.full((1, 1, 2, 2), 0.5),
        "flow": torch.tensor([[[[[1.0, 0.0], [0.0, 0.0]], [[0.0, 2.0], [0.0, 0.0]]]]]),
        "ogm": torch.full((1, 1, 3, 2, 2), 0.5),
        "w_veh": torch.tensor([[[[1.0, 0.5], [0.0, 1.0]]]]),
        "w_dyn": torch.ones(1, 1, 2, 2),
        "mu_q": torch.tensor([[1.0, 0.0]]),
        "logvar_q": z(1, 2),
        "mu_p": z(1, 2),
        "logvar_p": torch.tensor([[0.0, math.log(4.0)]]),
    }
    stat = torch.tensor([[0.0, 0.9], [0.2, 0.0]])
    batch = {
        "det": torch.ones(1, 2, 2, 2),
        "fut_veh": torch.tensor([[[[1.0, 0.0], [0.0, 0.0]]]]),
        "fut_flow": torch.tensor([[[[[0.5, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]]]]),
        "fut_ogm": torch.stack([torch.tensor([[1.0, 0.0], [0.0, 0.0]]), stat, z(2, 2)])[None, None],
    }
    t = forecast_losses(out, batch, LossConfig(flow=10.0), NetworkConfig())
    ln2 = math.log(2.0)
    expected = {
        "det_veh": ln2,
        "det_dyn": ln2,
        "veh": ln2,
        "flow": (0.5 + 2.0) / 4,  # masked: (0,0) by its true flow, (0,1) by O_stat 0.9 > 0.5
        "ogm_unk": 0.25,
        "ogm_stat": (0.25 + 0.16 + 0.09 + 0.25) / 4,
        "ogm_dyn": 0.25,
        "warp_veh": (ln2 - math.log(0.75) - math.log(1 - 1e-6) + ln2) / 4,  # W.P = [[.5, .25], [0, .5]]
        "warp_dyn": ln2,
        "kl": 0.5 * (2.0 - 1.0) + 0.5 * (math.log(4.0) + 0.25 - 1.0),
    }
    for name, value in expected.items():
        assert float(t[name]) == pytest.approx(value, rel=1e-5, abs=1e-6), name
    weights = {
        "det_veh": 0.25,
        "det_dyn": 0.25,
        "veh": 1,
        "flow": 10,
        "ogm_unk": 1,
        "ogm_stat": 1,
        "ogm_dyn": 6,
        "warp_veh": 0.1,
        "warp_dyn": 0.01,
        "kl": 0.005,
    }
    assert float(t["total"]) == pytest.approx(sum(weights[k] * v for k, v in expected.items()), rel=1e-5)


def test_lambda_flow_follows_the_dataset():
    assert ForecastConfig(dataset="nuscenes").resolve().loss.flow == 10.0
    assert ForecastConfig(dataset="lyft").resolve().loss.flow == 50.0
    assert ForecastConfig(dataset="lyft", loss=LossConfig(flow=3.0)).resolve().loss.flow == 3.0


# -- the network -----------------------------------------------------------------------------------
def test_the_paper_size_network_has_9_4_million_parameters_within_15_percent():
    net = DogmFlowNet(ForecastConfig())
    rows = count_parameters(net)
    assert abs(rows["total"] - 9.4e6) / 9.4e6 < 0.15, rows
    assert rows["lstms"] > rows["sgru"] > rows["ogm_head"] > 0


def test_outputs_follow_the_contract_and_ogm_probabilities_sum_to_at_most_one():
    torch.manual_seed(0)
    net = DogmFlowNet(tiny_config(), SMALL_GRID).eval()
    with torch.no_grad():
        out = net(random_batch(SMALL_GRID))
    shapes = {
        "veh": (2, 5, 32, 32),
        "flow": (2, 5, 2, 32, 32),
        "ogm": (2, 5, 3, 32, 32),
        "det": (2, 2, 32, 32),
        "w_veh": (2, 5, 32, 32),
        "w_dyn": (2, 5, 32, 32),
    }
    for key, shape in shapes.items():
        assert tuple(out[key].shape) == shape and torch.isfinite(out[key]).all(), key
    assert float(out["ogm"].sum(dim=2).max()) <= 1 + 1e-5 and float(out["veh"].min()) >= 0
    torch.testing.assert_close(out["w_veh"][:, 0], net.warp(out["det"][:, :1], out["flow"][:, 0])[:, 0])


def test_evaluation_uses_the_mean_of_p_and_sampling_varies():
    torch.manual_seed(0)
    net = DogmFlowNet(tiny_config(), SMALL_GRID).eval()
    batch = random_batch(SMALL_GRID)
    with torch.no_grad():
        a, b = net(batch)["veh"], net(batch)["veh"]
        s1, s2 = net(batch, sample=True)["veh"], net(batch, sample=True)["veh"]
        d1, d2 = net.draw_futures(batch, 2)
    assert torch.equal(a, b) and not torch.equal(s1, s2) and not torch.equal(d1["veh"], d2["veh"])
    torch.manual_seed(7)
    with torch.no_grad():
        one = net(batch, sample=True)["veh"]
    torch.manual_seed(7)
    with torch.no_grad():
        again = net.draw_futures(batch, 1)[0]["veh"]
    torch.testing.assert_close(one, again)  # the shortcut draws the same futures


@pytest.mark.parametrize("row", list(ABLATIONS))
def test_every_table_iii_row_is_a_config_with_its_own_terms(row):
    cfg = tiny_config().with_overrides(ABLATIONS[row])
    torch.manual_seed(0)
    net = DogmFlowNet(cfg, SMALL_GRID).train()
    batch = random_batch(SMALL_GRID)
    terms = net.loss(net(batch), batch)
    n = cfg.network
    assert ("flow" in terms) == n.flow and ("ogm_dyn" in terms) == n.ogm and ("det_veh" in terms) == n.det_veh
    assert ("warp_veh" in terms) == (n.det_veh and n.flow and cfg.loss.warp_veh > 0)
    assert ("warp_dyn" in terms) == (n.det_dyn and n.flow and n.ogm and cfg.loss.warp_dyn > 0)
    terms["total"].backward()


def car_batch(grid: GridSpec, B: int = 2) -> dict:
    """A 4 x 2-cell car per sample driving one cell up per step, a static wall, a DOGM that agrees."""
    H, W = grid.shape
    batch = {k: v.zero_() for k, v in random_batch(grid, B).items() if torch.is_tensor(v)}
    batch["scene"] = ["car"] * B
    for i in range(B):
        c0 = 6 + 12 * i
        for slot in range(8):
            r = 20 - (slot - 2)
            frame = torch.zeros(3, H, W)
            frame[0] = 0.2
            frame[1, 2:4, :] = 0.9
            frame[2, r : r + 4, c0 : c0 + 2] = 0.9
            if slot < 3:
                batch["inputs"][i, slot, :3] = frame
                batch["inputs"][i, slot, 3, r : r + 4, c0 : c0 + 2] = 0.5
                batch["inputs"][i, slot, 5, r : r + 4, c0 : c0 + 2] = 1.0
                if slot == 2:
                    batch["det"][i, :, r : r + 4, c0 : c0 + 2] = 1.0
                continue
            batch["fut_veh"][i, slot - 3, r : r + 4, c0 : c0 + 2] = 1.0
            batch["fut_flow"][i, slot - 3, 0, r : r + 4, c0 : c0 + 2] = -grid.resolution
            batch["fut_ogm"][i, slot - 3] = frame
    return batch


@pytest.mark.slow
def test_a_small_batch_is_overfitted():
    torch.manual_seed(0)
    net = DogmFlowNet(tiny_config(), SMALL_GRID).train()
    batch = car_batch(SMALL_GRID)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses, vehicle = [], []
    for _ in range(150):
        terms = net.loss(net(batch), batch)
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        losses.append(terms["total"].item())
        vehicle.append(terms["veh"].item())
    assert losses[-1] < 0.1 * losses[0], (losses[0], losses[-1])
    assert vehicle[-1] < 0.1 * vehicle[0], (vehicle[0], vehicle[-1])  # P^veh itself learnt the car


# -- training, checkpoints ---------------------------------------------------------------------------
def _weights(run_dir):
    from safetensors.torch import load_file

    from dogmflow.model.checkpoint import resolve_checkpoint

    return load_file(os.path.join(resolve_checkpoint(run_dir), "model.safetensors"))


@pytest.mark.slow
def test_resume_is_exact_2n_steps_equal_n_then_resume_then_n(forecast_store, tmp_path):
    """4 steps straight == 2 steps, a fresh process state, resume, 2 more (across an epoch edge)."""
    from dogmflow.model.train import train

    cfg = tiny_config(batch_size=2, epochs=10, checkpoint_every=0, val_every_epoch=False)
    straight = train(
        cfg.with_overrides({"train.max_steps": 4}), forecast_store, str(tmp_path / "a"), progress=False
    )
    train(cfg.with_overrides({"train.max_steps": 2}), forecast_store, str(tmp_path / "b"), progress=False)
    torch.manual_seed(12345)  # whatever the process did in between must not matter
    resumed = train(
        cfg.with_overrides({"train.max_steps": 4}),
        forecast_store,
        str(tmp_path / "b"),
        resume=True,
        progress=False,
    )
    assert straight.steps == resumed.steps == 4
    a, b = _weights(tmp_path / "a"), _weights(tmp_path / "b")
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name
    assert straight.last_terms == resumed.last_terms


@pytest.mark.slow
def test_checkpoints_hold_weights_optimizer_rng_state_and_config_and_load_without_pickle(
    forecast_store, tmp_path
):
    import json

    from dogmflow.model.checkpoint import load_config, load_weights, resolve_checkpoint
    from dogmflow.model.train import train

    cfg = tiny_config(batch_size=2, epochs=1, val_every_epoch=True)
    result = train(cfg, forecast_store, str(tmp_path / "run"), progress=False)
    folder = resolve_checkpoint(str(tmp_path / "run"))
    assert sorted(os.listdir(folder)) == [
        "config.json",
        "model.safetensors",
        "optimizer.pt",
        "rng.pt",
        "trainer_state.json",
    ]
    for name in ("optimizer.pt", "rng.pt"):
        torch.load(os.path.join(folder, name), weights_only=True)  # plain tensors and containers only
    state = json.load(open(os.path.join(folder, "trainer_state.json")))
    assert state["step"] == result.steps == 2 and state["epoch"] == 1 and state["metrics"]["batches"] == 1
    assert load_config(folder).loss.flow == 10.0  # resolved from the store's dataset
    net = DogmFlowNet(load_config(folder))
    load_weights(net, folder)
    assert os.path.isdir(tmp_path / "run" / "tb") and os.path.isfile(tmp_path / "run" / "metrics.jsonl")
    assert "veh" in result.val_metrics["metrics"] or result.val_metrics["metrics"]


def test_validation_every_n_steps_gives_points_inside_an_epoch_and_trains_on_the_split_asked(
    forecast_store, tmp_path
):
    from dogmflow.model.train import train

    cfg = tiny_config(batch_size=1, epochs=1, val_every_epoch=False, val_every_steps=2)
    cfg = cfg.with_overrides({"train.train_split": "val"})  # the 2 val samples: one epoch of 2 steps
    result = train(cfg, forecast_store, str(tmp_path / "run"), progress=False)
    assert result.steps == 2
    with open(tmp_path / "run" / "metrics.jsonl") as f:
        lines = [json.loads(line) for line in f]
    assert [line["step"] for line in lines] == [2] and lines[0]["epoch"] == 0  # mid-epoch, not its end
    with open(tmp_path / "run" / "config.json") as f:
        ran = json.load(f)["ran"]
    assert ran["device"] == "cpu" and ran["bf16_autocast"] is False  # the config asks bf16; CPU ignores it


def test_a_non_finite_loss_stops_the_run_and_names_the_batch(forecast_store, tmp_path, monkeypatch):
    from dogmflow.model import train as train_module

    real = train_module.ShardDataset.__getitem__

    def poisoned(self, k):
        item = real(self, k)
        item["fut_ogm"][0, 0, 0, 0] = float("nan")
        return item

    monkeypatch.setattr(train_module.ShardDataset, "__getitem__", poisoned)
    cfg = tiny_config(batch_size=2, epochs=1, val_every_epoch=False)
    with pytest.raises(train_module.NonFiniteLoss, match=r"step 0.*scene-a#\d"):
        train_module.train(cfg, forecast_store, str(tmp_path / "run"), progress=False)


@pytest.mark.slow
def test_train_predict_and_summary_commands(forecast_store, tmp_path, capsys):
    """The CLI end to end on a tiny network: train 2 steps, a panel and its GIF, the summary."""
    import cv2

    from dogmflow.pipeline.cli import main

    run = str(tmp_path / "run")
    tiny = list(TINY_NETWORK_SETS)
    assert (
        main(
            [
                "train",
                "--store",
                forecast_store,
                "--out",
                run,
                "--epochs",
                "1",
                "--batch-size",
                "2",
                "--workers",
                "0",
                "--no-progress",
            ]
            + tiny
        )
        == 0
    )
    assert "trained dogmflow for 2 steps" in capsys.readouterr().out
    out = str(tmp_path / "pred")
    assert (
        main(
            ["predict", run, "--store", forecast_store, "--out", out, "--scene", "scene-b", "--samples", "2"]
        )
        == 0
    )
    with np.load(os.path.join(out, "scene-b_001.npz")) as z:
        assert (
            z["veh"].shape == (5, 240, 240)
            and z["flow"].shape == (5, 2, 240, 240)
            and z["w_dyn"].shape == (5, 240, 240)
        )
    panel = cv2.imread(os.path.join(out, "scene-b_001.png"))
    assert panel is not None and panel.shape[0] > 9 * 240 and panel.shape[1] > 8 * 240
    assert os.path.getsize(os.path.join(out, "scene-b_001.gif")) > 0
    with np.load(os.path.join(out, "scene-b_001_samples2.npz")) as z:
        assert z["veh"].shape == (2, 5, 240, 240)
    assert main(["model-summary", "--checkpoint", run]) == 0
    assert "total" in capsys.readouterr().out


@pytest.mark.slow
def test_ddp_under_torchrun_on_three_cpu_processes_with_batch_4(forecast_store, tmp_path):
    """torchrun --nproc_per_node 3 (gloo, a free port): batch 4 splits 2 + 1 + 1, rank 0 saves."""
    import json
    import subprocess
    import sys

    run = str(tmp_path / "ddp")
    tiny = list(TINY_NETWORK_SETS)
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "3",
        "--master_port",
        str(free_port()),
        "-m",
        "dogmflow.pipeline.cli",
        "train",
        "--store",
        forecast_store,
        "--out",
        run,
        "--epochs",
        "1",
        "--batch-size",
        "4",
        "--workers",
        "0",
        "--no-progress",
    ] + tiny
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    config = json.load(open(os.path.join(run, "config.json")))
    assert config["world_size"] == 3 and config["rank_batches"] == [2, 1, 1]
    state = json.load(
        open(
            os.path.join(
                run,
                "checkpoints",
                open(os.path.join(run, "checkpoints", "latest")).read().strip(),
                "trainer_state.json",
            )
        )
    )
    assert state["step"] == 1  # 4 samples, one global batch of 4


def test_the_fast_upsampling_is_the_transposed_convolution():
    from dogmflow.model.layers import Upsample2x

    torch.manual_seed(0)
    up = Upsample2x(8, 5)
    x = torch.randn(2, 8, 7, 9)
    reference = torch.nn.functional.conv_transpose2d(x, up.weight, up.bias, stride=2)
    torch.testing.assert_close(up(x), reference, rtol=1e-5, atol=1e-5)


def test_soft_iou_term_is_one_minus_the_metric_and_off_by_default():
    from dogmflow.model.losses import soft_iou_loss
    from dogmflow.model.metrics import MetricAccumulator

    g = torch.zeros(2, 3, 4, 4)
    g[0, :, 1:3, 1:3] = 1  # a 2 x 2 vehicle in the first sample at every tau
    p = torch.full_like(g, 0.25, requires_grad=True)
    # per tau: inter 4 * 0.25 = 1, union 32 * 0.25 + 4 - 1 = 11
    assert float(soft_iou_loss(p.detach(), g)) == pytest.approx(1 - 1 / 11, rel=1e-6)
    assert float(soft_iou_loss(g, g)) == 0.0
    soft_iou_loss(p, g).backward()
    assert (p.grad[g > 0] < 0).all() and (p.grad[g == 0] > 0).all()  # more mass on the car, less off it
    acc = MetricAccumulator()
    acc.update({"veh": p.detach()}, {"fut_veh": g, "fut_flow": torch.zeros(2, 3, 2, 4, 4)})
    assert float(soft_iou_loss(p.detach(), g)) == pytest.approx(
        1 - acc.result()["metrics"]["veh/soft_iou"]["mean"], rel=1e-6
    )
    assert "soft_iou" not in forecast_losses(
        {"veh_logits": torch.zeros(1, 1, 2, 2), "veh": torch.full((1, 1, 2, 2), 0.5)},
        {"fut_veh": torch.zeros(1, 1, 2, 2), "fut_ogm": torch.zeros(1, 1, 3, 2, 2)},
        LossConfig(flow=10.0),
        NetworkConfig(det_veh=False, det_dyn=False, flow=False, ogm=False),
    )

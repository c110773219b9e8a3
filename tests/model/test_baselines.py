"""PredNet and PredRNN baselines: contract shapes and ranges, the sampling schedule, no future
leakage at evaluation, overfitting one tiny batch, and a real batch from the demo store."""

from __future__ import annotations

import math

import pytest
import torch

from dogmflow.model.baselines import (
    PredNetConfig,
    PredRNN,
    PredRNNConfig,
    build_prednet,
    build_predrnn,
    n_parameters,
    sampling_probabilities,
)
from dogmflow.model.metrics import MetricAccumulator

torch.set_num_threads(1)
TINY_PREDNET = PredNetConfig(layer_channels=(8, 8))
TINY_PREDRNN = PredRNNConfig(hidden=8, layers=2, kernel=3, patch=2)
FUTURE_KEYS = ("fut_veh", "fut_flow", "fut_ogm", "fut_ped", "fut_cyc")


def moving_block_batch(B: int = 2, H: int = 16, W: int = 16) -> dict[str, torch.Tensor]:
    """A 3x3 vehicle moving one cell (0.25 m) up per frame past a static wall; 8 frames in all."""
    frames = torch.zeros(B, 8, 6, H, W)  # [O_unk, O_stat, O_dyn, vx, vy, S] per frame
    frames[:, :, 0, -3:, -3:] = 1.0  # an unknown corner
    frames[:, :, 1, :, 1] = 1.0  # a wall along x
    for k in range(8):
        for b in range(B):
            r, col = 12 - k, 6 + 3 * b
            frames[b, k, 2, r : r + 3, col : col + 3] = 1.0
            frames[b, k, 5, r : r + 3, col : col + 3] = 1.0
            frames[b, k, 3, r : r + 3, col : col + 3] = 0.5  # +x (up) at 0.25 m / 0.5 s
    batch = {
        "inputs": frames[:, :3].clone(),
        "fut_veh": frames[:, 3:, 5].clone(),
        "fut_ogm": frames[:, 3:, :3].clone(),
        "fut_flow": torch.zeros(B, 5, 2, H, W),
        "fut_ped": torch.zeros(B, 5, 2, H, W),
        "fut_cyc": torch.zeros(B, 5, 2, H, W),
        "det": frames[:, 2, [5, 2]].clone(),
    }
    batch["fut_flow"][:, :, 0] = -0.25 * batch["fut_veh"]  # it was one cell further down (-x)
    return batch


MODELS = {
    "prednet": lambda: build_prednet(TINY_PREDNET),
    "predrnn4": lambda: build_predrnn(TINY_PREDRNN, channels=4),
    "predrnn6": lambda: build_predrnn(TINY_PREDRNN, channels=6),
}


@pytest.mark.parametrize("name", sorted(MODELS))
def test_outputs_keep_the_contract(name):
    torch.manual_seed(0)
    model = MODELS[name]()
    batch = moving_block_batch()
    out = model(batch, step=0)
    assert out["veh"].shape == (2, 5, 16, 16) and out["ogm"].shape == (2, 5, 3, 16, 16)
    for key in ("veh", "ogm"):
        assert out[key].min() >= 0 and out[key].max() <= 1 and torch.isfinite(out[key]).all()
    if name == "predrnn6":
        assert out["flow"].shape == (2, 5, 2, 16, 16) and torch.isfinite(out["flow"]).all()
    else:
        assert "flow" not in out
    assert out["frames"].shape[1] == 7
    terms = model.loss(out, batch)
    assert set(terms) >= {"total", "mse"} and terms["total"].dim() == 0 and torch.isfinite(terms["total"])
    terms["total"].backward()
    assert all(p.grad is not None for p in model.parameters())
    if name.startswith("predrnn"):
        assert 0 <= terms["decouple"].item() <= 1
        assert terms["total"].item() == pytest.approx(terms["mse"].item() + 0.1 * terms["decouple"].item())


def test_reverse_scheduled_sampling_schedule():
    cfg = PredRNNConfig()  # 25k .. 50k, alpha 5k
    assert sampling_probabilities(0, cfg) == (0.5, 0.5)
    assert sampling_probabilities(24999, cfg) == (0.5, 0.5)
    r, e = sampling_probabilities(30000, cfg)
    assert r == pytest.approx(1 - 0.5 * math.exp(-1)) and e == pytest.approx(0.4)
    r, e = sampling_probabilities(37500, cfg)
    assert r == pytest.approx(1 - 0.5 * math.exp(-2.5)) and e == pytest.approx(0.25)
    assert sampling_probabilities(50000, cfg) == (1.0, 0.0) == sampling_probabilities(10**6, cfg)
    short = PredRNNConfig(rss_start=10, rss_end=20, rss_alpha=2.0)
    assert sampling_probabilities(12, short) == pytest.approx((1 - 0.5 * math.exp(-1), 0.4))
    # The mixing follows the probability, sample by sample.
    torch.manual_seed(0)
    mixed = PredRNN._mix(torch.ones(4000, 1, 1, 1), torch.zeros(4000, 1, 1, 1), 0.25)
    assert abs(mixed.mean().item() - 0.25) < 0.03


def nan_futures(batch: dict) -> dict:
    return {k: (torch.full_like(v, float("nan")) if k in FUTURE_KEYS else v) for k, v in batch.items()}


@pytest.mark.parametrize("name", sorted(MODELS))
def test_evaluation_never_reads_the_future(name):
    torch.manual_seed(0)
    model = MODELS[name]()
    batch = nan_futures(moving_block_batch())
    model.eval()
    with torch.no_grad():
        for step in (None, 0):
            out = model(batch, step=step)
            assert all(torch.isfinite(out[k]).all() for k in ("veh", "ogm", "frames"))
    if name == "prednet":  # no schedule: its futures are its own predictions in training too
        model.train()
        assert torch.isfinite(model(batch, step=0)["frames"]).all()
    else:
        model.train()
        with torch.no_grad():
            late = model(batch, step=50000)  # end of the schedule: futures predicted, never read
            assert torch.isfinite(late["frames"]).all()
            early = model(batch, step=0)  # eta = 0.5 over 2 samples x 4 future inputs: truth is read
            assert not torch.isfinite(early["frames"]).all()


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(MODELS))
def test_overfits_one_tiny_batch(name):
    torch.manual_seed(0)
    model = MODELS[name]()
    batch = moving_block_batch(B=1)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    first, last = None, None
    for it in range(600):  # noqa: B007 (read after the loop)  about 360 (PredNet) and 230 (PredRNN) iterations are needed
        terms = model.loss(model(batch, step=10**6), batch)
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        first = terms["mse"].item() if first is None else first
        last = terms["mse"].item()
        if last < 0.1 * first:
            break
    assert last < 0.1 * first, f"{name}: mse {first:.4f} -> {last:.4f} after {it + 1} iterations"


def test_baselines_run_on_a_real_batch_and_feed_the_metrics(forecast_store):
    """A batch read back from Zarr shards (the session's test store: never a local run's, which
    would make the test depend on what the checkout happens to hold)."""
    from dogmflow.datasets.shards import ShardDataset

    data = ShardDataset(forecast_store, "val")
    batch = {k: v.unsqueeze(0) for k, v in data[0].items() if k != "scene"}
    models = {
        "prednet": build_prednet(PredNetConfig(layer_channels=(8, 8, 8))),
        "predrnn6": build_predrnn(PredRNNConfig(hidden=8, layers=2, kernel=3), channels=6),
    }
    for name, model in models.items():
        model.eval()
        with torch.no_grad():
            out = model(batch)
        assert out["veh"].shape == (1, 5, 240, 240) and out["ogm"].shape == (1, 5, 3, 240, 240), name
        assert torch.isfinite(model.loss(out, batch)["total"]), name
        acc = MetricAccumulator()
        acc.update(out, batch)
        metrics = acc.result()["metrics"]
        assert metrics["veh/soft_iou"]["mean"] is not None and metrics["ogm/mse_unk"]["mean"] is not None, (
            name
        )
        if name == "predrnn6":
            assert out["flow"].shape == (1, 5, 2, 240, 240) and "flow/epe" in metrics


def test_default_sizes_are_the_paper_era_ones():
    assert 6.5e6 < n_parameters(build_prednet()) < 7.5e6  # Lotter et al.'s KITTI PredNet: 6.9 M
    assert build_predrnn().config.hidden == 128 and build_predrnn().config.layers == 4
    assert build_predrnn(channels=6).config.frame_channels == 6
    with pytest.raises(ValueError, match="frame_channels"):
        build_predrnn(channels=5)
    with pytest.raises(ValueError, match="multiple of"):
        build_predrnn(TINY_PREDRNN)({"inputs": torch.zeros(1, 3, 6, 15, 15)})


def test_the_curriculum_scales_to_the_run_and_ends_with_predicted_futures():
    """A 40-step run: the reference's 25 k / 50 k of 80 k iterations become steps 12.5 / 25."""
    cfg = PredRNNConfig()
    assert sampling_probabilities(12, cfg, total_steps=40) == (0.5, 0.5)
    r, e = sampling_probabilities(15, cfg, total_steps=40)  # alpha = 5 k * 40 / 80 k = 2.5 steps
    assert r == pytest.approx(1 - 0.5 * math.exp(-1)) and e == pytest.approx(0.5 - 0.5 * 2.5 / 12.5)
    assert sampling_probabilities(39, cfg, total_steps=40) == (1.0, 0.0)  # the last step: all predicted
    assert sampling_probabilities(39, cfg) == (0.5, 0.5)  # unscaled, the run would never leave phase 1
    model = build_predrnn(PredRNNConfig(hidden=4, layers=1))
    with pytest.raises(ValueError, match="total_steps"):
        model.set_total_steps(0)
    model.set_total_steps(40)
    assert model.total_steps == 40


@pytest.mark.slow
def test_train_sets_the_predrnn_run_length(forecast_store, tmp_path):
    import json

    from dogmflow.model.config import ForecastConfig
    from dogmflow.model.train import train

    cfg = ForecastConfig(arch="predrnn", baseline={"hidden": 4, "layers": 1}).with_overrides(
        {"train.max_steps": 2, "train.batch_size": 2, "train.workers": 0, "train.val_every_epoch": False}
    )
    seen = []
    original = PredRNN.forward

    def spy(self, batch, step=None):
        seen.append((step, self.total_steps))
        return original(self, batch, step)

    PredRNN.forward = spy
    try:
        train(cfg, forecast_store, str(tmp_path / "run"), progress=False)
    finally:
        PredRNN.forward = original
    assert [s for s in seen if s[0] is not None] == [(0, 2), (1, 2)]
    assert json.load(open(tmp_path / "run" / "config.json"))["train"]["max_steps"] == 2


@pytest.mark.slow
def test_a_budgeted_predrnn_run_keeps_its_projected_length_across_a_resume(
    forecast_store, tmp_path, monkeypatch
):
    """With train.max_minutes, PredRNN's schedule follows the run length projected from the step
    rate, shorter than max_steps; the checkpoint keeps it, so the resumed run is on that schedule,
    not on max_steps'."""
    import json

    from dogmflow.model.config import ForecastConfig
    from dogmflow.model.train import train

    cfg = ForecastConfig(arch="predrnn", baseline={"hidden": 4, "layers": 1}).with_overrides(
        {
            "train.batch_size": 2,
            "train.workers": 0,
            "train.val_every_epoch": False,
            "train.max_minutes": 0.05,  # 3 s of a 100 000-step run
            "train.max_steps": 100_000,
            "train.epochs": 100_000,
        }
    )
    train(cfg, forecast_store, str(tmp_path / "run"), progress=False)
    with open(tmp_path / "run" / "checkpoints" / "latest") as f:
        latest = f.read().strip()
    state = json.load(open(tmp_path / "run" / "checkpoints" / latest / "trainer_state.json"))
    assert 0 < state["projected_steps"] < 100_000
    lengths = []
    original = PredRNN.set_total_steps
    monkeypatch.setattr(PredRNN, "set_total_steps", lambda self, n: (lengths.append(n), original(self, n))[1])
    train(cfg, forecast_store, str(tmp_path / "run"), resume=True, progress=False)
    assert lengths == [100_000, state["projected_steps"]]  # built for max_steps, then the kept length

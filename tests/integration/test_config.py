"""One config story: every stage's config is loaded by the same helper, which refuses unknown keys
(naming the key and the config), the named configs in configs/ load, and --set reaches every stage."""

from __future__ import annotations

import json

import pytest

from dogmflow.datasets import settings
from dogmflow.datasets.settings import ConfigError
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.lss_seg.config import LssConfig
from dogmflow.model.config import ForecastConfig
from dogmflow.model.registry import build_model
from dogmflow.pipeline.cli import build_parser
from dogmflow.pipeline.cli.data import dogm_config
from dogmflow.pipeline.cli.lss import lss_config
from dogmflow.pipeline.cli.model import forecast_config
from dogmflow.pipeline.run_config import RunConfig


@pytest.mark.parametrize(
    "load, where",
    [
        (lambda d: DogmConfig.from_dict(d), "the DOGM config"),
        (lambda d: LssConfig.from_dict(d), "the LSS config"),
        (lambda d: ForecastConfig.from_dict({"train": d}), "section 'train' of the model config"),
        (lambda d: ForecastConfig.from_dict(d), "the model config"),
        (
            lambda d: build_model(ForecastConfig(arch="prednet", baseline=d)),
            "the PredNetConfig settings (baseline.*)",
        ),
    ],
)
def test_an_unknown_key_is_refused_naming_the_key_and_the_config(load, where):
    with pytest.raises(ConfigError) as info:
        load({"n_partcles": 5})
    assert "'n_partcles'" in str(info.value) and where in str(info.value)


def test_lists_become_tuples_only_where_the_field_is_a_tuple():
    cfg = DogmConfig.from_dict({"ego_box_x": [-1.0, 3.0], "rows": 10})
    assert cfg.ego_box_x == (-1.0, 3.0) and cfg.rows == 10
    assert LssConfig.from_dict(LssConfig().to_dict()) == LssConfig()  # round trip, bev_grid dropped
    f = ForecastConfig.from_dict({"network": {"head_channels": [8, 8, 8]}})
    assert f.network.head_channels == (8, 8, 8)
    assert ForecastConfig.from_dict(json.loads(json.dumps(f.to_dict()))) == f


def test_the_named_configs_load_and_differ_where_they_should():
    paper, demo, tiny = (RunConfig.load(n) for n in ("paper", "demo", "tiny"))
    assert paper.dogm == DogmConfig() and paper.lss == LssConfig() and list(paper.networks) == ["dogmflow"]
    assert paper.networks["dogmflow"] == ForecastConfig()
    assert (
        demo.lss.image_h == 64 and demo.lss.steps == 300 and demo.networks["dogmflow"].train.max_steps == 40
    )
    assert demo.networks["predrnn6"].baseline == {"frame_channels": 6, "hidden": 32, "layers": 2}
    assert demo.networks["prednet"].train.lr == demo.model.train.lr == 1e-3  # the model section is the base
    assert (
        tiny.dogm.rows == 200
        and tiny.lss.encoder == "tiny"
        and tiny.networks["dogmflow"].network.hidden == 16
    )
    # The resolved config round-trips: what a run saves is what it ran with.
    assert RunConfig.from_dict(json.loads(json.dumps(tiny.to_dict()))) == tiny


def test_set_reaches_every_section_and_a_typo_is_named():
    cfg = RunConfig.load(
        "tiny",
        {
            "dogm.n_particles": 1234,
            "lss.steps": 7,
            "model.train.lr": 0.5,
            "networks.prednet.train.max_steps": 9,
        },
    )
    assert cfg.dogm.n_particles == 1234 and cfg.lss.steps == 7
    assert cfg.networks["dogmflow"].train.lr == 0.5 and cfg.networks["prednet"].train.max_steps == 9
    with pytest.raises(ConfigError, match="'lss.stepz' in config tiny"):
        RunConfig.load("tiny", {"lss.stepz": 1})
    with pytest.raises(ConfigError, match="unknown key 'dgm' in the run config"):
        RunConfig.from_dict({"dgm": {}})
    with pytest.raises(ConfigError, match="not found"):
        settings.config_path("no-such-config")


def test_stage_commands_take_config_flags_and_set_in_that_order(tmp_path):
    parse = build_parser().parse_args
    args = parse(
        [
            "frames",
            "--dataroot",
            "d",
            "--version",
            "v",
            "--out",
            "o",
            "--config",
            "tiny",
            "--particles",
            "500",
        ]
        + ["--set", "dogm.seed=3", "--set", "p_birth=0.05"]
    )
    cfg = dogm_config(args)
    assert (cfg.rows, cfg.resolution, cfg.n_particles, cfg.seed, cfg.p_birth) == (200, 0.2, 500, 3, 0.05)
    saved = tmp_path / "lss.json"
    saved.write_text(json.dumps({"encoder": "tiny", "image_h": 32, "image_w": 64}))
    args = parse(
        ["train-lss", "--frames", "f", "--out", "o", "--config", str(saved), "--steps", "5"]
        + ["--set", "lss.bev_channels=8"]
    )
    lss = lss_config(args)
    assert (lss.encoder, lss.image_w, lss.steps, lss.bev_channels) == ("tiny", 64, 5, 8)
    args = parse(
        [
            "train",
            "--store",
            "s",
            "--out",
            "o",
            "--config",
            "tiny",
            "--lr",
            "0.01",
            "--set",
            "model.network.hidden=12",
            "--set",
            "train.seed=4",
        ]
    )
    f = forecast_config(args)
    assert (f.network.hidden, f.network.lstm_layers, f.train.lr, f.train.seed) == (12, 1, 0.01, 4)
    with pytest.raises(ConfigError, match="'network.hiden'"):
        forecast_config(parse(["train", "--store", "s", "--out", "o", "--set", "network.hiden=3"]))

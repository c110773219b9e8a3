"""``dogmflow run`` on a dataroot given as if it were the user's own (a small synthetic world, in
nuScenes format), with a tiny config: from raw tables to metrics.json, then resumed."""

from __future__ import annotations

import json

import pytest

from dogmflow.pipeline.cli import main


@pytest.mark.slow
def test_run_goes_from_raw_tables_to_metrics_and_a_rerun_skips_what_is_complete(tmp_path, capsys):
    world, out = tmp_path / "my-nuscenes", tmp_path / "out"
    assert (
        main(["synth", "--out", str(world), "--scenes", "2", "--small", "--workers", "1", "--seed", "5"]) == 0
    )
    tiny = json.loads(open("configs/tiny.json").read())
    tiny["networks"] = {"dogmflow": {}}  # the predictor alone: the baselines are tested elsewhere
    config = tmp_path / "my-config.json"
    config.write_text(json.dumps(tiny))
    argv = ["run", "--dataroot", str(world), "--version", "v1.0-synthetic", "--out", str(out)]
    argv += ["--config", str(config), "--set", "evaluate.figures=false", "--set", "evaluate.max_batches=1"]
    argv += ["--no-progress"]
    capsys.readouterr()
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "2 scenes done, 0 already complete, 0 failed" in printed  # frames (and infer-lss)

    metrics = json.loads((out / "evaluation" / "metrics.json").read_text())
    assert metrics["n_samples"] > 0 and "Ours" in (out / "evaluation" / "tables.md").read_text()
    resolved = json.loads((out / "run_config.json").read_text())
    assert resolved["dogm"]["rows"] == 200 and resolved["evaluate"]["figures"] is False
    assert resolved["networks"]["dogmflow"]["network"]["hidden"] == 16  # every key, resolved
    assert json.loads((out / "frames" / "frames_config.json").read_text())["dogm_config"] == resolved["dogm"]
    assert json.loads((out / "lss" / "config.json").read_text())["steps"] == 4
    assert "lss" in str(json.loads((out / "store.zarr" / "zarr.json").read_text())["attributes"]["config"])
    report = json.loads((out / "run_report.json").read_text())
    assert list(report["stages"]) == ["frames", "lss_train", "lss_infer", "shards", "train", "evaluate"]
    assert report["failed"] == {}

    # The rerun skips every complete scene, finished training and the unchanged evaluation.
    mtime = (out / "evaluation" / "metrics.json").stat().st_mtime
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert printed.count("0 scenes done, 2 already complete, 0 failed") == 3  # frames, infer-lss, shards
    assert "unchanged checkpoints, store and settings" in printed
    assert (out / "evaluation" / "metrics.json").stat().st_mtime == mtime


def test_run_names_a_typo_in_the_config_before_doing_anything(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["run", "--dataroot", str(tmp_path), "--version", "v", "--out", str(out), "--config", "tiny"]
    assert main(argv + ["--set", "dogm.n_particle=5"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: unknown key 'dogm.n_particle' in config tiny (--set)") and not out.exists()

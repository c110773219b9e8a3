"""The demo and ``dogmflow run``, over one tiny run: the demo on two small synthetic scenes with
``configs/tiny.json`` (a module fixture, made once).

The demo is ``run`` on the synthetic world it writes first, so the fixture goes from raw nuScenes
tables to ``metrics.json`` through :func:`pipeline.run.run_pipeline`. ``dogmflow run`` is then given
that world as if it were the user's own dataroot, with the same settings: it must find every stage
complete and redo nothing.
"""

from __future__ import annotations

import contextlib
import io
import json
import os

import cv2
import pytest

from dogmflow.pipeline.cli import main

DEMO_ARGS = ["--scenes", "2", "--small", "--workers", "1"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> tuple:
    """``dogmflow demo --small`` into a fresh folder: ``(out, exit code, what it printed)``."""
    out = tmp_path_factory.mktemp("demo") / "demo"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(["demo", "--out", str(out), *DEMO_ARGS])
    return out, code, printed.getvalue()


@pytest.mark.slow
def test_demo_generates_loads_summarises_and_draws(demo, capsys):
    out, code, printed = demo
    assert code == 0, printed[-2000:]
    assert "nuscenes-devkit" in printed and "scene-0001" in printed and "scene-0002" in printed
    for name in ("scene-0001", "scene-0002"):
        picture = cv2.imread(str(out / "pictures" / f"overview_{name}.png"))
        assert picture is not None and picture.shape[0] == 800 and picture.shape[1] > 800
        assert picture.std() > 20  # not a blank canvas
    # ... and runs the whole pipeline: S from the LSS run, trained networks, tables and figures.
    import zarr

    assert (
        "lss" in str(zarr.open_group(str(out / "store.zarr"), mode="r").attrs["config"]["s_source"]).lower()
    )
    tables = (out / "evaluation" / "tables.md").read_text()
    for row in ("Ours", "PredNet (4 ch)", "PredRNN (4 ch)", "PredRNN (6 ch)", "Persistence"):
        assert row in tables, row
    for name in ("fig5_panel.png", "fig6_unknown.png", "fig7_dynamic_recall.png", "vehicle_recall.png"):
        assert cv2.imread(str(out / "evaluation" / "figures" / name)) is not None, name
    assert "demo done in" in printed and (out / "demo_timing.json").is_file()
    # A second run reuses the world instead of regenerating it.
    mtime = os.path.getmtime(out / "world" / "v1.0-synthetic" / "scene.json")
    capsys.readouterr()
    assert main(["demo", "--out", str(out), *DEMO_ARGS]) == 0
    assert "reusing" in capsys.readouterr().out
    assert os.path.getmtime(out / "world" / "v1.0-synthetic" / "scene.json") == mtime


@pytest.mark.slow
def test_run_went_from_raw_tables_to_metrics_and_run_on_the_world_as_a_users_redoes_nothing(
    demo, tmp_path, capsys
):
    out, code, printed = demo
    assert code == 0
    assert "2 scenes done, 0 already complete, 0 failed" in printed  # frames (and infer-lss), from raw

    metrics = json.loads((out / "evaluation" / "metrics.json").read_text())
    assert metrics["n_samples"] > 0 and "Ours" in (out / "evaluation" / "tables.md").read_text()
    resolved = json.loads((out / "run_config.json").read_text())
    assert resolved["dogm"]["rows"] == 200 and resolved["frames"]["workers"] == 1
    assert resolved["networks"]["dogmflow"]["network"]["hidden"] == 16  # every key, resolved
    assert json.loads((out / "frames" / "frames_config.json").read_text())["dogm_config"] == resolved["dogm"]
    assert json.loads((out / "lss" / "config.json").read_text())["steps"] == 4
    assert "lss" in str(json.loads((out / "store.zarr" / "zarr.json").read_text())["attributes"]["config"])
    report = json.loads((out / "run_report.json").read_text())
    assert list(report["stages"]) == ["frames", "lss_train", "lss_infer", "shards", "train", "evaluate"]
    assert report["failed"] == {}

    # `dogmflow run` on the same world and settings, given as the user's dataroot and the user's
    # own config file with --set: every complete scene, finished training and the unchanged
    # evaluation are skipped.
    mtime = (out / "evaluation" / "metrics.json").stat().st_mtime
    config = tmp_path / "my-config.json"
    config.write_text(open("configs/tiny.json").read())
    argv = ["run", "--dataroot", str(out / "world"), "--version", "v1.0-synthetic", "--out", str(out)]
    argv += ["--config", str(config), "--set", "frames.workers=1", "--set", "shards.workers=1"]
    capsys.readouterr()
    assert main(argv + ["--no-progress"]) == 0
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

"""The dogmflow command line: help, synth, inspect, dogm and the model commands, run in-process (the
demo and ``run``: tests/integration/test_run_command.py)."""

import os
import subprocess
import sys

import cv2
import pytest

from dogmflow.pipeline.cli import main


def test_help_lists_the_subcommands():
    out = subprocess.run(
        [sys.executable, "-m", "dogmflow.pipeline.cli", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for command in ("synth", "inspect", "dogm", "demo"):
        assert command in out


def test_inspect_reports_a_missing_dataroot_cleanly(tmp_path, capsys):
    assert main(["inspect", "--dataroot", str(tmp_path / "nope"), "--version", "v1.0-mini"]) == 2
    assert "dataroot does not exist" in capsys.readouterr().err


def test_inspect_reads_the_real_nuscenes_keyframe(realdata_dir, tmp_path, capsys):
    root = realdata_dir / "nuscenes-scene0061-kf0"
    assert (
        main(["inspect", "--dataroot", str(root), "--version", "v1.0-derived", "--out", str(tmp_path)]) == 0
    )
    printed = capsys.readouterr().out
    assert "scene-0061" in printed and "34688" in printed
    assert cv2.imread(str(tmp_path / "overview_scene-0061.png")) is not None


@pytest.mark.slow
def test_dogm_command_writes_frames_pictures_gif_and_config(small_world, tmp_path, capsys):
    import json

    import numpy as np

    world = small_world
    out = tmp_path / "dogm"
    assert (
        main(
            [
                "dogm",
                "--dataroot",
                str(world),
                "--version",
                "v1.0-synthetic",
                "--scene",
                "scene-0001",
                "--out",
                str(out),
                "--extent",
                "40",
                "--resolution",
                "0.2",
                "--particles",
                "60000",
                "--births",
                "6000",
            ]
        )
        == 0
    )
    assert "GIF" in capsys.readouterr().out
    frames = sorted((out / "frames").glob("*.npz"))
    pngs = sorted((out / "png").glob("*.png"))
    assert len(frames) == len(pngs) == 61  # 6 s at 10 Hz
    dogm = np.load(frames[-1])
    assert dogm["P"].shape == (4, 200, 200)
    np.testing.assert_allclose(dogm["P"].astype(np.float32).sum(axis=0), 1.0, atol=2e-3)  # float16 storage
    picture = cv2.imread(str(pngs[-1]))
    assert picture.shape == (200, 200, 3) and picture[..., 2].mean() > 10  # red = unknown is there
    assert (out / "scene-0001.gif").stat().st_size > 10_000
    saved = json.load(open(out / "dogm_config.json"))
    assert (
        saved["config"]["rows"] == 200 and saved["config"]["n_particles"] == 60000 and saved["frames"] == 61
    )


@pytest.mark.slow
def test_inspect_skips_a_broken_scene_and_reports_the_others(small_world, tmp_path, capsys):
    import shutil

    world = tmp_path / "world"
    shutil.copytree(small_world, world)
    # scene-0002 loses one LiDAR sweep (a missing camera image fails only the camera stages: it
    # is not a reason to skip the scene here, see tests/integration/test_lidar_only.py)
    sweep = sorted((world / "samples" / "LIDAR_TOP").glob("*scene-0002*"))[0]
    sweep.unlink()
    (world / "v1.0-synthetic" / "splits.json").write_text('{"all": ["scene-0001", "scene-0002"]}')
    capsys.readouterr()
    assert main(["inspect", "--dataroot", str(world), "--version", "v1.0-synthetic"]) == 1
    printed = capsys.readouterr().out
    assert "SKIPPED scene-0002" in printed and sweep.name in printed
    assert "scene-0001" in printed.split("SKIPPED")[0]  # the other scene was summarised


# --- validated arguments and one-line errors ---------------------------------------------------


@pytest.mark.parametrize(
    "argv, option",
    [
        (
            ["dogm", "--dataroot", "d", "--version", "v", "--scene", "s", "--out", "o", "--resolution", "0"],
            "--resolution",
        ),
        (["frames", "--dataroot", "d", "--version", "v", "--out", "o", "--particles", "-5"], "--particles"),
        (["frames", "--dataroot", "d", "--version", "v", "--out", "o", "--particles", "0"], "--particles"),
        (["frames", "--dataroot", "d", "--version", "v", "--out", "o", "--extent", "nan"], "--extent"),
        (["train", "--store", "s", "--out", "o", "--batch-size", "0"], "--batch-size"),
        (["train", "--store", "s", "--out", "o", "--batch-size", "-2"], "--batch-size"),
        (["train", "--store", "s", "--out", "o", "--max-steps", "-1"], "--max-steps"),
        (["train", "--store", "s", "--out", "o", "--lr", "0"], "--lr"),
        (["train-lss", "--frames", "f", "--out", "o", "--image-size", "0x352"], "--image-size"),
        (["shards", "--frames", "f", "--out", "o", "--workers", "0"], "--workers"),
        (["evaluate", "r", "--store", "s", "--out", "o", "--batch-size", "0"], "--batch-size"),
        (["predict", "r", "--store", "s", "--out", "o", "--index", "-1"], "--index"),
        (["run", "--dataroot", "d", "--version", "v", "--out", "o", "--workers", "0"], "--workers"),
    ],
)
def test_a_non_positive_size_count_or_rate_is_refused_when_parsed(argv, option, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert f"argument {option}" in capsys.readouterr().err


TINY_PREDNET = ["--arch", "prednet", "--set", "baseline.layer_channels=[4,8,8]"]


def _train(store, run, *extra):
    argv = ["train", "--store", store, "--out", run, "--epochs", "1", "--max-steps", "1"]
    return main(argv + ["--batch-size", "2", "--workers", "0", "--no-progress"] + list(extra))


@pytest.fixture(scope="module")
def prednet_run(forecast_store, tmp_path_factory) -> str:
    run = str(tmp_path_factory.mktemp("runs") / "prednet")
    assert _train(forecast_store, run, *TINY_PREDNET) == 0
    return run


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def _snapshot(folder: str) -> dict:
    out = {}
    for root, _, files in os.walk(folder):
        for name in files:
            path = os.path.join(root, name)
            with open(path, "rb") as f:
                out[os.path.relpath(path, folder)] = f.read()
    return out


@pytest.mark.slow  # trains a tiny PredNet once (module fixture)
def test_resume_with_another_architecture_is_one_line_and_leaves_the_run_alone(
    prednet_run, forecast_store, capsys
):
    before = _snapshot(prednet_run)
    capsys.readouterr()
    assert _train(forecast_store, prednet_run, "--resume", "--config", "tiny") == 2
    assert (
        _one_error_line(capsys) == f"error: {prednet_run} was trained with --arch prednet; this is dogmflow"
    )
    assert _snapshot(prednet_run) == before  # config.json, checkpoints, TensorBoard: untouched
    # Same architecture, other sizes: the weights do not fit, again before anything is written.
    assert _train(forecast_store, prednet_run, "--resume", "--arch", "prednet") == 2
    assert "the weights do not fit the network" in _one_error_line(capsys)
    assert _snapshot(prednet_run) == before


@pytest.mark.slow  # trains a tiny PredNet once (module fixture)
def test_predict_and_evaluate_name_a_broken_checkpoint_in_one_line(
    prednet_run, forecast_store, tmp_path, capsys
):
    import json
    import shutil

    run = str(tmp_path / "copy")
    shutil.copytree(prednet_run, run)
    ckpt = os.path.join(run, "checkpoints", open(os.path.join(run, "checkpoints", "latest")).read().strip())
    config = os.path.join(ckpt, "config.json")
    doc = json.load(open(config))
    json.dump({**doc, "arch": "dogmflow"}, open(config, "w"))  # weights of a PredNet, config of ours
    for argv in (
        ["predict", run, "--store", forecast_store, "--out", str(tmp_path / "p"), "--index", "0"],
        ["evaluate", run, "--store", forecast_store, "--out", str(tmp_path / "e"), "--no-progress"],
    ):
        assert main(argv) == 2
        line = _one_error_line(capsys)
        assert line.startswith(f"error: {ckpt}: the weights do not fit the network"), line
    json.dump(doc, open(config, "w"))
    weights = os.path.join(ckpt, "model.safetensors")
    with open(weights, "r+b") as f:
        f.truncate(os.path.getsize(weights) // 2)
    for argv in (
        ["predict", run, "--store", forecast_store, "--out", str(tmp_path / "p"), "--index", "0"],
        ["evaluate", run, "--store", forecast_store, "--out", str(tmp_path / "e"), "--no-progress"],
        ["train", "--store", forecast_store, "--out", run, "--resume"] + TINY_PREDNET,
    ):
        assert main(argv) == 2
        assert _one_error_line(capsys).startswith(f"error: {weights}: cannot read the weights")
    assert not os.path.exists(tmp_path / "p") and not os.path.exists(tmp_path / "e")  # nothing written


@pytest.mark.slow  # trains a tiny PredNet once (module fixture)
def test_a_bad_index_and_an_empty_store_are_one_line_errors(prednet_run, forecast_store, tmp_path, capsys):
    out = str(tmp_path / "p")
    assert main(["predict", prednet_run, "--store", forecast_store, "--out", out, "--index", "99"]) == 2
    assert _one_error_line(capsys) == (
        f"error: {forecast_store}: split 'val': --index 99 outside the split's 2 samples"
    )
    empty = tmp_path / "empty"
    empty.mkdir()
    for argv in (
        ["train", "--store", str(empty), "--out", str(tmp_path / "r")],
        ["evaluate", prednet_run, "--store", str(empty), "--out", str(tmp_path / "e")],
        ["predict", prednet_run, "--store", str(empty), "--out", out, "--index", "0"],
        ["verify", str(empty)],
    ):
        assert main(argv) == 2
        assert (
            _one_error_line(capsys)
            == f"error: {empty}: not a sample store (no zarr.json; build one with dogmflow shards)"
        )
    assert not os.path.exists(tmp_path / "r")

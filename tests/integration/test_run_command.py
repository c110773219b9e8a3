"""The demo and ``dogmflow run``, over one tiny run: the demo on two small synthetic scenes with
``configs/tiny.json`` (a module fixture, made once).

The demo is ``run`` on the synthetic world it writes first, so the fixture goes from raw nuScenes
tables to ``metrics.json`` through :func:`pipeline.orchestrate.run_pipeline`. ``dogmflow run`` is then given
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
    assert "[view] a Rerun recording" in printed and len(list((out / "view").glob("*.rrd"))) == 1
    (saved,) = (out / "view").glob("*.json")  # its sources and settings beside it
    saved = json.loads(saved.read_text())
    assert (
        saved["max_frames"] == 100
        and saved["report"]["n_frames"] > 0
        and saved["store"].endswith("store.zarr")
    )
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


@pytest.mark.slow
def test_view_records_what_every_stage_wrote_for_a_scene(demo, read_recording):
    """``dogmflow view`` over the run's frames store, S, sample store and trained network: the
    recording read back with Rerun's reader holds the stages' own arrays at their times."""
    import numpy as np

    from dogmflow.datasets import frames_store as fs
    from dogmflow.datasets.open import open_adapter
    from dogmflow.datasets.pictures import dogm_rgb
    from dogmflow.datasets.shards import ShardDataset
    from dogmflow.pipeline.view import layout

    out, code, _ = demo
    assert code == 0
    scene, n_frames = "scene-0002", 17  # keyframes 0..3 at 10 Hz: the samples at t = keyframes 2 and 3
    rrd = out / "view-test" / f"{scene}.rrd"
    argv = ["view", "--frames", str(out / "frames"), "--scene", scene, "--store", str(out / "store.zarr")]
    argv += ["--checkpoint", str(out / "runs" / "dogmflow"), "--max-frames", str(n_frames), "--out", str(rrd)]
    assert main(argv) == 0
    rec = read_recording(str(rrd))
    for path in (
        layout.LIDAR,
        layout.BOXES,
        layout.DOGM_GROUND,
        layout.BEV_DOGM,
        layout.BEV_FLOW,
        layout.LSS_S,
    ):
        assert path in rec.entities, path
    for tau in range(1, 6):
        for what in ("truth", "truth/flow", "predicted", "predicted/flow"):
            assert layout.forecast_path(tau, what) in rec.entities

    frames = (
        open_adapter("nuscenes", str(out / "world"), "v1.0-synthetic").load_scene(scene).at_rate(10.0).frames
    )
    frame_index, points = rec.column(layout.LIDAR, "Position3D")
    assert frame_index == list(range(n_frames))
    assert [len(p) for p in points[:6:5]] == [frames[i].load_lidar().points.shape[1] for i in (0, 5)]
    times, _ = rec.column(layout.LIDAR, "Position3D", index=layout.SENSOR_TIME)
    assert times == [f.timestamp_us for f in frames[:n_frames]]

    doc = fs.load_frames_scene(str(out / "frames"), scene)
    keyframe_rows = [i for i, f in enumerate(frames[:n_frames]) if f.is_keyframe]
    logged_at, labels = rec.column(layout.BOXES, "Text")  # boxes at keyframes only
    assert logged_at == keyframe_rows == [0, 5, 10, 15]
    assert [len(b) for b in labels] == [len(kf["boxes"]) for kf in doc["keyframes"][:4]]
    # The DOGM picture of keyframe 3 is the frames store's P, pixel for pixel (a lossless PNG).
    import cv2

    logged_at, blobs = rec.column(layout.BEV_DOGM, "Blob")  # the frames store's DOGM: keyframes only
    assert logged_at == keyframe_rows
    png = cv2.imdecode(np.asarray(blobs[3][0], np.uint8), cv2.IMREAD_COLOR)
    P = fs.load_keyframe_grids(str(out / "frames"), scene, 3, ("P",))["P"].astype(np.float32)
    np.testing.assert_array_equal(cv2.cvtColor(png, cv2.COLOR_BGR2RGB), dogm_rgb(P))

    # A forecast per sample within the frames, at t on the sensor timeline and at t + tau * 0.5 s
    # on its own; its truth is the store's future vehicle grid.
    data = ShardDataset(str(out / "store.zarr"), "val")
    samples = {int(data[k]["meta"][0]): data[k] for k, e in enumerate(data._index) if e.scene == scene}
    within = sorted(k for k in samples if k <= 3)
    assert within == [2, 3]
    at, truth = rec.column(layout.forecast_path(2, "truth"), "ImageBuffer", index=layout.SENSOR_TIME)
    assert at == [doc["keyframes"][k]["timestamp_us"] for k in within]
    H, W = data.grid.shape
    grid = np.asarray(truth[0][0], np.uint8).reshape(H, W)
    np.testing.assert_array_equal(grid, np.round(samples[2]["fut_veh"][1].numpy() * 255).astype(np.uint8))
    when, predicted = rec.column(
        layout.forecast_path(5, "predicted"), "ImageBuffer", index=layout.FORECAST_TIME
    )
    assert when == [doc["keyframes"][k]["timestamp_us"] + 2_500_000 for k in within]
    assert all(p is not None for p in predicted)

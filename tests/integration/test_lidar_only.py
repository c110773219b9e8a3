"""Only what needs a file fails for it: a LiDAR-only dataroot and a missing camera JPEG.

The DOGM stages (``frames``, ``shards``) read LiDAR sweeps and tables only, so they run on a
dataroot without cameras, and on a scene with a camera image missing; the camera stages
(``train-lss``, ``infer-lss``) refuse them with a message that names the missing cameras or file.
"""

from __future__ import annotations

import json
import os

import pytest
from nuscenes.nuscenes import NuScenes

from dogmflow.datasets.devkit_tables import SURROUND_CAMERAS
from dogmflow.datasets.synthetic import SynthConfig, generate_world
from dogmflow.pipeline.cli import main

#: The demo's light filter (dogmflow demo --small): a 40 m grid at 0.2 m, 60k particles.
LIGHT = ["--extent", "40", "--resolution", "0.2", "--particles", "60000", "--births", "6000"]
#: 4.5 s scenes: 10 keyframes, enough for the 3.5 s windows of a sample.
SCENE_S = 4.5


def _frames_and_shards(world: str, version: str, out) -> tuple[str, str]:
    frames, store = str(out / "frames"), str(out / "store.zarr")
    assert (
        main(["frames", "--dataroot", world, "--version", version, "--out", frames, "--workers", "1"] + LIGHT)
        == 0
    )
    assert main(["shards", "--frames", frames, "--out", store, "--workers", "1"]) == 0
    return frames, store


@pytest.mark.slow
def test_lidar_only_world_runs_the_dogm_stages_and_the_lss_stages_refuse_it(tmp_path, capsys, read_recording):
    cfg = SynthConfig.small(cameras=False, scene_duration_s=SCENE_S)
    world = str(tmp_path / "world")
    generate_world(world, n_scenes=2, seed=5, cfg=cfg, workers=1)
    with open(os.path.join(world, cfg.version, "sensor.json")) as f:
        assert [s["modality"] for s in json.load(f)] == ["lidar"]
    nusc = NuScenes(version=cfg.version, dataroot=world, verbose=False)  # the official devkit loads it
    assert {sd["channel"] for sd in nusc.sample_data} == {"LIDAR_TOP"}
    assert not os.path.isdir(os.path.join(world, "samples", "CAM_FRONT"))

    dogm_out = tmp_path / "dogm"
    args = ["--dataroot", world, "--version", cfg.version, "--scene", "scene-0001", "--out", str(dogm_out)]
    assert main(["dogm", *args, "--keyframes-only", *LIGHT]) == 0
    assert any(dogm_out.rglob("*.npz"))
    frames, store = _frames_and_shards(world, cfg.version, tmp_path)
    for scene in ("scene-0001", "scene-0002"):
        assert os.path.isfile(os.path.join(frames, scene, "COMPLETE"))
    import zarr

    root = zarr.open_group(store, mode="r")
    assert sum(int(root[s][n].attrs["n_samples"]) for s in ("train", "val") for n in root[s].group_keys()) > 0

    # The Rerun recording of a LiDAR-only scene: points, boxes and grids, no camera entity.
    rrd = tmp_path / "view.rrd"
    assert (
        main(["view", "--frames", frames, "--scene", "scene-0001", "--store", store, "--out", str(rrd)]) == 0
    )
    rec = read_recording(str(rrd))
    assert {"world/ego/lidar", "world/boxes", "bev/dogm", "forecast/tau_1/truth"} <= rec.entities
    assert not any(path.startswith("world/cameras") for path in rec.entities)
    capsys.readouterr()
    code = main(["train-lss", "--frames", frames, "--out", str(tmp_path / "lss"), "--steps", "1"])
    err = capsys.readouterr().err
    assert code != 0
    assert "this dataset has no camera" in err and "LiDAR only" in err, err
    assert all(c in err for c in SURROUND_CAMERAS)
    assert not os.path.isdir(tmp_path / "lss" / "checkpoints")
    # infer-lss reads its keyframes through the same door (frame_records with the model's cameras)
    from dogmflow.datasets.errors import DatasetError
    from dogmflow.pipeline.stages.lss import frame_records

    with pytest.raises(DatasetError, match="no camera CAM_BACK"):
        frame_records(frames, cameras=("CAM_BACK",))
    assert set(frame_records(frames)[0]) == {"scene-0001", "scene-0002"}  # without cameras: readable


@pytest.mark.slow
def test_a_missing_camera_jpeg_fails_only_the_camera_stages(tmp_path, capsys):
    cfg = SynthConfig.small(scene_duration_s=SCENE_S)
    world = str(tmp_path / "world")
    generate_world(world, n_scenes=1, seed=6, cfg=cfg, workers=1)
    folder = os.path.join(world, "samples", "CAM_BACK_LEFT")
    victim = os.path.join(folder, sorted(os.listdir(folder))[3])
    os.remove(victim)

    frames, store = _frames_and_shards(world, cfg.version, tmp_path)  # the scene is not dropped
    assert os.path.isfile(os.path.join(frames, "scene-0001", "COMPLETE"))

    capsys.readouterr()
    code = main(["train-lss", "--frames", frames, "--out", str(tmp_path / "lss"), "--steps", "1"])
    err = capsys.readouterr().err
    assert code != 0 and os.path.basename(victim) in err and "CAM_BACK_LEFT" in err, err

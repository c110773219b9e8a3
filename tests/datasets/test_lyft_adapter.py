"""LyftAdapter on the real one-sample Lyft Level 5 tables (tests/data/realdata/lyft-tables-1sample).

The slice is a cut-out: the scene claims 126 samples, 1 is present, and every prev/next, the
scene's first_sample_token and the instances' annotation links point at missing records. No
sensor file of the sample exists. Also the split helper, which Lyft relies on.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from dogmflow.datasets.adapter import hash_split, require_cameras
from dogmflow.datasets.categories import AgentClass
from dogmflow.datasets.devkit_tables import SURROUND_CAMERAS
from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.lyft_adapter import LYFT_CAMERAS, LyftAdapter
from dogmflow.datasets.records import Scene

VERSION = "v1.01-train"
SCENE = "host-a101-lidar0-1240710366399037786-1240710391298976894"


@pytest.fixture(scope="module")
def root(realdata_dir: Path) -> Path:
    return realdata_dir / "lyft-tables-1sample" / VERSION


@pytest.fixture(scope="module")
def adapter(root: Path) -> LyftAdapter:
    return LyftAdapter(root, VERSION)


@pytest.fixture(scope="module")
def scene(adapter: LyftAdapter) -> Scene:
    return adapter.load_scene(SCENE)


@pytest.fixture(scope="module")
def tables(root: Path) -> dict[str, dict[str, dict]]:
    out = {}
    for name in ("sample_data", "sensor", "calibrated_sensor", "ego_pose", "sample"):
        with open(root / VERSION / f"{name}.json") as f:
            out[name] = {r["token"]: r for r in json.load(f)}
    return out


def _channel_of(sd: dict, tables: dict[str, dict[str, dict]]) -> str:
    calib = tables["calibrated_sensor"][sd["calibrated_sensor_token"]]
    return tables["sensor"][calib["sensor_token"]]["channel"]


def test_cut_out_scene_loads_one_frame(adapter: LyftAdapter, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        scene = adapter.load_scene(SCENE)
    assert scene.dataset == "lyft" and scene.name == SCENE and scene.location == "Palo Alto"
    assert len(scene.frames) == 1 and scene.frames[0].is_keyframe
    # both cut-out hops are reported, the scene is not dropped
    assert "first sample" in caplog.text and "stopping after 1 sweeps" in caplog.text


def test_timestamps_are_integer_microseconds(scene: Scene, tables: dict[str, dict[str, dict]]) -> None:
    frame = scene.frames[0]
    raw = tables["sample_data"][frame.token]["timestamp"]
    assert isinstance(raw, float)  # Lyft stores floats ...
    assert isinstance(frame.timestamp_us, int) and frame.timestamp_us == 1556675185903083  # ... we round
    for cam in frame.cameras.values():
        assert isinstance(cam.timestamp_us, int)
        assert cam.timestamp_us == round(
            tables["sample_data"][_token_of(cam.image_path, tables)]["timestamp"]
        )


def _token_of(image_path: str, tables: dict[str, dict[str, dict]]) -> str:
    return next(t for t, sd in tables["sample_data"].items() if image_path.endswith(sd["filename"]))


def test_only_lidar_top_makes_frames(scene: Scene, root: Path, tables: dict[str, dict[str, dict]]) -> None:
    lidars = {
        _channel_of(sd, tables): sd for sd in tables["sample_data"].values() if sd["fileformat"] == "bin"
    }
    assert set(lidars) == {"LIDAR_TOP", "LIDAR_FRONT_LEFT", "LIDAR_FRONT_RIGHT"}
    frame = scene.frames[0]
    top = lidars["LIDAR_TOP"]
    assert frame.token == top["token"]
    assert frame.lidar_path == str(root / top["filename"])
    calib = tables["calibrated_sensor"][top["calibrated_sensor_token"]]
    np.testing.assert_allclose(frame.ego_from_lidar[:3, 3], calib["translation"])
    pose = tables["ego_pose"][top["ego_pose_token"]]
    np.testing.assert_allclose(frame.global_from_ego[:3, 3], pose["translation"])


def test_cameras_default_six_zoomed_on_request(
    root: Path, scene: Scene, tables: dict[str, dict[str, dict]]
) -> None:
    cams = scene.frames[0].cameras
    assert tuple(cams) == SURROUND_CAMERAS and "CAM_FRONT_ZOOMED" not in cams
    assert all(c.width == 1920 and c.height == 1080 for c in cams.values())
    front = cams["CAM_FRONT"]
    sd = tables["sample_data"][_token_of(front.image_path, tables)]
    # the camera's own ego pose (Lyft gives each camera one), not the LiDAR's
    np.testing.assert_allclose(
        front.global_from_ego[:3, 3], tables["ego_pose"][sd["ego_pose_token"]]["translation"]
    )
    assert not np.allclose(front.global_from_ego, scene.frames[0].global_from_ego)
    seven = LyftAdapter(root, VERSION, cameras=LYFT_CAMERAS).load_scene(SCENE).frames[0].cameras
    assert len(seven) == 7 and "CAM_FRONT_ZOOMED" in seven
    zoomed = seven["CAM_FRONT_ZOOMED"]
    assert zoomed.intrinsics[0, 0] > 3 * front.intrinsics[0, 0]  # the narrow, long-focal camera


def test_boxes_are_vehicles_without_velocity(scene: Scene) -> None:
    boxes = scene.frames[0].boxes
    assert len(boxes) == 4
    assert all(b.category == "car" and b.agent_class is AgentClass.VEHICLE for b in boxes)
    assert all(
        np.isnan(b.velocity).all() and b.velocity.shape == (2,) for b in boxes
    )  # box_velocity KeyError
    assert all(b.num_lidar_pts == -1 for b in boxes)
    assert all(len(b.token) == 64 for b in boxes)
    assert all(b.attributes for b in boxes)
    assert not any(b.is_dynamic() for b in boxes)  # unknown velocity is static


def test_no_sensor_files(adapter: LyftAdapter, scene: Scene) -> None:
    frame = scene.frames[0]
    with pytest.raises(DatasetError, match="LiDAR file is missing") as err:
        frame.load_lidar()
    assert SCENE in str(err.value)
    with pytest.raises(DatasetError, match="1 of 1 LiDAR files are missing") as err:
        adapter.load_scene(SCENE, check_files=True)  # images are the camera stages' check
    assert frame.lidar_path in str(err.value)
    with pytest.raises(DatasetError, match="camera image of CAM_FRONT at keyframe .* is missing") as err:
        require_cameras(scene, ["CAM_FRONT"], check_files=True)
    assert frame.cameras["CAM_FRONT"].image_path in str(err.value)


def test_split_is_deterministic_and_covers_each_scene_once(root: Path, adapter: LyftAdapter) -> None:
    assert adapter.splits() == ["train", "val"]
    train, val = adapter.scene_names("train"), adapter.scene_names("val")
    assert sorted(train + val) == [SCENE]
    again = LyftAdapter(root, VERSION)
    assert (again.scene_names("train"), again.scene_names("val")) == (train, val)
    assert (train, val) == (hash_split([SCENE])["train"], hash_split([SCENE])["val"])


# -- hash_split --------------------------------------------------------------------------------
def test_hash_split_properties() -> None:
    names = [f"scene-{i:04d}" for i in range(1000)]
    split = hash_split(names)
    assert sorted(split["train"] + split["val"]) == names  # each exactly once
    assert 0.16 < len(split["val"]) / len(names) < 0.24
    assert hash_split(list(reversed(names))) == split  # order does not matter
    more = hash_split(names + [f"extra-{i}" for i in range(50)])
    assert set(split["val"]) <= set(more["val"]) and set(split["train"]) <= set(more["train"])  # stable
    assert hash_split(names, seed="other") != split
    assert (
        hash_split(names, val_fraction=0.0)["val"] == []
        and hash_split(names, val_fraction=1.0)["train"] == []
    )
    with pytest.raises(ValueError):
        hash_split(names, val_fraction=1.5)

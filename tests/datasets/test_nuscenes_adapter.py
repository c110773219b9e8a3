"""NuScenesAdapter on the real scene-0061 keyframe (tests/data/realdata/nuscenes-scene0061-kf0).

The numbers asserted here (69 boxes holding exactly their 1009 LiDAR points, 3,067 points in
CAM_FRONT) are the ones the slice's README measured with nuscenes-devkit; our records and
transforms must reproduce them.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from nuscenes.utils.data_classes import Box as DevkitBox
from nuscenes.utils.geometry_utils import points_in_box
from pyquaternion import Quaternion

from dogmflow.datasets import geometry
from dogmflow.datasets.adapter import SceneFailure, iter_scenes, require_cameras
from dogmflow.datasets.categories import AgentClass
from dogmflow.datasets.devkit_tables import SURROUND_CAMERAS
from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.datasets.projection import project_points_to_camera
from dogmflow.datasets.records import Box, Camera, Frame, Scene

VERSION = "v1.0-derived"
SCENE = "scene-0061"
LIDAR_FILE = "samples/LIDAR_TOP/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
CAM_FRONT_FILE = "samples/CAM_FRONT/n015-2018-07-24-11-22-45+0800__CAM_FRONT__1532402927612460.jpg"
N_POINTS = 34_688
N_CAM_FRONT = 3_067


@pytest.fixture(scope="module")
def root(realdata_dir: Path) -> Path:
    return realdata_dir / "nuscenes-scene0061-kf0"


@pytest.fixture(scope="module")
def adapter(root: Path) -> NuScenesAdapter:
    return NuScenesAdapter(root, VERSION)


@pytest.fixture(scope="module")
def scene(adapter: NuScenesAdapter) -> Scene:
    return adapter.load_scene(SCENE, check_files=True)


@pytest.fixture(scope="module")
def frame(scene: Scene) -> Frame:
    return scene.frames[0]


@pytest.fixture(scope="module")
def points_ego(frame: Frame) -> np.ndarray:
    return frame.load_lidar().points


@pytest.fixture(scope="module")
def provenance(root: Path) -> dict[str, dict]:
    with open(root / "provenance.json") as f:
        return {a["token"]: a for a in json.load(f)["annotations"]}


@pytest.fixture()
def root_copy(root: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "nuscenes"
    shutil.copytree(root, dst)
    return dst


def _table(root: Path, name: str) -> list[dict]:
    with open(root / VERSION / f"{name}.json") as f:
        return json.load(f)


def _write_table(root: Path, name: str, records: list[dict]) -> None:
    with open(root / VERSION / f"{name}.json", "w") as f:
        json.dump(records, f)


def _box_corners_global(box: Box) -> np.ndarray:
    """<3, 8> corners: the 4 of the front face (x = +l/2), then the 4 of the back face."""
    w, l, h = box.size_wlh
    local = np.array(
        [[sx * l / 2, sy * w / 2, sz * h / 2] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)]
    ).T
    return geometry.transform_points(box.global_from_box(), local)


# -- the scene -------------------------------------------------------------------------------------
def test_scene_loads_one_keyframe(scene: Scene, frame: Frame) -> None:
    assert scene.name == SCENE and scene.dataset == "nuscenes"
    assert scene.location == "singapore-onenorth"
    assert len(scene.frames) == 1 and frame.is_keyframe
    assert frame.timestamp_us == 1532402927647951 and isinstance(frame.timestamp_us, int)
    assert frame.sample_token == "ca9a282c9e77460f8360f564131a8af5"
    assert frame.scene == SCENE
    assert frame.lidar_path.endswith(LIDAR_FILE)
    assert tuple(frame.cameras) == SURROUND_CAMERAS
    assert len(frame.boxes) == 69
    assert all(isinstance(c, Camera) and c.width == 1600 and c.height == 900 for c in frame.cameras.values())


def test_poses_come_from_the_right_records(root: Path, frame: Frame) -> None:
    sd = {r["token"]: r for r in _table(root, "sample_data")}
    poses = {r["token"]: r for r in _table(root, "ego_pose")}
    calib = {r["token"]: r for r in _table(root, "calibrated_sensor")}
    lidar_sd = sd[frame.token]
    pose = poses[lidar_sd["ego_pose_token"]]
    np.testing.assert_allclose(frame.global_from_ego[:3, 3], pose["translation"])
    np.testing.assert_allclose(
        frame.ego_from_lidar[:3, 3], calib[lidar_sd["calibrated_sensor_token"]]["translation"]
    )
    cam = frame.cameras["CAM_FRONT"]
    cam_sd = next(r for r in sd.values() if r["filename"] == CAM_FRONT_FILE)
    cam_pose = poses[cam_sd["ego_pose_token"]]
    assert cam.timestamp_us == cam_sd["timestamp"]
    np.testing.assert_allclose(cam.global_from_ego[:3, 3], cam_pose["translation"])
    np.testing.assert_allclose(cam.intrinsics, calib[cam_sd["calibrated_sensor_token"]]["camera_intrinsic"])
    # the camera has its own ego pose, decimetres from the LiDAR's at ~9 m/s: not the LiDAR's
    gap = np.linalg.norm(cam.global_from_ego[:3, 3] - frame.global_from_ego[:3, 3])
    assert 0.1 < gap < 1.0


def test_boxes_are_global_with_classes_and_attributes(frame: Frame) -> None:
    box = frame.boxes[0]
    assert box.token == "e1eac9565f875992911a3090a4e79564"
    assert box.category == "human.pedestrian.adult" and box.agent_class is AgentClass.PEDESTRIAN
    assert box.attributes == ("pedestrian.standing",)
    np.testing.assert_allclose(box.center, [373.2559893478688, 1130.419001882279, 0.7999999779936386])
    np.testing.assert_allclose(box.size_wlh, [0.621, 0.669, 1.642])
    classes = [b.agent_class for b in frame.boxes]
    assert classes.count(AgentClass.VEHICLE) > 0 and classes.count(AgentClass.PEDESTRIAN) > 0
    trucks = [b for b in frame.boxes if b.category == "vehicle.truck"]
    assert trucks and all(b.agent_class is AgentClass.VEHICLE for b in trucks)


def test_lidar_is_in_the_ego_frame(frame: Frame, points_ego: np.ndarray, root: Path) -> None:
    sweep = frame.load_lidar()
    assert sweep.points.shape == (3, N_POINTS) and sweep.points.dtype == np.float32
    assert sweep.n_dropped == 0
    raw = np.fromfile(root / LIDAR_FILE, dtype=np.float32).reshape(-1, 5).T
    back = geometry.transform_points(geometry.invert(frame.ego_from_lidar), sweep.points.astype(np.float64))
    np.testing.assert_allclose(back, raw[:3], atol=1e-4)
    np.testing.assert_array_equal(sweep.intensity, raw[3])
    # ego frame, not the LiDAR frame: the mounting moved the points (LiDAR sits ~1.8 m up)
    assert np.abs(points_ego - raw[:3]).max() > 1.0
    np.testing.assert_allclose(sweep.origin, frame.ego_from_lidar[:3, 3])


def test_velocities_come_from_the_sidecar(frame: Frame, root: Path) -> None:
    with open(root / "boxes_velocity.json") as f:
        sidecar = json.load(f)
    finite = [b for b in frame.boxes if np.isfinite(b.velocity).all()]
    assert len(finite) == 67  # two pedestrians are null in the sidecar
    nulls = [t for t, v in sidecar.items() if v is None]
    assert len(nulls) == 2
    by_token = {b.token: b for b in frame.boxes}
    assert all(np.isnan(by_token[t].velocity).all() for t in nulls)
    for token in [t for t, v in sidecar.items() if v is not None][:5]:
        np.testing.assert_allclose(by_token[token].velocity, sidecar[token][:2])
    assert max(b.speed for b in finite) == pytest.approx(11.3, abs=0.05)


def test_explicit_velocity_overrides_win(root: Path) -> None:
    token = "f41589aa63f5c8209d862bbb1e71aad7"
    a = NuScenesAdapter(root, VERSION, velocity_overrides={token: [1.5, -2.0]})
    boxes = {b.token: b for b in a.load_scene(SCENE).frames[0].boxes}
    np.testing.assert_allclose(boxes[token].velocity, [1.5, -2.0])
    assert np.isfinite(
        boxes["442fbb8cbf339eb52ee16ab96ac5f219"].velocity
    ).all()  # the rest still from the sidecar


def test_points_fall_in_the_boxes_that_claim_them(frame: Frame, points_ego: np.ndarray) -> None:
    points_global = geometry.transform_points(frame.global_from_ego, points_ego.astype(np.float64))
    counted, expected = [], []
    for box in frame.boxes:
        devkit_box = DevkitBox(box.center, box.size_wlh, Quaternion(box.rotation))
        counted.append(int(points_in_box(devkit_box, points_global).sum()))
        expected.append(box.num_lidar_pts)
    assert counted == expected  # all 69, the empty ones (0 points) included
    assert sum(counted) == 1009
    assert sum(n >= 5 for n in expected) == 28


# -- cameras ---------------------------------------------------------------------------------------
def test_lidar_projects_into_cam_front(frame: Frame, points_ego: np.ndarray) -> None:
    cam = frame.cameras["CAM_FRONT"]
    uv, depth, inside = project_points_to_camera(points_ego, frame.global_from_ego, cam)
    assert uv.shape == (2, N_POINTS) and depth.shape == inside.shape == (N_POINTS,)
    assert abs(int(inside.sum()) - N_CAM_FRONT) <= 0.01 * N_CAM_FRONT
    assert inside.mean() == pytest.approx(0.0884, abs=0.001)
    assert depth[inside].min() > 1.0
    assert np.isnan(uv[:, depth <= 0]).all()
    # the LiDAR pose, not the camera's, would shift the projection by pixels: the two differ
    wrong = Camera(**{**cam.__dict__, "global_from_ego": frame.global_from_ego})
    uv_wrong, _, _ = project_points_to_camera(points_ego[:, inside], frame.global_from_ego, wrong)
    assert np.median(np.linalg.norm(uv_wrong - uv[:, inside], axis=0)) > 1.0


def test_boxes_seen_by_a_camera_project_into_it(frame: Frame, provenance: dict[str, dict]) -> None:
    for channel, cam in frame.cameras.items():
        seen = [b for b in frame.boxes if channel in provenance[b.token]["cameras"]]
        assert seen, channel
        for box in seen:  # every box mmdet3d lists for a camera shows at least a corner in it
            corners = np.concatenate([box.center.reshape(3, 1), _box_corners_global(box)], axis=1)
            _, depth, inside = project_points_to_camera(corners, np.eye(4), cam)
            assert inside.any(), (channel, box.token)
    cam = frame.cameras["CAM_FRONT"]
    seen = [b for b in frame.boxes if "CAM_FRONT" in provenance[b.token]["cameras"]]
    centres = np.stack([b.center for b in seen], axis=1)
    uv, depth, inside = project_points_to_camera(centres, np.eye(4), cam)
    assert len(seen) == 47 and (depth > 0).all()
    # 46 centres inside; the 47th box is cut by the right edge, its centre 30 px beyond it
    assert inside.sum() >= len(seen) - 1
    outside = uv[:, ~inside]
    assert (outside[0] < cam.width + 50).all() and (outside[1] >= 0).all() and (outside[1] < cam.height).all()


def test_projection_picture(
    frame: Frame, points_ego: np.ndarray, provenance: dict[str, dict], tmp_path: Path
) -> None:
    cam = frame.cameras["CAM_FRONT"]
    image = cv2.cvtColor(cam.load_image(), cv2.COLOR_RGB2BGR)
    assert image.shape == (cam.height, cam.width, 3)
    uv, depth, inside = project_points_to_camera(points_ego, frame.global_from_ego, cam)
    near, far = 2.0, 40.0
    shade = (np.clip((depth[inside] - near) / (far - near), 0.0, 1.0) * 255).astype(np.uint8)
    colours = cv2.applyColorMap(shade.reshape(-1, 1), cv2.COLORMAP_JET).reshape(-1, 3)  # blue near, red far
    for (u, v), colour in zip(uv[:, inside].T, colours):
        cv2.circle(image, (int(u), int(v)), 2, tuple(int(c) for c in colour), -1)
    edges = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    drawn = 0
    for box in frame.boxes:
        if "CAM_FRONT" not in provenance[box.token]["cameras"]:
            continue
        cuv, cdepth, _ = project_points_to_camera(_box_corners_global(box), np.eye(4), cam)
        if (cdepth <= 0.5).any():
            continue
        colour = (0, 255, 255) if box.agent_class is AgentClass.VEHICLE else (255, 255, 255)
        for i, j in edges:
            cv2.line(image, tuple(int(x) for x in cuv[:, i]), tuple(int(x) for x in cuv[:, j]), colour, 2)
        drawn += 1
    assert drawn >= 40
    artifacts = (
        Path(os.environ.get("DOGMFLOW_TEST_ARTIFACTS") or tempfile.gettempdir()) / "dogmflow-test-artifacts"
    )
    artifacts.mkdir(parents=True, exist_ok=True)
    for path in (
        tmp_path / "nuscenes_cam_front_projection.png",
        artifacts / "nuscenes_cam_front_projection.png",
    ):
        assert cv2.imwrite(str(path), image)
        assert cv2.imread(str(path)).shape == image.shape


# -- splits ----------------------------------------------------------------------------------------
def test_unofficial_version_uses_a_hash_split(adapter: NuScenesAdapter) -> None:
    assert adapter.splits() == ["train", "val"]
    names = adapter.scene_names("train") + adapter.scene_names("val")
    assert names == [SCENE]
    with pytest.raises(DatasetError, match="unknown split 'mini_train'"):
        adapter.scene_names("mini_train")


def test_splits_json_is_honoured(root_copy: Path) -> None:
    (root_copy / VERSION / "splits.json").write_text(json.dumps({"train": [], "val": [SCENE]}))
    a = NuScenesAdapter(root_copy, VERSION)
    assert a.scene_names("val") == [SCENE] and a.scene_names("train") == []
    (root_copy / VERSION / "splits.json").write_text(json.dumps({"train": ["scene-9999"], "val": [SCENE]}))
    with pytest.raises(DatasetError, match="scene-9999"):
        NuScenesAdapter(root_copy, VERSION).splits()


def test_official_mini_split(root_copy: Path) -> None:
    (root_copy / VERSION).rename(root_copy / "v1.0-mini")
    a = NuScenesAdapter(root_copy, "v1.0-mini")
    assert a.splits() == ["mini_train", "mini_val"]
    assert a.scene_names("mini_train") == [SCENE]  # scene-0061 is in the official mini_train
    assert a.scene_names("train") == [SCENE]  # alias
    assert a.scene_names("val") == a.scene_names("mini_val") == []


# -- the sweep walk ----------------------------------------------------------------------------------
def _add_sweeps(root: Path, dt_us: list[int], last_in_other_scene: bool = False) -> list[str]:
    """Append non-keyframe LIDAR_TOP sweeps to the keyframe's chain, ``dt_us`` after it."""
    sds, poses = _table(root, "sample_data"), _table(root, "ego_pose")
    kf = next(r for r in sds if r["filename"] == LIDAR_FILE)
    kf_pose = next(p for p in poses if p["token"] == kf["ego_pose_token"])
    prev, tokens = kf, []
    for i, dt in enumerate(dt_us):
        token = f"sweep{i}"
        pose = {
            **kf_pose,
            "token": token,
            "timestamp": kf["timestamp"] + dt,
            "translation": [kf_pose["translation"][0] + 0.46 * (i + 1)] + kf_pose["translation"][1:],
        }
        sd = {
            **kf,
            "token": token,
            "ego_pose_token": token,
            "timestamp": kf["timestamp"] + dt,
            "is_key_frame": False,
            "prev": prev["token"],
            "next": "",
        }
        prev["next"] = token
        sds.append(sd)
        poses.append(pose)
        prev, tokens = sd, tokens + [token]
    if last_in_other_scene:
        scenes, samples = _table(root, "scene"), _table(root, "sample")
        other_sample = {
            **samples[0],
            "token": "other-sample",
            "scene_token": "other-scene",
            "prev": "",
            "next": "",
        }
        scenes.append(
            {
                **scenes[0],
                "token": "other-scene",
                "name": "scene-other",
                "first_sample_token": "other-sample",
                "last_sample_token": "other-sample",
            }
        )
        samples.append(other_sample)
        prev["sample_token"] = "other-sample"
        _write_table(root, "scene", scenes)
        _write_table(root, "sample", samples)
    _write_table(root, "sample_data", sds)
    _write_table(root, "ego_pose", poses)
    return tokens


def test_walk_keeps_sweeps_and_stops_at_the_next_scene(root_copy: Path) -> None:
    tokens = _add_sweeps(root_copy, [50_000, 100_000, 150_000], last_in_other_scene=True)
    scene = NuScenesAdapter(root_copy, VERSION).load_scene(SCENE)
    assert [f.token for f in scene.frames[1:]] == tokens[:2]  # sweep2 belongs to scene-other
    assert [f.is_keyframe for f in scene.frames] == [True, False, False]
    sweep = scene.frames[1]
    assert sweep.cameras == {} and sweep.boxes == ()
    assert sweep.timestamp_us - scene.frames[0].timestamp_us == 50_000
    assert sweep.global_from_ego[0, 3] - scene.frames[0].global_from_ego[0, 3] == pytest.approx(0.46)
    assert scene.frames[-1].timestamp_us - scene.frames[0].timestamp_us == 100_000  # the scene spans 0.1 s


def test_walk_stops_at_a_missing_hop(root_copy: Path, caplog: pytest.LogCaptureFixture) -> None:
    _add_sweeps(root_copy, [50_000])
    sds = _table(root_copy, "sample_data")
    next(r for r in sds if r["token"] == "sweep0")["next"] = "not-in-the-tables"
    _write_table(root_copy, "sample_data", sds)
    with caplog.at_level(logging.WARNING):
        scene = NuScenesAdapter(root_copy, VERSION).load_scene(SCENE)
    assert len(scene.frames) == 2
    assert "not-in-the-tables" in caplog.text and SCENE in caplog.text


@pytest.mark.parametrize("dt_us", [[0], [50_000, 20_000]])
def test_non_increasing_timestamps_are_an_error(root_copy: Path, dt_us: list[int]) -> None:
    _add_sweeps(root_copy, dt_us)
    with pytest.raises(DatasetError, match="strictly increasing") as err:
        NuScenesAdapter(root_copy, VERSION).load_scene(SCENE)
    assert err.value.scene == SCENE and SCENE in str(err.value)


# -- bad input -------------------------------------------------------------------------------------
def test_missing_dataroot(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-root"
    with pytest.raises(DatasetError, match="dataroot does not exist") as err:
        NuScenesAdapter(missing, VERSION)
    assert str(missing) in str(err.value)


def test_missing_version_folder_lists_the_present_ones(root: Path) -> None:
    with pytest.raises(DatasetError) as err:
        NuScenesAdapter(root, "v1.0-trainval")
    message = str(err.value)
    assert str(root / "v1.0-trainval") in message and "'v1.0-derived'" in message


def test_missing_table_is_named(root_copy: Path) -> None:
    (root_copy / VERSION / "ego_pose.json").unlink()
    with pytest.raises(DatasetError, match="ego_pose.json"):
        NuScenesAdapter(root_copy, VERSION)


def test_unknown_camera_and_scene(root: Path, adapter: NuScenesAdapter) -> None:
    with pytest.raises(DatasetError, match="CAM_FRONT_ZOOMED"):
        NuScenesAdapter(root, VERSION, cameras=["CAM_FRONT", "CAM_FRONT_ZOOMED"])
    with pytest.raises(DatasetError, match="scene-9999"):
        adapter.load_scene("scene-9999")
    only_front = NuScenesAdapter(root, VERSION, cameras=["CAM_FRONT"])
    assert list(only_front.load_scene(SCENE).frames[0].cameras) == ["CAM_FRONT"]


def test_missing_lidar_file(root_copy: Path) -> None:
    (root_copy / LIDAR_FILE).unlink()
    a = NuScenesAdapter(root_copy, VERSION)
    frame = a.load_scene(SCENE).frames[0]  # the tables are fine: loads lazily
    with pytest.raises(DatasetError, match="missing") as err:
        frame.load_lidar()
    assert str(root_copy / LIDAR_FILE) in str(err.value) and SCENE in str(err.value)
    with pytest.raises(DatasetError) as err:
        a.load_scene(SCENE, check_files=True)
    assert str(root_copy / LIDAR_FILE) in str(err.value) and SCENE in str(err.value)


def test_truncated_lidar_file(root_copy: Path) -> None:
    path = root_copy / LIDAR_FILE
    data = path.read_bytes()
    path.write_bytes(data[: 20 * 1000 + 7])
    frame = NuScenesAdapter(root_copy, VERSION).load_scene(SCENE).frames[0]
    with pytest.raises(DatasetError, match="truncated") as err:
        frame.load_lidar()
    assert str(path) in str(err.value) and SCENE in str(err.value)


def test_nonfinite_points(root_copy: Path) -> None:
    path = root_copy / LIDAR_FILE
    raw = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
    raw[[3, 500, 20_000], 0] = np.nan
    raw[7, 2] = np.inf
    raw.tofile(path)
    frame = NuScenesAdapter(root_copy, VERSION).load_scene(SCENE).frames[0]
    sweep = frame.load_lidar()
    assert sweep.n_dropped == 4 and sweep.points.shape == (3, N_POINTS - 4)
    assert np.isfinite(sweep.points).all()
    with pytest.raises(DatasetError, match="NaN or inf") as err:
        frame.load_lidar(nonfinite="raise")
    assert SCENE in str(err.value)


def test_missing_camera_image(root_copy: Path) -> None:
    (root_copy / CAM_FRONT_FILE).unlink()
    a = NuScenesAdapter(root_copy, VERSION)
    frame = a.load_scene(SCENE).frames[0]
    with pytest.raises(DatasetError, match="camera image is missing") as err:
        frame.cameras["CAM_FRONT"].load_image()
    assert str(root_copy / CAM_FRONT_FILE) in str(err.value) and SCENE in str(err.value)
    assert frame.cameras["CAM_BACK"].load_image().shape == (900, 1600, 3)
    # The LiDAR stages never read images: the file check of a scene is LiDAR only ...
    scene = a.load_scene(SCENE, check_files=True)
    # ... and the camera stages check their own, naming the file.
    require_cameras(scene, ["CAM_BACK"], check_files=True)
    with pytest.raises(DatasetError, match="camera image of CAM_FRONT .* is missing") as err:
        require_cameras(scene, SURROUND_CAMERAS, check_files=True)
    assert str(root_copy / CAM_FRONT_FILE) in str(err.value) and err.value.scene == SCENE


def _strip_cameras(root: Path) -> None:
    """Make the dataroot LiDAR only: no camera sensor, calibration or sample_data record, no image."""
    sensors = _table(root, "sensor")
    cams = {s["token"] for s in sensors if s["modality"] == "camera"}
    calib = _table(root, "calibrated_sensor")
    cam_calib = {c["token"] for c in calib if c["sensor_token"] in cams}
    data = _table(root, "sample_data")
    for sd in data:
        if sd["calibrated_sensor_token"] in cam_calib:
            (root / sd["filename"]).unlink(missing_ok=True)
    _write_table(root, "sensor", [s for s in sensors if s["token"] not in cams])
    _write_table(root, "calibrated_sensor", [c for c in calib if c["token"] not in cam_calib])
    _write_table(root, "sample_data", [d for d in data if d["calibrated_sensor_token"] not in cam_calib])


def test_lidar_only_dataroot_opens_and_says_which_cameras_are_absent(
    root_copy: Path, caplog: pytest.LogCaptureFixture
) -> None:
    _strip_cameras(root_copy)
    with caplog.at_level(logging.WARNING, logger="dogmflow.datasets.devkit_tables"):
        a = NuScenesAdapter(root_copy, VERSION)  # raised "unknown camera channels" before
        scene = a.load_scene(SCENE, check_files=True)
    assert a.cameras == () and a.absent_cameras == SURROUND_CAMERAS
    said = [r.getMessage() for r in caplog.records if "absent" in r.getMessage()]
    assert len(said) == 1 and all(c in said[0] for c in SURROUND_CAMERAS)  # once, naming them
    frame = scene.frames[0]
    assert frame.cameras == {} and len(frame.boxes) == 69 and frame.load_lidar().points.shape[1] == N_POINTS
    with pytest.raises(DatasetError, match="no camera CAM_FRONT, CAM_FRONT_RIGHT") as err:
        require_cameras(a, SURROUND_CAMERAS)
    assert "LiDAR only" in str(err.value)
    with pytest.raises(DatasetError, match=f"keyframe {frame.token} has no camera CAM_FRONT") as err:
        require_cameras(scene, ["CAM_FRONT"])
    assert err.value.scene == SCENE
    with pytest.raises(DatasetError, match="unknown camera channels"):  # asked for by name: refused
        NuScenesAdapter(root_copy, VERSION, cameras=["CAM_FRONT"])


def test_some_cameras_absent_opens_the_others(root_copy: Path) -> None:
    sensors = _table(root_copy, "sensor")
    back = next(s for s in sensors if s["channel"] == "CAM_BACK")
    calib = [c for c in _table(root_copy, "calibrated_sensor") if c["sensor_token"] != back["token"]]
    keep = {c["token"] for c in calib}
    _write_table(root_copy, "sensor", [s for s in sensors if s is not back])
    _write_table(root_copy, "calibrated_sensor", calib)
    data = _table(root_copy, "sample_data")
    _write_table(root_copy, "sample_data", [d for d in data if d["calibrated_sensor_token"] in keep])
    a = NuScenesAdapter(root_copy, VERSION)
    assert a.absent_cameras == ("CAM_BACK",) and "CAM_BACK" not in a.cameras and len(a.cameras) == 5
    assert set(a.load_scene(SCENE).frames[0].cameras) == set(a.cameras)
    with pytest.raises(DatasetError, match="no camera CAM_BACK "):
        require_cameras(a, SURROUND_CAMERAS)


# -- bad annotations and tables ----------------------------------------------------------------------
@pytest.mark.parametrize(
    "field, value, words",
    [
        ("size", [0.0, 4.0, 1.5], "size"),
        ("size", [-1.9, 4.6, 1.6], "size"),
        ("size", [1.9, float("nan"), 1.6], "size"),
        ("size", [1.9, 4.6, float("inf")], "size"),
        ("translation", [float("nan"), 600.0, 1.0], "centre"),
        ("translation", [400.0, float("inf"), 1.0], "centre"),
        ("rotation", [float("nan"), 0.0, 0.0, 1.0], "rotation"),
        ("rotation", [0.0, 0.0, 0.0, 0.0], "rotation"),
    ],
)
def test_bad_annotation_is_an_error_naming_its_token(
    root_copy: Path, field: str, value: list, words: str
) -> None:
    anns = _table(root_copy, "sample_annotation")
    victim = anns[5]
    victim[field] = value
    _write_table(root_copy, "sample_annotation", anns)
    with pytest.raises(DatasetError, match=words) as err:
        NuScenesAdapter(root_copy, VERSION).load_scene(SCENE)
    assert victim["token"] in str(err.value) and err.value.scene == SCENE
    assert err.value.path.endswith("sample_annotation.json")


@pytest.mark.parametrize("content", ["", '[{"token": "abc", ', "not json at all"])
@pytest.mark.parametrize("table", ["sample_data", "ego_pose", "sensor"])
def test_a_table_that_is_not_json_is_named(root_copy: Path, table: str, content: str) -> None:
    path = root_copy / VERSION / f"{table}.json"
    path.write_text(content)
    with pytest.raises(DatasetError, match="not valid JSON") as err:
        NuScenesAdapter(root_copy, VERSION)
    assert err.value.path == str(path) and f"{table}.json" in str(err.value)
    assert ("empty file" in str(err.value)) == (content == "")


# -- iter_scenes -----------------------------------------------------------------------------------
def test_iter_scenes_skips_a_broken_scene(root_copy: Path, caplog: pytest.LogCaptureFixture) -> None:
    scenes = _table(root_copy, "scene")
    scenes.insert(
        0,
        {
            **scenes[0],
            "token": "broken-scene",
            "name": "scene-broken",
            "first_sample_token": "gone",
            "last_sample_token": "gone",
        },
    )
    _write_table(root_copy, "scene", scenes)
    a = NuScenesAdapter(root_copy, VERSION)
    failures: list[SceneFailure] = []
    with caplog.at_level(logging.WARNING):
        loaded = list(iter_scenes(a, ["scene-broken", SCENE, "scene-absent"], failures=failures))
    assert [s.name for s in loaded] == [SCENE]
    assert [f.scene for f in failures] == ["scene-broken", "scene-absent"]
    assert "no sample of this scene" in failures[0].reason
    assert isinstance(failures[0].error, DatasetError)
    assert "scene-broken" in caplog.text and "scene-absent" in caplog.text
    with pytest.raises(DatasetError):
        list(iter_scenes(a, ["scene-broken", SCENE], on_error="raise"))


def test_iter_scenes_catches_broken_records_and_passes_options(
    adapter: NuScenesAdapter, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = adapter.load_scene
    calls: list[dict] = []

    def load_scene(name: str, **kwargs: object) -> Scene:
        calls.append(kwargs)
        if name == "bad":
            raise KeyError("0123abcd")
        return real(name, **kwargs)

    monkeypatch.setattr(adapter, "load_scene", load_scene)
    failures: list[SceneFailure] = []
    loaded = list(iter_scenes(adapter, ["bad", SCENE], failures=failures, check_files=True))
    assert [s.name for s in loaded] == [SCENE]
    assert failures[0].scene == "bad" and "0123abcd" in failures[0].reason
    assert calls == [{"check_files": True}] * 2


def test_degenerate_pose_is_an_error_naming_the_record(root_copy: Path) -> None:
    poses = _table(root_copy, "ego_pose")
    sd = next(r for r in _table(root_copy, "sample_data") if r["filename"] == LIDAR_FILE)
    next(p for p in poses if p["token"] == sd["ego_pose_token"])["rotation"] = [0.0, 0.0, 0.0, 0.0]
    _write_table(root_copy, "ego_pose", poses)
    with pytest.raises(DatasetError, match="malformed ego_pose record") as err:
        NuScenesAdapter(root_copy, VERSION).load_scene(SCENE)
    assert err.value.scene == SCENE and sd["ego_pose_token"] in str(err.value)

"""``dogmflow view`` on the repo's real nuScenes keyframe, read back with Rerun's own reader.

The recording must hold what the data holds: the sweep's points (each with the filter's class),
the 69 annotated boxes, six cameras whose logged pose and pinhole put the boxes that nuScenes says
each camera saw inside its image, and the DOGM. The synthetic world with every stage's output
(frames, S, the store, a checkpoint) is in ``test_run_command.py``, which has them built already.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from dogmflow.datasets.devkit_tables import SURROUND_CAMERAS
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.pipeline.cli import main
from dogmflow.pipeline.view import layout
from dogmflow.pipeline.view.log import return_classes

VERSION = "v1.0-derived"


@pytest.fixture(scope="module")
def real(realdata_dir, tmp_path_factory, read_recording):
    """(the keyframe's Frame, the recording read back, the .rrd path)."""
    root = str(realdata_dir / "nuscenes-scene0061-kf0")
    out = tmp_path_factory.mktemp("view") / "scene-0061.rrd"
    argv = ["view", "--dataroot", root, "--version", VERSION, "--scene", "scene-0061", "--out", str(out)]
    assert main(argv) == 0
    frame = NuScenesAdapter(root, VERSION).load_scene("scene-0061").frames[0]
    return frame, read_recording(str(out)), out


def _matrix(column_major: list[float], n: int) -> np.ndarray:
    return np.asarray(column_major, np.float64).reshape(n, n).T


def test_the_real_keyframe_has_every_entity_one_step_its_points_and_its_boxes(real):
    frame, rec, out = real
    cameras = {f"{layout.CAMERAS}/{c}" for c in SURROUND_CAMERAS}
    for path in {layout.EGO, layout.LIDAR, layout.BOXES, layout.DOGM_GROUND, layout.DOGM_VELOCITY} | cameras:
        assert path in rec.entities, path
    for path in (layout.BEV_DOGM, layout.BEV_AGENTS):
        assert path in rec.entities, path
    for camera in cameras:
        assert {"rerun.components.PinholeProjection", "rerun.components.Blob"} <= rec.components(camera)

    frames, points = rec.column(layout.LIDAR, "Position3D")
    sweep = frame.load_lidar()
    assert frames == [0] and len(points[0]) == sweep.points.shape[1] == 34688
    np.testing.assert_allclose(np.asarray(points[0]).T, sweep.points, atol=1e-5)
    _, classes = rec.column(layout.LIDAR, "ClassId")
    np.testing.assert_array_equal(classes[0], return_classes(sweep, DogmConfig()))
    counts = np.bincount(classes[0], minlength=4)
    assert counts[layout.RETURN_GROUND] > 10000 and counts[layout.RETURN_OBSTACLE] > 3000

    _, labels = rec.column(layout.BOXES, "Text")
    assert len(labels[0]) == len(frame.boxes) == 69
    assert labels[0][0] == f"{frame.boxes[0].category} #{frame.boxes[0].instance_token[:8]}"
    times, _ = rec.column(layout.LIDAR, "Position3D", index=layout.SENSOR_TIME)
    assert times == [frame.timestamp_us]
    saved = json.loads(out.with_suffix(".json").read_text())
    assert DogmConfig.from_dict(saved["dogm_config"], "view.json") == DogmConfig()
    assert saved["report"]["n_frames"] == 1 and saved["dataroot"].endswith("nuscenes-scene0061-kf0")


def _camera(rec, channel: str) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(global_from_camera <4, 4>, K <3, 3>, (width, height)) as logged."""
    path = f"{layout.CAMERAS}/{channel}"
    pose = np.eye(4)
    pose[:3, :3] = _matrix(rec.column(path, "TransformMat3x3")[1][0][0], 3)
    pose[:3, 3] = rec.column(path, "Translation3D")[1][0][0]
    K = _matrix(rec.column(path, "PinholeProjection")[1][0][0], 3)
    width, height = rec.column(path, "Resolution")[1][0][0]
    return pose, K, (int(width), int(height))


def _project(points_global: np.ndarray, pose: np.ndarray, K: np.ndarray, size) -> np.ndarray:
    """<bool: n> points <3, n> that land inside the image, in front of the camera."""
    cam = np.linalg.inv(pose) @ np.vstack([points_global, np.ones(points_global.shape[1])])
    uvw = K @ cam[:3]
    u, v = uvw[0] / uvw[2], uvw[1] / uvw[2]
    return (cam[2] > 0.5) & (u >= 0) & (u < size[0]) & (v >= 0) & (v < size[1])


def test_boxes_and_points_project_into_the_cameras_that_saw_them(real, realdata_dir):
    """The logged camera poses and pinholes are the ones the viewer projects with: the boxes that
    nuScenes lists as seen by a camera land in that camera's image, and none that only the
    other cameras saw."""
    frame, rec, _ = real
    seen_by = {
        a["token"]: set(a["cameras"])
        for a in json.loads((realdata_dir / "nuscenes-scene0061-kf0" / "provenance.json").read_text())[
            "annotations"
        ]
    }
    _, centres = rec.column(layout.BOXES, "PoseTranslation3D")
    centres = np.asarray(centres[0], np.float64).T
    np.testing.assert_allclose(centres, np.stack([b.center for b in frame.boxes], 1), atol=1e-3)
    ego = np.eye(4)
    ego[:3, :3] = _matrix(rec.column(layout.EGO, "TransformMat3x3")[1][0][0], 3)
    ego[:3, 3] = rec.column(layout.EGO, "Translation3D")[1][0][0]
    np.testing.assert_allclose(ego, frame.global_from_ego, atol=1e-3)
    sweep_global = (ego @ np.vstack([frame.load_lidar().points, np.ones(34688)]))[:3]
    hits = []
    for channel in SURROUND_CAMERAS:
        pose, K, size = _camera(rec, channel)
        mine = [i for i, b in enumerate(frame.boxes) if channel in seen_by[b.token]]
        others = [
            i for i, b in enumerate(frame.boxes) if seen_by[b.token] and channel not in seen_by[b.token]
        ]
        inside = _project(centres, pose, K, size)
        hits += list(inside[mine])
        assert mine and inside[mine].any() and not inside[others].any(), channel
        assert _project(sweep_global, pose, K, size).sum() > 1000, channel
    assert np.mean(hits) >= 0.9  # 79 of 84: a centre of a box cut by the image's edge lies outside it


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--checkpoint", "run"], "--checkpoint needs --store"),
        (["--out", "x.png"], "--out must name a .rrd file"),
        ([], "give --dataroot and --version, or --frames"),
    ],
)
def test_view_refuses_what_it_cannot_do_before_writing(tmp_path, capsys, argv, message):
    out = ["--out", str(tmp_path / "v.rrd")] if "--out" not in argv else []
    assert main(["view", "--scene", "scene-0061", *out, *argv]) == 2
    assert capsys.readouterr().err.startswith(f"error: {message}")
    assert not list(tmp_path.iterdir())


def test_an_unknown_scene_is_one_error_line_and_no_file(realdata_dir, tmp_path, capsys):
    root = str(realdata_dir / "nuscenes-scene0061-kf0")
    argv = ["view", "--dataroot", root, "--version", VERSION, "--scene", "scene-9999"]
    assert main(argv + ["--out", str(tmp_path / "v.rrd")]) == 2
    assert "scene-9999" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def _free_port_pair() -> int:
    """A loopback port whose successor is free too (the web viewer's page and its data)."""
    import socket

    for _ in range(50):
        with socket.socket() as a, socket.socket() as b:
            a.bind(("127.0.0.1", 0))
            port = a.getsockname()[1]
            try:
                b.bind(("127.0.0.1", port + 1))
            except OSError:
                continue
            return port
    raise RuntimeError("no two adjacent free loopback ports")


def test_serve_hosts_the_web_viewer_on_a_local_port(realdata_dir):
    """``--serve PORT``: once the scene is logged the command says where, the page answers on
    localhost, and the process ends on an interrupt. Every wait is bounded in time."""
    import queue
    import signal
    import subprocess
    import sys
    import threading
    import urllib.request

    port = _free_port_pair()
    root = str(realdata_dir / "nuscenes-scene0061-kf0")
    argv = [sys.executable, "-m", "dogmflow.pipeline.cli", "view", "--dataroot", root, "--version", VERSION]
    proc = subprocess.Popen(
        argv + ["--scene", "scene-0061", "--serve", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    try:
        said = ""
        while "Ctrl-C ends it" not in said:
            said = lines.get(timeout=120)  # queue.Empty fails the test if it never comes
        assert f"at http://localhost:{port}?url=ws://localhost:{port + 1}; Ctrl-C ends it" in said
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as page:
            assert page.status == 200 and "Rerun" in page.read().decode()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0
    finally:
        proc.kill()
        proc.wait(timeout=10)


def test_a_scene_without_samples_in_the_store_is_recorded_without_forecasts(
    realdata_dir, tmp_path, read_recording, caplog
):
    """One keyframe makes no window: the store holds the scene with no sample."""
    root = str(realdata_dir / "nuscenes-scene0061-kf0")
    frames, store = tmp_path / "frames", tmp_path / "store.zarr"
    light = ["--extent", "20", "--resolution", "0.2", "--particles", "10000", "--births", "1000"]
    assert main(["frames", "--dataroot", root, "--version", VERSION, "--out", str(frames), *light]) == 0
    main(["shards", "--frames", str(frames), "--out", str(store), "--workers", "1"])
    rrd = tmp_path / "v.rrd"
    with caplog.at_level("WARNING"):
        argv = ["view", "--frames", str(frames), "--store", str(store), "--scene", "scene-0061"]
        assert main(argv + ["--out", str(rrd)]) == 0
    assert "has no samples in the store" in caplog.text
    rec = read_recording(str(rrd))
    assert layout.LIDAR in rec.entities and not any(p.startswith(layout.FORECAST) for p in rec.entities)

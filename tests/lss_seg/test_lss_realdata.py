"""lss_seg on the real nuScenes keyframe (scene-0061, 1600 x 900, real calibration): every frustum
point projects into its own camera's image through the dataset's projection; CAM_FRONT's
footprint is the wedge ahead; a forward pass of the full-size model is finite. Draws the six
footprints to $DOGMFLOW_TEST_ARTIFACTS (default <tmp>/dogmflow-test-artifacts)/lss_frustum_footprints.png."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import ARTIFACTS

from dogmflow.datasets import geometry
from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.datasets.projection import project_points_to_camera
from dogmflow.lss_seg.config import LssConfig
from dogmflow.lss_seg.data import ImageCache, KeyframeRecord, camera_inputs
from dogmflow.lss_seg.geometry.frustum import frustum_lattice, frustum_to_ego
from dogmflow.lss_seg.model import LiftSplatShoot

ARTIFACT = ARTIFACTS / "lss_frustum_footprints.png"
COLOURS = {
    "CAM_FRONT": (0, 0, 255),
    "CAM_FRONT_LEFT": (0, 160, 255),
    "CAM_FRONT_RIGHT": (255, 0, 255),
    "CAM_BACK": (255, 0, 0),
    "CAM_BACK_LEFT": (0, 200, 0),
    "CAM_BACK_RIGHT": (200, 200, 0),
}  # BGR


@pytest.fixture(scope="module")
def setup(realdata_dir: Path):
    root = realdata_dir / "nuscenes-scene0061-kf0"
    frame = NuScenesAdapter(root, "v1.0-derived").load_scene("scene-0061", check_files=True).frames[0]
    rec = KeyframeRecord(
        scene="scene-0061",
        index=0,
        token=frame.token,
        global_from_ego=frame.global_from_ego,
        cameras=dict(frame.cameras),
    )
    cfg = LssConfig()
    inputs = camera_inputs(rec, cfg, ImageCache(cfg.cache_scale), rng=None)
    t = {k: torch.from_numpy(v)[None] for k, v in inputs.items()}
    points = frustum_to_ego(
        frustum_lattice(cfg), t["intrinsics"], t["ego_from_camera"], t["post_rot"], t["post_trans"]
    )[0].numpy()
    return frame, cfg, t, points


def test_every_frustum_point_projects_into_its_camera(setup) -> None:
    frame, cfg, _, points = setup
    for n, name in enumerate(cfg.cameras):
        cam = frame.cameras[name]
        uv, depth, inside = project_points_to_camera(points[n].reshape(-1, 3).T, frame.global_from_ego, cam)
        assert inside.all(), name
        np.testing.assert_allclose(depth, np.repeat(cfg.depth_bins(), np.prod(cfg.feature_hw)), atol=1e-6)
        # The test-time crop is a band of the image: the lattice spans it (stride 16 at scale 0.22 = 73 px).
        assert uv[0].min() < 80 and uv[0].max() > cam.width - 80, name


def test_cam_front_footprint_is_the_wedge_ahead(setup) -> None:
    frame, cfg, _, points = setup
    front = points[cfg.cameras.index("CAM_FRONT")].reshape(-1, 3)
    az = np.degrees(np.arctan2(front[:, 1], front[:, 0]))
    cam = frame.cameras["CAM_FRONT"]
    # The wedge from the calibration alone: the azimuths of the image's left / right edge rays.
    rays = np.linalg.inv(cam.intrinsics) @ np.array(
        [[0.0, cam.width - 1.0], [cam.height / 2] * 2, [1.0, 1.0]]
    )
    edge = geometry.rotate_vectors(
        geometry.invert(frame.global_from_ego) @ cam.global_from_ego @ cam.ego_from_camera, rays
    )
    edge_az = np.degrees(np.arctan2(edge[1], edge[0]))  # [left edge (+), right edge (-)]
    assert edge_az[0] > 30 and edge_az[1] < -30  # ~70 deg horizontal field of view, centred ahead
    assert (front[:, 0] > 0).all() and az.max() <= edge_az[0] + 0.5 and az.min() >= edge_az[1] - 0.5
    assert (
        az.max() > edge_az[0] - 4 and az.min() < edge_az[1] + 4
    )  # and it fills the wedge (one lattice step)
    rng = np.hypot(front[:, 0], front[:, 1])
    assert rng.min() < 7 and 44 < rng.max() < 60  # depth 4-45 m from a camera ~1.7 m ahead of the ego origin


def test_forward_pass_on_the_real_keyframe_is_finite(setup) -> None:
    _, cfg, t, _ = setup
    torch.manual_seed(0)
    model = LiftSplatShoot(cfg).eval()
    dogm = torch.zeros(1, 3, *cfg.bev_grid.shape)
    dogm[:, 0] = 1.0  # all unknown
    with torch.no_grad():
        logits = model(
            t["images"], t["intrinsics"], t["ego_from_camera"], t["post_rot"], t["post_trans"], dogm
        )
    assert logits.shape == (1, 1, 200, 200) and torch.isfinite(logits).all()
    assert 0.05 < t["images"].mean() < 0.95 and t["images"].std() > 0.05  # real pixels went in, not black


def test_draw_frustum_footprints(setup) -> None:
    frame, cfg, _, points = setup
    canvas_grid = GridSpec(480, 480, 0.25)  # 120 m: the 100 m BEV grid and a margin
    img = np.full(canvas_grid.shape + (3,), 255, np.uint8)
    lidar = frame.load_lidar().points
    for u, v in canvas_grid.pixel_from_metres(lidar[:2]).astype(int):
        if 0 <= u < img.shape[1] and 0 <= v < img.shape[0]:
            img[v, u] = (150, 150, 150)
    bev = cfg.bev_grid
    corners = np.array(
        [
            [bev.x_range[1], bev.x_range[1], bev.x_range[0], bev.x_range[0]],
            [bev.y_range[1], bev.y_range[0], bev.y_range[0], bev.y_range[1]],
        ]
    )
    cv2.polylines(img, [canvas_grid.pixel_from_metres(corners).round().astype(np.int32)], True, (0, 0, 0), 1)
    for n, name in enumerate(cfg.cameras):
        pts = points[n].reshape(-1, 3).T
        for u, v in canvas_grid.pixel_from_metres(pts[:2]).round().astype(int):
            cv2.circle(img, (int(u), int(v)), 1, COLOURS[name], -1)
        far = points[n, -1].reshape(-1, 3).mean(axis=0)  # the far arc's middle
        tip = canvas_grid.pixel_from_metres(far[:2, None] * 1.1)[0]
        cv2.putText(
            img,
            name,
            (int(np.clip(tip[0] - 45, 0, 380)), int(np.clip(tip[1], 12, 460))),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            COLOURS[name],
            1,
        )
    ego = (
        canvas_grid.pixel_from_metres(np.array([[3.4, -1.2, -1.2, 3.4], [1.1, 1.1, -1.1, -1.1]]))
        .round()
        .astype(np.int32)
    )
    cv2.fillPoly(img, [ego], (0, 0, 0))
    cv2.putText(
        img,
        "x forward = up, y left = left; grey: LiDAR; box: 100 m BEV grid",
        (4, 474),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.35,
        (0, 0, 0),
        1,
    )
    ARTIFACT.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(ARTIFACT), img)
    assert ARTIFACT.stat().st_size > 10_000

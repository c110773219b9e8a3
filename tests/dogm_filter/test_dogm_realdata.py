"""The DOGM filter on the real nuScenes keyframe: every annotated object the LiDAR saw is
occupied, also behind low obstacles, and the same holds for a sensor mounted 0.35 m lower.

The keyframe (tests/data/realdata/nuscenes-scene0061-kf0) has 27 boxes with >= 5 LiDAR returns
inside the grid: 5 vehicles, 9 pedestrians, 13 barriers / cones / a cart. Several stand behind
barriers or on raised ground behind them, seen only over the barriers' tops.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from dogmflow.datasets import geometry
from dogmflow.datasets.categories import AgentClass
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.datasets.pictures import dogm_rgb
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.filter import DogmFilter
from dogmflow.dogm_filter.ground import classify_returns, fit_ground

VERSION = "v1.0-derived"
#: One sweep's occupancy does not depend on the particle count (P_stat + P_dyn = m_occ on a
#: fresh start), so the grid is the default one and the particles are few: a fast test.
CFG = DogmConfig(n_particles=20_000, n_births=2_000)
#: The lowered sensor: the ego origin 0.35 m above the road (a rear-axle origin).
LIFT_M = 0.35


def _frame(root: Path):
    return NuScenesAdapter(str(root), VERSION).load_scene("scene-0061").frames[0]


def _boxes_seen(frame, grid, min_returns: int = 5):
    """[(box, centre <3> ego frame, yaw)] of boxes with >= min_returns LiDAR returns, centre in the grid."""
    ego_from_global = geometry.invert(frame.global_from_ego)
    out = []
    for box in frame.boxes:
        pose = ego_from_global @ box.global_from_box()
        centre = pose[:3, 3]
        _, _, inside = grid.cell_index(np.array([centre[0]]), np.array([centre[1]]))
        if box.num_lidar_pts >= min_returns and inside[0]:
            out.append((box, centre, geometry.yaw_from_transform(pose)))
    return out


def _footprint(grid, centre, size_wlh, yaw, grow_m: float = 0.0) -> np.ndarray:
    corners = geometry.box_corners(centre[:2], (size_wlh[0] + 2 * grow_m, size_wlh[1] + 2 * grow_m, 0.0), yaw)
    mask = np.zeros(grid.shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(grid.pixel_from_metres(corners)).astype(np.int32), 1)
    return mask > 0


def _box_coverage(frame, dogm, grid) -> dict[str, bool]:
    """{box token: any cell within 0.2 m of the footprint has P_stat + P_dyn > 0.5}."""
    occupied = dogm.P[1] + dogm.P[2] > 0.5
    return {
        box.token: bool(occupied[_footprint(grid, c, box.size_wlh, yaw, grow_m=0.2)].any())
        for box, c, yaw in _boxes_seen(frame, grid)
    }


def _returns_in_box(points: np.ndarray, frame, box, above_bottom_m: float = 0.0) -> np.ndarray:
    """<bool: n> ego-frame points inside the 3-D box, at least ``above_bottom_m`` above its bottom."""
    box_from_ego = geometry.invert(geometry.invert(frame.global_from_ego) @ box.global_from_box())
    local = geometry.transform_points(box_from_ego, points)
    w, l, h = box.size_wlh
    inside = (np.abs(local[0]) <= l / 2) & (np.abs(local[1]) <= w / 2) & (local[2] <= h / 2)
    return inside & (local[2] >= above_bottom_m - h / 2)


@pytest.fixture(scope="module")
def keyframe(realdata_dir):
    frame = _frame(realdata_dir / "nuscenes-scene0061-kf0")
    sweep = frame.load_lidar()
    dogm = DogmFilter(CFG).process(frame, sweep)
    return frame, sweep, dogm


def test_every_box_with_5_returns_has_an_occupied_cell(keyframe):
    frame, _, dogm = keyframe
    covered = _box_coverage(frame, dogm, CFG.grid)
    classes = {b.token: b.agent_class for b, _, _ in _boxes_seen(frame, CFG.grid)}
    assert len(covered) == 27  # the keyframe as documented: the test means something
    assert sum(classes[t] == AgentClass.VEHICLE for t in covered) == 5
    assert sum(classes[t] == AgentClass.PEDESTRIAN for t in covered) == 9
    missed = [t for t, ok in covered.items() if not ok]
    assert not missed, [
        (frame_box.category, frame_box.token) for frame_box in frame.boxes if frame_box.token in missed
    ]


def test_pedestrians_behind_barriers_are_occupied_not_unknown(keyframe):
    """The three pedestrians at 18.0, 21.8 and 28.8 m stand higher than the road near the ego,
    seen over barriers: their footprints used to read P_unk = 1."""
    frame, sweep, dogm = keyframe
    obstacle, ground, _ = classify_returns(sweep, CFG)
    raised = [
        (box, c, yaw)
        for box, c, yaw in _boxes_seen(frame, CFG.grid)
        if box.agent_class == AgentClass.PEDESTRIAN and c[2] > 1.4
    ]
    assert len(raised) == 3
    for box, c, yaw in raised:
        inside = _returns_in_box(sweep.points, frame, box)
        assert inside.sum() >= 5
        assert obstacle[inside].mean() >= 0.5, (box.token, obstacle[inside], ground[inside])
        cells = _footprint(CFG.grid, c, box.size_wlh, yaw, grow_m=0.2)
        assert (dogm.P[1] + dogm.P[2])[cells].max() > 0.5
        assert dogm.P[3][cells].min() < 0.5  # not all unknown any more


def test_the_ground_does_not_grow_onto_far_bodies(keyframe):
    """Of every box within the scan's range, the returns 0.5 m or more above its bottom (its
    body, over the road it stands on) mostly read as no ground. A bus at 53 m, its body seen
    1.8 m up by one ring 24-31 m past its sectors' last road bins, passed as a rise of the road
    until a narrow band with the ring unhindered past both ends counted as no road
    (ground_growth._is_narrow); so did single returns on pedestrians at 44-68 m (15 body returns of 753
    read ground then, 8 now, on pedestrians at 29 and 48 m and a vehicle past the range)."""
    frame, sweep, _ = keyframe
    _, ground, _ = classify_returns(sweep, CFG)
    origin = np.asarray(sweep.origin)[:2, None]
    in_range = np.hypot(*(sweep.points[:2] - origin)) < CFG.max_range_m
    judged = 0
    for box in frame.boxes:
        body = _returns_in_box(sweep.points, frame, box, above_bottom_m=0.5) & in_range
        if body.sum() >= 3:
            judged += 1
            assert ground[body].mean() < 0.5, (box.category, int(ground[body].sum()), int(body.sum()))
    assert judged >= 10


def _lowered_dataroot(src: Path, dst: Path, lift_m: float) -> Path:
    """A copy of the keyframe whose ego origin is ``lift_m`` above the road: the LiDAR's
    calibrated z lowered and every ego pose raised by ``lift_m``, so the world is unchanged
    but the ego frame's ground sits at z = -lift_m. Sweeps and images are linked, not copied."""
    dst.mkdir()
    for name in os.listdir(src):
        if name != VERSION:
            os.symlink(src / name, dst / name)
    shutil.copytree(src / VERSION, dst / VERSION)
    tables = dst / VERSION
    sensors = {s["token"]: s for s in json.loads((tables / "sensor.json").read_text())}
    calib = json.loads((tables / "calibrated_sensor.json").read_text())
    for c in calib:
        if sensors[c["sensor_token"]]["modality"] == "lidar":
            c["translation"][2] -= lift_m
    (tables / "calibrated_sensor.json").write_text(json.dumps(calib))
    poses = json.loads((tables / "ego_pose.json").read_text())
    for p in poses:
        p["translation"][2] += lift_m
    (tables / "ego_pose.json").write_text(json.dumps(poses))
    return dst


@pytest.fixture(scope="module")
def lowered(realdata_dir, tmp_path_factory):
    src = realdata_dir / "nuscenes-scene0061-kf0"
    root = _lowered_dataroot(src, tmp_path_factory.mktemp("lowered") / "kf", LIFT_M)
    frame = _frame(root)
    return frame, frame.load_lidar()


def test_lowered_sensor_the_world_is_unchanged(keyframe, lowered):
    frame, sweep, _ = keyframe
    frame_l, sweep_l = lowered
    assert np.allclose(sweep_l.points[2], sweep.points[2] - LIFT_M, atol=1e-4)
    assert np.allclose(sweep_l.points[:2], sweep.points[:2], atol=1e-4)
    assert np.isclose(frame_l.sensor_origin[2], frame.sensor_origin[2] - LIFT_M)
    assert np.allclose(frame_l.global_from_ego[:3, 3], frame.global_from_ego[:3, 3] + [0, 0, LIFT_M])


def test_lowered_sensor_ground_seed_is_estimated(keyframe, lowered):
    _, sweep, _ = keyframe
    _, sweep_l = lowered
    seed = fit_ground(sweep.points, CFG, sweep.origin).seed_z
    seed_l = fit_ground(sweep_l.points, CFG, sweep_l.origin).seed_z
    assert abs(seed) < 0.05  # nuScenes' ego origin is on the road
    assert abs(seed_l - (seed - LIFT_M)) < 0.02
    # the override still rules: the old assumption, z = 0 under the ego
    assert fit_ground(sweep_l.points, DogmConfig(ground_seed_z_m=0.0), sweep_l.origin).seed_z == 0.0


def test_lowered_sensor_cars_are_obstacles_not_ground(keyframe, lowered):
    """The body returns of every vehicle (0.5 to 2.5 m above the box's bottom: the boxes reach
    0.3 m into the road, the truck's roof is above ``obstacle_max_height_m``) are obstacles,
    none is ground, and the classification is the original mounting's, point for point."""
    frame, sweep, _ = keyframe
    frame_l, sweep_l = lowered
    obstacle, ground, _ = classify_returns(sweep, CFG)
    obstacle_l, ground_l, _ = classify_returns(sweep_l, CFG)
    assert (obstacle == obstacle_l).mean() > 0.995 and (ground == ground_l).mean() > 0.995
    checked = 0
    for box, c, _ in _boxes_seen(frame_l, CFG.grid):
        if box.agent_class != AgentClass.VEHICLE:
            continue
        inside = _returns_in_box(sweep_l.points, frame_l, box)
        bottom = c[2] - box.size_wlh[2] / 2  # ego frame of the lowered mounting
        body = inside & (sweep_l.points[2] > bottom + 0.5) & (sweep_l.points[2] < bottom + 2.5)
        if body.sum() < 5:
            continue
        checked += 1
        assert obstacle_l[body].mean() >= 0.95, box.token
        assert not ground_l[body].any(), box.token
    assert checked >= 4


def test_lowered_sensor_box_coverage_holds(lowered):
    frame_l, sweep_l = lowered
    dogm = DogmFilter(CFG).process(frame_l, sweep_l)
    covered = _box_coverage(frame_l, dogm, CFG.grid)
    assert len(covered) == 27 and all(covered.values()), [t for t, ok in covered.items() if not ok]


def draw_keyframe(frame, dogm, grid) -> np.ndarray:
    """<np.uint8: H, W, 3> the DOGM (R = unknown, G = dynamic, B = static, black = free) with
    every box outlined: white where covered (an occupied cell within 0.2 m), yellow where not,
    grey for boxes with < 5 returns."""
    image = np.ascontiguousarray(dogm_rgb(dogm.P))
    covered = _box_coverage(frame, dogm, grid)
    ego_from_global = geometry.invert(frame.global_from_ego)
    for box in frame.boxes:
        pose = ego_from_global @ box.global_from_box()
        corners = geometry.box_corners(pose[:2, 3], (box.size_wlh[0], box.size_wlh[1], 0.0), pose_yaw(pose))
        colour = (128, 128, 128)
        if box.token in covered:
            colour = (255, 255, 255) if covered[box.token] else (255, 255, 0)
        cv2.polylines(image, [np.round(grid.pixel_from_metres(corners)).astype(np.int32)], True, colour, 1)
    return image


def pose_yaw(pose: np.ndarray) -> float:
    return geometry.yaw_from_transform(pose)


def test_keyframe_picture_shows_the_boxes_covered(keyframe, tmp_path):
    frame, _, dogm = keyframe
    image = draw_keyframe(frame, dogm, CFG.grid)
    path = tmp_path / "keyframe_dogm.png"
    cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    back = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    assert back.shape == (CFG.rows, CFG.cols, 3)
    white = np.all(back == 255, axis=-1)
    yellow = np.all(back == (255, 255, 0), axis=-1)
    assert white.sum() > 300 and yellow.sum() == 0  # every outline drawn is a covered box
    # inside each covered box there is blue (static occupied), and far away unknown dominates
    for box, c, yaw in _boxes_seen(frame, CFG.grid):
        cells = _footprint(CFG.grid, c, box.size_wlh, yaw, grow_m=0.2) & ~white
        assert (back[cells][:, 2] > 128).any(), box.token
    x, y = CFG.grid.cell_centres()
    far = np.hypot(x, y) > 45.0
    assert (back[far][:, 0] > 200).mean() > 0.5

"""The synthetic world: a real nuScenes dataroot with known truth.

One small world (2 scenes of 6 s, 360 rays per ring) is generated once per session; the same
code path as the default world, only fewer rays and shorter scenes.
"""

from __future__ import annotations

import hashlib
import json
import os

import cv2
import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import Box as DevkitBox
from nuscenes.utils.geometry_utils import points_in_box
from pyquaternion import Quaternion

from dogmflow.datasets import geometry
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.datasets.projection import project_points_to_camera
from dogmflow.datasets.synthetic import SynthConfig, generate_world
from dogmflow.datasets.synthetic.motion import Path, SpeedProfile, Trajectory, arc, straight
from dogmflow.datasets.synthetic.raycast import beam_directions, cast_rays
from dogmflow.datasets.synthetic.terrain import Terrain, ground_ranges

CFG = SynthConfig.small()
SEED = 7
#: Share of returns on agents that must land on their agent's colour (see camera_agreement).
AGENT_COLOUR_AGREEMENT = 0.9  # 0.95 measured; a camera 5 deg off gives 0.85


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("synth") / "world")
    generate_world(out, n_scenes=2, seed=SEED, cfg=CFG, workers=2)
    return out


@pytest.fixture(scope="module")
def adapter(world):
    return NuScenesAdapter(world, CFG.version)


@pytest.fixture(scope="module")
def scenes(adapter):
    return {
        name: adapter.load_scene(name) for split in adapter.splits() for name in adapter.scene_names(split)
    }


def truth(world, name):
    with open(os.path.join(world, CFG.version, "truth", f"{name}.json")) as f:
        return json.load(f)


def ground_height(doc, x, y):
    """Ground height (m) at global (x, y) of a scene, from its truth sidecar's terrain."""
    params = dict(doc["terrain"])
    ox, oy = params.pop("layout_offset")
    return Terrain(**params).height(np.asarray(x) - ox, np.asarray(y) - oy)


def tree_digest(root):
    h = hashlib.sha256()
    for d, _, files in sorted(os.walk(root)):
        for fn in sorted(files):
            path = os.path.join(d, fn)
            h.update(os.path.relpath(path, root).encode())
            with open(path, "rb") as f:
                h.update(f.read())
    return h.hexdigest()


# -- format ------------------------------------------------------------------------------------


@pytest.mark.slow
def test_official_devkit_loads_the_world(world):
    nusc = NuScenes(version=CFG.version, dataroot=world, verbose=False)
    assert len(nusc.scene) == 2
    keyframes_per_scene = (CFG.n_sweeps - 1) // CFG.keyframe_every + 1
    assert len(nusc.sample) == 2 * keyframes_per_scene
    assert {s["channel"] for s in nusc.sensor} == {
        "LIDAR_TOP",
        "CAM_FRONT",
        "CAM_FRONT_RIGHT",
        "CAM_BACK_RIGHT",
        "CAM_BACK",
        "CAM_BACK_LEFT",
        "CAM_FRONT_LEFT",
    }
    lidar = [sd for sd in nusc.sample_data if sd["channel"] == "LIDAR_TOP"]
    assert len(lidar) == 2 * CFG.n_sweeps and sum(not sd["is_key_frame"] for sd in lidar) > 0
    sample = nusc.sample[3]
    path, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    assert os.path.isfile(path) and len(boxes) == len(sample["anns"]) > 5
    path, _, K = nusc.get_sample_data(sample["data"]["CAM_FRONT"])
    assert cv2.imread(path).shape == (225, 400, 3) and K[0, 0] == pytest.approx(1266 * CFG.image_scale)
    assert nusc.map[0]["mask"].mask().max() == 255  # the drivable-area raster loads
    tables = {fn[:-5] for fn in os.listdir(os.path.join(world, CFG.version)) if fn.endswith(".json")}
    assert len(tables - {"splits"}) == 13


@pytest.mark.slow
def test_adapter_reads_it_with_no_special_case(adapter, scenes):
    assert adapter.scene_names("train") == ["scene-0001"] and adapter.scene_names("val") == ["scene-0002"]
    for scene in scenes.values():
        assert len(scene.frames) == CFG.n_sweeps
        dt = np.diff([f.timestamp_us for f in scene.frames])
        assert np.all(dt == 100_000)  # 10 Hz
        assert [i for i, f in enumerate(scene.frames) if f.is_keyframe] == list(range(0, CFG.n_sweeps, 5))
        kf = scene.keyframes[2]
        assert len(kf.cameras) == 6 and kf.boxes
        assert kf.load_lidar().points.shape[1] > 5000
        np.testing.assert_allclose(kf.sensor_origin, CFG.lidar_translation)


@pytest.mark.slow
def test_same_seed_same_bytes_other_seed_other_bytes(world, tmp_path):
    again = tmp_path / "again"
    generate_world(str(again), n_scenes=2, seed=SEED, cfg=CFG, workers=1)  # another pool size too
    assert tree_digest(str(again)) == tree_digest(world)
    other = tmp_path / "other"
    generate_world(str(other), n_scenes=1, seed=SEED + 1, cfg=CFG, workers=1)
    assert tree_digest(str(other)) != tree_digest(str(again))


# -- content -------------------------------------------------------------------------------------


@pytest.mark.slow
def test_scene_contents_cover_the_cases(world):
    for name in ("scene-0001", "scene-0002"):
        t = truth(world, name)
        keys = {a["key"]: tok for tok, a in t["agents"].items()}
        speeds = {k: np.array([s["agents"][tok]["speed"] for s in t["sweeps"]]) for k, tok in keys.items()}
        yaw_rates = {
            k: np.array([s["agents"][tok]["yaw_rate"] for s in t["sweeps"]]) for k, tok in keys.items()
        }
        assert any(k.startswith("car-parked") and np.all(v == 0) for k, v in speeds.items())
        assert np.all(speeds["car-oncoming"] > 5) and np.all(yaw_rates["car-oncoming"] == 0)  # straight
        brake = speeds["car-braking"]
        assert brake.min() == 0 and brake[0] > 5  # brakes to a stop
        assert any(k in keys for k in ("bus", "truck"))
        assert any(t["agents"][tok]["agent_class"] == "pedestrian" for tok in keys.values())
        assert any(t["agents"][tok]["agent_class"] == "cyclist" for tok in keys.values())
    # With 6 s scenes the turns fall inside the scene for the ego or the turning cars.
    turning = [
        np.abs(np.array([s["agents"][tok]["yaw_rate"] for s in truth(world, n)["sweeps"]])).max()
        for n in ("scene-0001", "scene-0002")
        for tok, a in truth(world, n)["agents"].items()
        if a["key"].startswith("car-turn")
    ]
    assert max(turning) > 0.3


@pytest.mark.slow
def test_agents_enter_and_leave_the_annotated_range(world):
    nusc = NuScenes(version=CFG.version, dataroot=world, verbose=False)
    n_keyframes = (CFG.n_sweeps - 1) // CFG.keyframe_every + 1
    per_instance = [inst["nbr_annotations"] for inst in nusc.instance]
    assert min(per_instance) < n_keyframes  # some are annotated only part of the time
    first = {
        nusc.get("sample_annotation", i["first_annotation_token"])["sample_token"] for i in nusc.instance
    }
    assert len(first) > 2  # first annotated at different keyframes: they enter


@pytest.mark.slow
def test_truth_velocity_is_the_derivative_of_truth_position(world):
    t = truth(world, "scene-0001")
    for tok in t["agents"]:
        xy = np.array([[s["agents"][tok]["x"], s["agents"][tok]["y"]] for s in t["sweeps"]])
        v = np.array([[s["agents"][tok]["vx"], s["agents"][tok]["vy"]] for s in t["sweeps"]])
        central = (xy[2:] - xy[:-2]) / (2 / CFG.sweep_hz)
        # central differences are exact up to O(dt^2) curvature/acceleration terms
        np.testing.assert_allclose(central, v[1:-1], atol=0.2)


@pytest.mark.slow
def test_devkit_box_velocity_agrees_with_truth_for_straight_constant_motion(world, adapter):
    nusc = adapter.nusc
    t = truth(world, "scene-0001")
    tok = next(k for k, a in t["agents"].items() if a["key"] == "car-oncoming")
    by_sample = {s["sample_data_token"]: s for s in t["sweeps"]}
    checked = 0
    for ann in nusc.sample_annotation:
        if ann["instance_token"] != tok or not ann["prev"] or not ann["next"]:
            continue
        sample = nusc.get("sample", ann["sample_token"])
        true_v = by_sample[sample["data"]["LIDAR_TOP"]]["agents"][tok]
        np.testing.assert_allclose(
            nusc.box_velocity(ann["token"])[:2], [true_v["vx"], true_v["vy"]], atol=1e-3
        )
        checked += 1
    assert checked >= 2


@pytest.mark.slow
def test_ego_turning_scene_turns(world):
    for name in ("scene-0001", "scene-0002"):
        t = truth(world, name)
        yaw = np.unwrap([s["ego"]["yaw"] for s in t["sweeps"]])
        if t["ego_plan"] == "straight":
            assert np.ptp(yaw) == 0
        else:
            assert np.ptp(yaw) > np.deg2rad(30)


# -- sensors -------------------------------------------------------------------------------------


def _solid_signed_distance(points_xy, solid):
    """Signed 2-D distance of points to a solid's footprint boundary (negative inside)."""
    c, s = np.cos(solid["yaw"]), np.sin(solid["yaw"])
    dx, dy = points_xy[0] - solid["center"][0], points_xy[1] - solid["center"][1]
    lx, ly = np.abs(c * dx + s * dy) - solid["length"] / 2, np.abs(-s * dx + c * dy) - solid["width"] / 2
    outside = np.hypot(np.maximum(lx, 0), np.maximum(ly, 0))
    return np.where((lx > 0) | (ly > 0), outside, np.maximum(lx, ly))


@pytest.mark.slow
def test_static_wall_points_stay_put_across_sweeps(world, scenes):
    scene = scenes["scene-0001"]
    doc = truth(world, "scene-0001")
    solids = doc["solids"]
    offsets_per_sweep = []
    for frame in scene.frames[::6]:
        sweep = frame.load_lidar()
        pts = geometry.transform_points(frame.global_from_ego, sweep.points.astype(np.float64))
        tall = pts[2] - ground_height(doc, pts[0], pts[1]) > 0.3  # the ground slopes: above it
        dist = np.stack([_solid_signed_distance(pts[:2], s) for s in solids])
        nearest = np.abs(dist).min(axis=0)
        on_wall = tall & (nearest < 0.5)
        offsets_per_sweep.append(dist[np.abs(dist).argmin(axis=0), np.arange(pts.shape[1])][on_wall])
    offsets = np.concatenate(offsets_per_sweep)
    assert len(offsets_per_sweep) >= 8 and len(offsets) > 500
    # Beams hit faces at an angle, so the footprint offset is the range noise times a cosine.
    assert abs(np.mean(offsets)) < 0.005
    assert np.std(offsets) < CFG.range_noise_m * 1.2
    assert np.percentile(np.abs(offsets), 99.9) < 5 * CFG.range_noise_m
    means = [np.mean(o) for o in offsets_per_sweep if len(o) > 30]
    assert np.ptp(means) < 0.01  # no sweep is displaced: poses, mounting and timing agree


def _devkit_box(box):
    return DevkitBox(box.center, box.size_wlh, Quaternion(box.rotation))


@pytest.mark.slow
def test_box_point_counts_match_the_truth(world, scenes):
    compared, exact = 0, 0
    for name, scene in scenes.items():
        t = truth(world, name)
        hits = {s["sample_data_token"]: s["agents"] for s in t["sweeps"]}
        for frame in scene.keyframes:
            pts = geometry.transform_points(
                frame.global_from_ego, frame.load_lidar().points.astype(np.float64)
            )
            for box in frame.boxes:
                inside = int(points_in_box(_devkit_box(box), pts).sum())
                assert inside == box.num_lidar_pts  # the tables hold the devkit's own count
                true_hits = hits[frame.token][box.instance_token]["lidar_hits"]
                assert abs(inside - true_hits) <= 3, (name, box.category, inside, true_hits)
                compared += 1
                exact += inside == true_hits
    assert compared > 100 and exact / compared > 0.97


def camera_agreement(world, scenes, project=project_points_to_camera):
    """Per camera: how many projected returns land on sky, and on their own agent's colour."""
    sky = np.array([235, 206, 150], dtype=np.float64)  # BGR of the renderer's sky
    results = {}
    for name, scene in scenes.items():
        agents = truth(world, name)["agents"]
        for frame in scene.keyframes[1::3]:
            sweep = frame.load_lidar()
            pts_global = geometry.transform_points(frame.global_from_ego, sweep.points.astype(np.float64))
            owner = np.full(pts_global.shape[1], -1)
            colours = []
            for i, box in enumerate(frame.boxes):
                owner[points_in_box(_devkit_box(box), pts_global)] = i
                colours.append(np.array(agents[box.instance_token]["color_bgr"], dtype=np.float64))
            for channel, cam in frame.cameras.items():
                uv, depth, inside = project(
                    sweep.points.astype(np.float64), frame.global_from_ego, cam, min_depth=1.0
                )
                image = cv2.cvtColor(cam.load_image(), cv2.COLOR_RGB2BGR).astype(np.float64)
                pix = image[np.floor(uv[1, inside]).astype(int), np.floor(uv[0, inside]).astype(int)]
                rec = results.setdefault(channel, {"n": 0, "sky": 0, "agent_n": 0, "agent_ok": 0})
                rec["n"] += len(pix)
                rec["sky"] += int((np.linalg.norm(pix - sky, axis=1) < 25).sum())
                own = owner[inside]
                for i in np.unique(own[own >= 0]):
                    p = pix[own == i]
                    cosine = (p @ colours[i]) / (
                        np.linalg.norm(p, axis=1) * np.linalg.norm(colours[i]) + 1e-9
                    )
                    rec["agent_n"] += len(p)
                    rec["agent_ok"] += int((cosine > 0.995).sum())
    return results


@pytest.mark.slow
def test_points_project_where_each_camera_sees_them(world, scenes):
    """LiDAR returns, projected into each camera, never land on sky and land on their agent's colour."""
    results = camera_agreement(world, scenes)
    assert set(results) == {
        "CAM_FRONT",
        "CAM_FRONT_RIGHT",
        "CAM_BACK_RIGHT",
        "CAM_BACK",
        "CAM_BACK_LEFT",
        "CAM_FRONT_LEFT",
    }
    for channel, rec in results.items():
        assert rec["n"] > 1000, channel
        assert rec["sky"] / rec["n"] < 0.01, (channel, rec)
    agent_n = sum(r["agent_n"] for r in results.values())
    agent_ok = sum(r["agent_ok"] for r in results.values())
    assert agent_n > 300 and agent_ok / agent_n > AGENT_COLOUR_AGREEMENT, (agent_ok, agent_n)


# -- motion primitives ------------------------------------------------------------------------------


def test_speed_profile_brakes_stops_and_restarts():
    sp = SpeedProfile(8.0, ((1.0, -4.0), (5.0, 2.0), (7.0, 0.0)))
    assert sp.at(0.5)[1] == pytest.approx(8.0)
    assert sp.at(3.0)[1] == 0.0 and sp.at(4.9)[1] == 0.0  # stopped at t = 3 s, stays
    assert sp.at(3.0)[0] == pytest.approx(8.0 + 8.0)  # 1 s cruise + v^2 / 2a
    assert sp.at(6.0)[1] == pytest.approx(2.0) and sp.at(8.0)[1] == pytest.approx(4.0)


def test_path_arc_ends_where_geometry_says():
    path = Path(0.0, 0.0, 0.0, (straight(10.0), arc(5.0, np.pi / 2)))
    x, y, h, _ = path.pose(10.0 + 5.0 * np.pi / 2)
    assert (x, y, h) == (pytest.approx(15.0), pytest.approx(5.0), pytest.approx(np.pi / 2))
    s = Trajectory(path, SpeedProfile(5.0)).state(2.0 + np.pi / 4)  # middle of the arc
    assert s["yaw_rate"] == pytest.approx(1.0) and s["speed"] == pytest.approx(5.0)


@pytest.mark.slow
def test_a_broken_scene_is_skipped_and_the_others_load(world, tmp_path, caplog):
    import shutil

    from dogmflow.datasets.adapter import iter_scenes

    copy = tmp_path / "world"
    shutil.copytree(world, copy)
    victim = next(
        f
        for f in NuScenesAdapter(str(copy), CFG.version).load_scene("scene-0001").frames
        if not f.is_keyframe
    )
    os.remove(victim.lidar_path)
    failures = []
    loaded = list(
        iter_scenes(
            NuScenesAdapter(str(copy), CFG.version),
            ["scene-0001", "scene-0002"],
            failures=failures,
            check_files=True,
        )
    )
    assert [s.name for s in loaded] == ["scene-0002"]
    assert [f.scene for f in failures] == ["scene-0001"] and os.path.basename(victim.lidar_path) in failures[
        0
    ].reason
    assert "scene-0001" in caplog.text


# -- the street cases and the ground --------------------------------------------------------------


@pytest.mark.slow  # ~1 s alone, more on a loaded machine (a 14,000-step march per ray)
def test_ray_ground_solves_the_terrain_exactly():
    """Closed-form ray/ground ranges agree with a fine march, on grades, crown and curb faces."""
    terrain = Terrain(grade_west=-0.03, grade_east=0.025, crown_m=0.12, curb_m=0.18)
    rng = np.random.default_rng(0)
    origin = np.array([-20.0, -1.75, float(terrain.height(-20.0, -1.75)) + 1.84])
    el = rng.uniform(-np.deg2rad(30), np.deg2rad(3), 3000)
    az = rng.uniform(0, 2 * np.pi, 3000)
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    got = ground_ranges(terrain, origin, dirs, 70.0)
    steps = np.arange(0.0, 70.0, 0.005)
    for d, r in zip(dirs[:120], got[:120]):
        p = origin[:, None] + d[:, None] * steps
        below = np.flatnonzero(p[2] <= terrain.height(p[0], p[1]))
        expected = steps[below[0]] if len(below) else np.inf
        assert r == pytest.approx(expected, abs=0.006) or (np.isinf(r) and np.isinf(expected))
    assert np.isfinite(got).mean() > 0.8
    # The curb is a face: some rays end on it, between the road's and the sidewalk's height.
    hit = origin[:, None] + dirs[np.isfinite(got)].T * got[np.isfinite(got)]
    on_kerb = np.abs(np.abs(hit[1]) - terrain.main_half_m) < 1e-6
    assert on_kerb.sum() > 0
    road = terrain.height(hit[0, on_kerb], np.sign(hit[1, on_kerb]) * (terrain.main_half_m - 1e-3))
    assert np.all(hit[2, on_kerb] >= road - 1e-6) and np.all(hit[2, on_kerb] <= road + terrain.curb_m + 1e-6)


def test_a_beam_over_a_parked_car_is_flagged_and_one_in_the_open_is_not():
    car = (0.0, -8.0, 0.9, 4.4, 1.7, 1.4, 0.0)  # cx, cy, cz, length, width, height, yaw (body)
    ped_behind = (0.0, -10.0, 1.0, 0.4, 0.4, 1.6, 0.0)
    ped_open = (12.0, -10.0, 1.0, 0.4, 0.4, 1.6, 0.0)
    boxes = np.array([ped_behind, ped_open, car])
    dirs, _ = beam_directions(np.linspace(-30.67, 10.67, 32), 2048)
    _, hits, _, over = cast_rays(np.array([0.0, 0.0, 1.84]), dirs, boxes, 70.0, Terrain().params(), 2)
    assert (hits == 0).sum() > 5 and over[hits == 0].all()  # seen, and only over the car's roof
    assert (hits == 1).sum() > 5 and not over[hits == 1].any()
    assert not over[hits == 2].any() and not over[hits < 0].any()  # flags are for agent hits only


@pytest.mark.slow
def test_ground_returns_lie_on_the_sloped_crowned_ground(world, scenes):
    doc = truth(world, "scene-0001")
    t = doc["terrain"]
    assert t["curb_m"] >= 0.15 and t["crown_m"] > 0.05 and abs(t["grade_west"] - t["grade_east"]) > 0
    frame = scenes["scene-0001"].keyframes[4]
    pts = geometry.transform_points(frame.global_from_ego, frame.load_lidar().points.astype(np.float64))
    h = ground_height(doc, pts[0], pts[1])
    ly = np.abs(pts[1] - t["layout_offset"][1])
    low = (pts[2] - h < 0.08) & (np.abs(ly - t["main_half_m"]) > 0.05)  # ground returns, off the kerb
    assert low.sum() > 3000
    assert np.percentile(np.abs(pts[2][low] - h[low]), 99) < 0.06  # 2 cm range noise, not a flat world
    assert np.ptp(h[low]) > 0.3  # the ground the sweep saw is not flat
    # the ego stands on the road: its pose's z is the ground's height there
    ego = frame.global_from_ego[:3, 3]
    assert ego[2] == pytest.approx(float(ground_height(doc, ego[0], ego[1])), abs=1e-9)


@pytest.mark.slow
def test_street_cases_are_there_and_some_are_seen_only_over_an_obstacle(world):
    for name in ("scene-0001", "scene-0002"):
        doc = truth(world, name)
        cases = {a["case"] for a in doc["agents"].values()}
        assert {
            "parked-row",
            "behind-parked-car",
            "behind-hedge",
            "behind-low-wall",
            "parked-bicycle",
        } <= cases
        assert {"hedge", "low-wall"} <= {s["kind"] for s in doc["solids"]}
        over = {
            doc["agents"][tok]["key"]
            for s in doc["sweeps"]
            for tok, st in s["agents"].items()
            if st["seen_over_obstacle"]
        }
        assert any(k.startswith("ped-behind-row") for k in over) and "car-behind-row" in over, over
        for s in doc["sweeps"]:
            for st in s["agents"].values():
                assert 0 <= st["lidar_hits_over_obstacle"] <= st["lidar_hits"]
                assert st["seen_over_obstacle"] == (st["lidar_hits_over_obstacle"] > 0)

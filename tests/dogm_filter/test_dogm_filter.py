"""The particle DOGM filter against the synthetic world's exact truth, and its invariants.

The world (2 scenes of 6 s, full 34,688-ray LiDAR) is made once: scene-0001 drives straight,
scene-0002 turns left at the crossing (seed 35). The filter runs with its defaults (1000 x 1000
cells at 0.1 m, 10^6 particles), as a user would.
"""

from __future__ import annotations

import json
import logging
import os

import cv2
import numpy as np
import pytest

from dogmflow.datasets import geometry
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.datasets.records import LidarSweep
from dogmflow.datasets.synthetic import SynthConfig, generate_world
from dogmflow.dogm_filter import particles, reference
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.filter import DogmFilter
from dogmflow.dogm_filter.kernel_params import MassUpdate, VelocityMoments
from dogmflow.dogm_filter.measurement import measurement_grid

# Every test here shares a 2-scene full-resolution world and the default filter: the slow tier.
pytestmark = pytest.mark.slow

SYNTH = SynthConfig(scene_duration_s=6.0)
SEED = 35  # scene-0001 straight, scene-0002 left turn
CFG = DogmConfig()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("dogm") / "world")
    generate_world(out, n_scenes=2, seed=SEED, cfg=SYNTH, workers=2)
    adapter = NuScenesAdapter(out, SYNTH.version)
    scenes = {n: adapter.load_scene(n) for n in ("scene-0001", "scene-0002")}
    truth = {n: json.load(open(os.path.join(out, SYNTH.version, "truth", f"{n}.json"))) for n in scenes}
    return out, scenes, truth


def footprint_mask(grid, frame, center_xy, size_wl, yaw_global, margin=0.0):
    """Cells of a global box footprint, in the frame's ego grid."""
    ego_from_global = geometry.invert(frame.global_from_ego)
    c = geometry.transform_points(ego_from_global, np.array([[center_xy[0]], [center_xy[1]], [0.0]]))[:, 0]
    yaw = yaw_global + geometry.yaw_from_transform(ego_from_global)
    corners = geometry.box_corners(c[:2], (size_wl[0] + 2 * margin, size_wl[1] + 2 * margin), yaw)
    mask = np.zeros(grid.shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(grid.pixel_from_metres(corners)).astype(np.int32), 1)
    return mask > 0


def run(scene, start, n, cfg=CFG, backend="numba"):
    flt = DogmFilter(cfg, backend=backend)
    out = [(frame, flt.process(frame)) for frame in scene.frames[start : start + n]]
    return flt, out


def agent_cells(truth, frame, dogm, grid, keep):
    """{agent key: (occupied cells mask, true ego-frame velocity)} for agents passing ``keep``."""
    sweep = next(s for s in truth["sweeps"] if s["sample_data_token"] == frame.token)
    occupied = dogm.m_occ > 0.5
    out = {}
    for tok, state in sweep["agents"].items():
        meta = truth["agents"][tok]
        if not keep(meta, state):
            continue
        w, l, _ = meta["size_wlh"]
        cells = (
            footprint_mask(grid, frame, (state["x"], state["y"]), (w, l), state["yaw"], margin=0.1) & occupied
        )
        v = geometry.rotate_vectors(
            geometry.invert(frame.global_from_ego), np.array([[state["vx"]], [state["vy"]]])
        )[:, 0]
        if cells.sum() >= 3:
            out[meta["key"]] = (cells, v)
    return out


def _last_sweeps(truth, frame, n_sweeps):
    end = next(i for i, s in enumerate(truth["sweeps"]) if s["sample_data_token"] == frame.token)
    return truth["sweeps"][max(0, end - n_sweeps + 1) : end + 1]


def speed_history(truth, frame, n_sweeps):
    """{agent key: its true speeds (m/s) over the last ``n_sweeps`` sweeps up to ``frame``}."""
    out: dict[str, list[float]] = {}
    for sweep in _last_sweeps(truth, frame, n_sweeps):
        for tok, state in sweep["agents"].items():
            out.setdefault(truth["agents"][tok]["key"], []).append(round(float(state["speed"]), 2))
    return out


def seen_in_every_sweep(truth, frame, n_sweeps):
    """Keys of the agents with at least one LiDAR hit in each of the last ``n_sweeps`` sweeps."""
    sweeps = _last_sweeps(truth, frame, n_sweeps)
    keys = [
        {truth["agents"][t]["key"] for t, st in s["agents"].items() if st["lidar_hits"] > 0} for s in sweeps
    ]
    return set.intersection(*keys)


@pytest.fixture(scope="module")
def straight_after_1s(world):
    _, scenes, truth = world
    _, out = run(scenes["scene-0001"], 0, 11)  # t = 0 .. 1.0 s
    return truth["scene-0001"], out


def test_probabilities_are_a_distribution(straight_after_1s):
    _, out = straight_after_1s
    for _, dogm in out[-3:]:
        assert dogm.P.shape == (4, CFG.rows, CFG.cols) and dogm.V.shape == (2, CFG.rows, CFG.cols)
        assert dogm.P.min() >= 0 and dogm.P.max() <= 1
        np.testing.assert_allclose(dogm.P.sum(axis=0), 1.0, atol=1e-5)
        assert np.all(dogm.V[:, dogm.m_occ < 1e-6] == 0)  # no velocity without occupied mass


def test_moving_cars_are_dynamic_with_the_true_velocity(straight_after_1s):
    truth, out = straight_after_1s
    frame, dogm = out[-1]
    moving = lambda m, s: m["agent_class"] == "vehicle" and s["speed"] > 3  # noqa: E731
    seen_from_start = agent_cells(truth, out[0][0], out[0][1], CFG.grid, moving)  # filtered for the whole 1 s
    cars = {
        k: v for k, v in agent_cells(truth, frame, dogm, CFG.grid, moving).items() if k in seen_from_start
    }
    assert len(cars) >= 2, cars.keys()
    speeds = speed_history(truth, frame, n_sweeps=6)  # the last 0.5 s of each car's true speed
    report = {}
    for key, (cells, v) in cars.items():
        dynamic = (dogm.P[2][cells] > dogm.P[1][cells]).mean()
        error = np.median(np.hypot(dogm.V[0][cells] - v[0], dogm.V[1][cells] - v[1]))
        speed = float(np.median(np.hypot(dogm.V[0][cells], dogm.V[1][cells])))
        report[key] = (round(float(dynamic), 3), round(float(error), 3), round(speed, 2), speeds[key])
    print("moving cars after 1 s (dynamic share, velocity error m/s, speed, true speeds):", report)
    for key, (dynamic, error, speed, history) in report.items():
        assert dynamic >= 0.9, (key, report)
        if max(history) - min(history) <= 0.5:  # steady: the constant-velocity model reads it
            assert error <= 0.5, (key, report)
        else:  # braking or accelerating: the estimate follows the change, with a CV model's lag
            followed = (history[0] - speed) / (history[0] - history[-1])
            assert min(history) - 0.3 <= speed <= max(history) + 0.3 and followed >= 0.25, (key, report)


def test_walls_and_parked_cars_are_static(world, straight_after_1s):
    truth, out = straight_after_1s
    frame, dogm = out[-1]
    occupied = dogm.m_occ > 0.5
    # A parked car the LiDAR sees in every sweep of the second: one hidden behind a passing truck
    # for most of it has had no evidence, and its state there is the filter's prediction only.
    seen = seen_in_every_sweep(truth, frame, n_sweeps=11)
    parked = agent_cells(
        truth, frame, dogm, CFG.grid, lambda m, s: m["key"].startswith("car-parked") and m["key"] in seen
    )
    assert parked
    for key, (cells, _) in parked.items():
        assert (dogm.P[1][cells] > dogm.P[2][cells]).mean() >= 0.95, key
    walls = np.zeros(CFG.grid.shape, bool)
    for solid in truth["solids"]:
        walls |= footprint_mask(
            CFG.grid, frame, solid["center"], (solid["width"], solid["length"]), solid["yaw"], margin=0.1
        )
    cells = walls & occupied
    assert cells.sum() > 500
    assert (dogm.P[1][cells] > dogm.P[2][cells]).mean() >= 0.95


def test_cells_behind_a_wall_are_unknown(straight_after_1s):
    truth, out = straight_after_1s
    frame, dogm = out[-1]
    inside = np.zeros(CFG.grid.shape, bool)
    for solid in truth["solids"]:
        if min(solid["length"], solid["width"]) > 4:  # buildings: 1 m inside the face is hidden
            inside |= footprint_mask(
                CFG.grid, frame, solid["center"], (solid["width"] - 2, solid["length"] - 2), solid["yaw"]
            )
    assert inside.sum() > 10_000
    assert (dogm.P[3][inside] > 0.9).mean() >= 0.95


def test_pedestrians_and_cyclists_show_up_dynamic(world):
    _, scenes, truth = world
    shares = {}
    for name in ("scene-0001", "scene-0002"):
        _, out = run(scenes[name], 20, 11)
        frame, dogm = out[-1]
        vulnerable = agent_cells(
            truth[name],
            frame,
            dogm,
            CFG.grid,
            lambda m, s: m["agent_class"] in ("pedestrian", "cyclist") and s["speed"] > 0.9,
        )
        for key, (cells, _) in vulnerable.items():
            shares[f"{name}/{key}"] = round(float((dogm.P[2][cells] > dogm.P[1][cells]).mean()), 2)
    print("dynamic share of moving pedestrians and cyclists:", shares)
    assert len(shares) >= 4
    assert min(shares.values()) >= 0.5 and np.median(list(shares.values())) >= 0.9


def test_a_turning_ego_leaves_walls_static(world):
    _, scenes, truth = world
    t = truth["scene-0002"]
    yaw = np.unwrap([s["ego"]["yaw"] for s in t["sweeps"]])
    turning = np.flatnonzero(np.abs(np.gradient(yaw)) > 0.01)
    assert t["ego_plan"] == "left" and len(turning) > 5
    start = max(0, turning[0] - 10)
    _, out = run(scenes["scene-0002"], start, turning[-1] - start + 1)
    turned = abs(yaw[turning[-1]] - yaw[start])
    assert turned > np.deg2rad(45)
    for frame, dogm in out[10::5]:
        walls = np.zeros(CFG.grid.shape, bool)
        for solid in t["solids"]:
            walls |= footprint_mask(
                CFG.grid, frame, solid["center"], (solid["width"], solid["length"]), solid["yaw"], margin=0.1
            )
        cells = walls & (dogm.m_occ > 0.5)
        assert cells.sum() > 300
        assert (dogm.P[1][cells] > dogm.P[2][cells]).mean() >= 0.95


# -- implementation ----------------------------------------------------------------------------------

SMALL = DogmConfig(rows=200, cols=200, resolution=0.25, n_particles=40_000, n_births=4_000)


def test_numba_and_numpy_agree_with_the_same_draws(world):
    _, scenes, _ = world
    frames = scenes["scene-0001"].frames[:6]
    _, a = run(scenes["scene-0001"], 0, 6, SMALL, "numba")
    _, b = run(scenes["scene-0001"], 0, 6, SMALL, "numpy")
    for (_, da), (_, db) in zip(a, b):
        np.testing.assert_allclose(da.P, db.P, atol=1e-5)
        np.testing.assert_allclose(da.m_occ, db.m_occ, atol=1e-5)
        np.testing.assert_allclose(da.V, db.V, atol=1e-4)
        np.testing.assert_allclose(da.V_cov, db.V_cov, atol=1e-3)
    assert len(frames) == 6 and (a[-1][1].P[2] > 0.5).any()  # something moved


def test_same_seed_same_bits_other_seed_other_bits(world):
    _, scenes, _ = world
    _, a = run(scenes["scene-0001"], 0, 4, SMALL)
    _, b = run(scenes["scene-0001"], 0, 4, SMALL)
    _, c = run(scenes["scene-0001"], 0, 4, DogmConfig(**{**SMALL.to_dict(), "seed": 1}))
    assert np.array_equal(a[-1][1].P, b[-1][1].P) and np.array_equal(a[-1][1].V, b[-1][1].V)
    assert not np.array_equal(a[-1][1].P, c[-1][1].P)


def test_empty_sweep_keeps_the_prediction_and_drifts_to_unknown(world):
    _, scenes, _ = world
    frames = scenes["scene-0001"].frames
    flt, out = run(scenes["scene-0001"], 0, 5, SMALL)
    before = out[-1][1]
    empty = LidarSweep(
        points=np.zeros((3, 0), np.float32), intensity=np.zeros(0, np.float32), origin=frames[5].sensor_origin
    )
    after = flt.process(frames[5], empty)
    assert not after.reset
    assert after.m_occ.sum() > 0.5 * before.m_occ.sum()  # occupancy is carried by the prediction
    seen_free = before.P[0] > 0.5
    assert (after.P[0][seen_free] < before.P[0][seen_free]).mean() > 0.9  # free mass decays ...
    assert after.P[3][seen_free].mean() > before.P[3][seen_free].mean()  # ... toward unknown


@pytest.mark.parametrize("k", [particles, reference], ids=["numba", "numpy"])
def test_free_memory_lasts_only_while_the_sweep_sees_free(k):
    """Four cells remembered free (0.95), no particles. Seen free again: they stay free. Not
    seen at all, or seen only by an occupied Gaussian's tail (z_occ 0.12: a car's face in the
    neighbouring cell): under 0.5 after one 0.1 s sweep, since a vehicle may have driven onto
    that road and hidden it with its own body. A strong hit: occupied."""
    cfg, dt = DogmConfig(), 0.1
    z_occ = np.array([1e-5, 1e-5, 0.12, 0.9], np.float32)
    z_free = np.array([0.7, 1e-5, 1e-5, 1e-5], np.float32)
    starts, order = np.zeros(5, np.int64), np.zeros(0, np.int64)
    empty = np.zeros(0, np.float32)
    P, *_ = k.update_cells(
        starts,
        order,
        np.zeros(0),
        empty,
        empty,
        np.zeros(0, np.uint8),
        np.full(4, 0.95, np.float32),
        z_occ,
        z_free,
        MassUpdate.of(cfg, dt),
        VelocityMoments.of(cfg),
    )
    m_free, m_occ = P[0], P[1]
    assert m_free[0] > 0.95  # seen free again
    assert m_free[1] < 0.5 and m_free[2] < 0.5  # hidden, or a face's tail: no longer free
    assert m_occ[3] > 0.8 and m_free[3] < 0.1
    assert np.all(m_occ + m_free <= 1 + 1e-6)


def test_the_filter_keeps_the_past_ego_frames_a_turning_ego_saw():
    """The frames behind the grid-edge rule (states.four_states' past_from_now): after each
    sweep of an ego that drives and turns, entry k is ego_now_from_ego_(now - 1 - k), the last
    velocity_min_age + 1 of them; a reset forgets them."""
    cfg = DogmConfig(rows=40, cols=40, resolution=0.5, n_particles=2_000, n_births=200)
    flt = DogmFilter(cfg)
    z = np.full((40, 40), 1e-5, np.float32)
    poses = [geometry.transform_from_yaw(0.05 * k, (0.8 * k, 0.05 * k * k, 0.0)) for k in range(6)]
    for k, pose in enumerate(poses):
        flt.update(z, z, pose, 100_000 * k)
        want = [geometry.se2_from_transform(geometry.invert(pose) @ poses[j]) for j in range(k - 1, -1, -1)][
            : cfg.velocity_min_age + 1
        ]
        assert len(flt._now_from_past) == len(want)
        for got, expected in zip(flt._now_from_past, want):
            np.testing.assert_allclose(got, expected, atol=1e-9)
    flt.update(z, z, poses[-1], 0)  # time going back: a reset
    assert flt._now_from_past == []


def test_a_top_surface_sliding_with_the_ego_reads_static_occupied():
    """A ring crossing a roof lands at a range fixed by the sensor's height: a band that stays in
    the same ego-frame cells while the ego drives at 8 m/s. Tracked, it reads as moving at the
    ego's speed (the particles that ride along with the sensor win). Given as top-surface mass
    (Measurement.top_surface, top_occ), it is shown as static occupied mass and holds no particle."""
    cfg = DogmConfig(rows=80, cols=80, resolution=0.25, n_particles=20_000, n_births=2_000)
    band = np.zeros(cfg.grid.shape, bool)
    band[22:24, 30:50] = True  # 0.5 x 5 m, 4.5 m ahead, across the direction of travel
    nothing = np.full(cfg.grid.shape, 1e-5, np.float32)
    tracked = np.where(band, 0.9, 1e-5).astype(np.float32)
    top, top_occ = np.flatnonzero(band), np.full(band.sum(), 0.9, np.float32)
    poses = [geometry.transform_from_yaw(0.0, (0.8 * k, 0.0, 0.0)) for k in range(12)]
    for shown in (False, True):
        flt = DogmFilter(cfg)
        for k, pose in enumerate(poses):
            if shown:
                dogm = flt.update(nothing, nothing, pose, 100_000 * k, top, top_occ)
            else:
                dogm = flt.update(tracked, nothing, pose, 100_000 * k)
        if not shown:
            moving_v = np.average(dogm.V[0][band], weights=dogm.P[2][band])  # V is the dynamic mass's
            assert dogm.P[2][band].mean() > 0.3 and abs(moving_v - 8.0) < 0.5
            continue
        assert dogm.P[1][band].min() > 0.85 and dogm.P[2][band].max() < 0.01
        assert np.all(dogm.V[:, band] == 0.0) and dogm.m_occ[band].min() > 0.85
        np.testing.assert_allclose(dogm.P.sum(axis=0), 1.0, atol=1e-5)
        r, c, inside = cfg.grid.cell_index(flt.px, flt.py)
        in_band = np.zeros_like(inside)
        in_band[inside] = band[r[inside], c[inside]]
        assert flt.w[in_band].sum() < 1e-3 * band.sum()  # tracked, each cell holds ~0.96
    t_next = 100_000 * len(poses)
    with pytest.raises(ValueError, match="top_surface cells"):
        flt.update(
            nothing, nothing, poses[-1], t_next, np.array([cfg.rows * cfg.cols]), np.ones(1, np.float32)
        )
    with pytest.raises(ValueError, match="top_occ"):
        flt.update(nothing, nothing, poses[-1], t_next, top)


def test_time_going_back_or_a_pose_jump_resets_with_a_warning(world, caplog):
    _, scenes, _ = world
    frames = scenes["scene-0001"].frames
    flt = DogmFilter(SMALL)
    flt.process(frames[0])
    assert not flt.process(frames[1]).reset
    with caplog.at_level(logging.WARNING):
        z_occ, z_free, *_ = measurement_grid(frames[2].load_lidar(), SMALL)
        assert flt.update(z_occ, z_free, frames[2].global_from_ego, frames[1].timestamp_us).reset
        jumped = frames[3].global_from_ego.copy()
        jumped[0, 3] += 50.0
        assert flt.update(z_occ, z_free, jumped, frames[3].timestamp_us).reset
    assert "time step" in caplog.text and "the ego pose jumps" in caplog.text


def test_nan_points_are_dropped_and_counted(world, tmp_path):
    _, scenes, _ = world
    frame = scenes["scene-0001"].frames[0]
    raw = np.fromfile(frame.lidar_path, dtype=np.float32).reshape(-1, 5)
    raw[:7, 0] = np.nan
    raw[7:9, 2] = np.inf
    path = tmp_path / "bad.pcd.bin"
    raw.tofile(path)
    import dataclasses

    bad = dataclasses.replace(frame, lidar_path=str(path))
    sweep = bad.load_lidar()
    assert sweep.n_dropped == 9 and sweep.points.shape[1] == raw.shape[0] - 9
    dogm = DogmFilter(SMALL).process(bad, sweep)
    assert np.isfinite(dogm.P).all() and np.isfinite(dogm.V).all()
    # The same as the sweep without those 9 points: nothing else was disturbed.
    clean = np.fromfile(frame.lidar_path, dtype=np.float32).reshape(-1, 5)[9:]
    clean_path = tmp_path / "clean.pcd.bin"
    clean.tofile(clean_path)
    reference = DogmFilter(SMALL).process(dataclasses.replace(frame, lidar_path=str(clean_path)))
    assert np.array_equal(dogm.P, reference.P) and np.array_equal(dogm.V, reference.V)


def test_real_nuscenes_sweep_boxes_occupied_free_space_up_to_them(realdata_dir):
    root = realdata_dir / "nuscenes-scene0061-kf0"
    frame = NuScenesAdapter(str(root), "v1.0-derived").load_scene("scene-0061").frames[0]
    dogm = DogmFilter(CFG).process(frame)
    ego_from_global = geometry.invert(frame.global_from_ego)
    checked = 0
    for box in frame.boxes:
        center = geometry.transform_points(ego_from_global, box.center.reshape(3, 1))[:, 0]
        if box.num_lidar_pts < 20 or np.hypot(*center[:2]) > 40:
            continue
        cells = footprint_mask(CFG.grid, frame, box.center[:2], box.size_wlh[:2], box.yaw, margin=0.1)
        occupied = dogm.P[1] + dogm.P[2]
        assert occupied[cells].max() > 0.5, box.category
        # free space from the sensor (outside the ego's own body) up to 0.5 m before the box
        origin = frame.sensor_origin[:2]
        direction = center[:2] - origin
        length = np.linalg.norm(direction)
        ts = np.linspace(0, 1, 400)
        r, c, inside = CFG.grid.cell_index(origin[0] + ts * direction[0], origin[1] + ts * direction[1])
        enters = ts[np.argmax(cells[r, c])]  # where the ray reaches the box footprint
        path = inside & (ts * length > 3.5) & (ts * length < enters * length - 0.5)
        assert path.sum() > 10
        assert (dogm.P[0][r[path], c[path]] > 0.5).mean() >= 0.8, box.category
        checked += 1
    assert checked >= 2
    assert np.isfinite(dogm.P).all()


def test_a_grid_or_population_beyond_int32_is_refused():
    """The kernels index cells and particles in int32: a config past 2^31 of either is refused
    when the filter is built, before any memory is taken, with a message naming both counts."""
    with pytest.raises(ValueError, match="50000 x 50000 cells"):
        DogmFilter(DogmConfig(rows=50_000, cols=50_000))
    with pytest.raises(ValueError, match="2147483647 \\+ 100000 particles"):
        DogmFilter(DogmConfig(n_particles=2**31 - 1))

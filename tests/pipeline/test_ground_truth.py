"""Ground truth from boxes: rasters in a target frame, backward flow, the DOGM correction."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest
import shapely
from helpers import ARTIFACTS
from shapely.geometry import Polygon

from dogmflow.datasets import geometry
from dogmflow.datasets.categories import AgentClass
from dogmflow.datasets.flow import backward_warp
from dogmflow.datasets.grid import SAMPLE_GRID, GridSpec
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.datasets.records import Box
from dogmflow.datasets.synthetic import SynthConfig, generate_world
from dogmflow.pipeline.labels.ground_truth import backward_flow, correct_dogm, flow_defined, rasterise_agents


def iou(a, b):
    a, b = a.astype(bool), b.astype(bool)
    return (a & b).sum() / max((a | b).sum(), 1)


def test_zero_flow_is_identity_and_a_cell_shift_moves_exactly():
    grid = GridSpec(20, 30, 0.25)
    rng = np.random.default_rng(0)
    previous = rng.random(grid.shape).astype(np.float32)
    np.testing.assert_array_equal(
        backward_warp(previous, np.zeros((2,) + grid.shape, np.float32), grid), previous
    )
    one_hot = np.zeros(grid.shape, np.float32)
    one_hot[10, 12] = 1.0
    flow = np.zeros((2,) + grid.shape, np.float32)
    flow[0] = 2 * grid.resolution  # every cell's occupancy came from 2 cells ahead (+x = up)
    flow[1] = -grid.resolution  # ... and one cell to the right (-y)
    warped = backward_warp(one_hot, flow, grid)
    assert warped[12, 11] == pytest.approx(1.0) and warped.sum() == pytest.approx(1.0)


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("gt") / "world")
    generate_world(
        out, n_scenes=1, seed=35, cfg=SynthConfig.small(scene_duration_s=12.0), workers=1
    )  # long enough to turn
    return NuScenesAdapter(out, "v1.0-synthetic").load_scene("scene-0001")


def _inside_grid(box, target, grid):
    pose = geometry.se2_from_transform(target @ box.global_from_box())
    corners = geometry.box_corners(pose[:2, 2], box.size_wlh, float(np.arctan2(pose[1, 0], pose[0, 0])))
    return bool(grid.cell_index(corners[0], corners[1])[2].all())


@pytest.mark.slow
def test_warping_the_vehicle_grid_with_backward_flow_reproduces_the_next(synth):
    """Per moving car: IoU of the warped tau-1 raster and the tau raster, on the car's cells at tau.

    A backward warp pulls: cells a car has left have no flow and keep their old value (the
    paper's W^veh "retains occupancy from previous timesteps", which W^veh P^veh removes), so
    those stale cells are left out; the test asks whether every cell of the car at tau pulls
    its occupancy from the car at tau - 1. Cars cut by the 60 m crop at either time are skipped.
    """
    scores = {"rigid": [], "centroid": []}
    turning = {"rigid": [], "centroid": []}
    for before, now in zip(synth.keyframes[:-1], synth.keyframes[1:]):
        target = geometry.invert(now.global_from_ego)
        previous_by_token = {b.instance_token: b for b in before.boxes}
        for box in now.boxes:
            prev = previous_by_token.get(box.instance_token)
            if prev is None or box.agent_class != AgentClass.VEHICLE or box.speed < 1.0:
                continue
            if not (_inside_grid(box, target, SAMPLE_GRID) and _inside_grid(prev, target, SAMPLE_GRID)):
                continue
            previous = rasterise_agents([prev], target, SAMPLE_GRID).vehicle.astype(np.float32)
            truth = rasterise_agents([box], target, SAMPLE_GRID).vehicle.astype(bool)
            turned = abs(np.angle(np.exp(1j * (box.yaw - prev.yaw)))) > 0.1
            for mode in scores:
                flow = backward_flow([box], [prev], target, SAMPLE_GRID, mode=mode)
                score = iou((backward_warp(previous, flow, SAMPLE_GRID) > 0.5) & truth, truth)
                scores[mode].append(score)
                if turned:
                    turning[mode].append(score)
    report = {m: (round(float(np.mean(v)), 3), round(float(np.min(v)), 3)) for m, v in scores.items()}
    report_turning = {m: round(float(np.mean(v)), 3) for m, v in turning.items() if v}
    print(
        "warp IoU (mean, min) over",
        len(scores["rigid"]),
        "car steps:",
        report,
        "turning cars:",
        report_turning,
    )
    assert len(scores["rigid"]) >= 10 and len(turning["rigid"]) >= 1
    assert np.mean(scores["rigid"]) >= 0.9 and np.min(scores["rigid"]) >= 0.85
    assert np.mean(turning["centroid"]) < np.mean(turning["rigid"])  # the centroid flow misses the rotation


@pytest.mark.slow
def test_flow_is_zero_off_agents_and_static_agents_do_not_flow(synth):
    before, now = synth.keyframes[3], synth.keyframes[4]
    target = geometry.invert(now.global_from_ego)
    flow = backward_flow(now.boxes, before.boxes, target, SAMPLE_GRID, mode="rigid")
    rasters = rasterise_agents(now.boxes, target, SAMPLE_GRID)
    assert np.all(flow[:, rasters.vehicle == 0] == 0)
    parked = [b for b in now.boxes if b.agent_class == AgentClass.VEHICLE and b.speed < 0.05]
    assert parked
    still = rasterise_agents(parked, target, SAMPLE_GRID).vehicle.astype(bool)
    assert np.abs(flow[:, still]).max() < 1e-3  # a parked car's cells came from where they are


def _car(instance: str, x: float, y: float) -> Box:
    return Box(
        token=f"{instance}@{x}",
        instance_token=instance,
        category="vehicle.car",
        agent_class=AgentClass.VEHICLE,
        center=np.array([x, y, 0.0]),
        size_wlh=np.array([2.0, 4.0, 1.5]),
        rotation=np.array([1.0, 0.0, 0.0, 0.0]),
        velocity=np.array([4.0, 0.0]),
    )


def test_flow_is_defined_only_on_agents_seen_at_both_steps():
    """A car tracked from tau - 1 has its backward flow defined; one that first appears at tau has
    no origin: its cells carry flow 0 and are no target."""
    tracked_before, tracked_now, newcomer = _car("a", 8.0, 0.0), _car("a", 10.0, 0.0), _car("b", -10.0, 5.0)
    target = np.eye(4)  # the grid is drawn in the global frame here
    flow = backward_flow([tracked_now, newcomer], [tracked_before], target, SAMPLE_GRID)
    defined = flow_defined([tracked_now, newcomer], [tracked_before], target, SAMPLE_GRID)
    cars = rasterise_agents([tracked_now, newcomer], target, SAMPLE_GRID).vehicle.astype(bool)
    only_tracked = rasterise_agents([tracked_now], target, SAMPLE_GRID).vehicle.astype(bool)
    assert defined.dtype == np.uint8 and only_tracked.sum() > 0
    np.testing.assert_array_equal(defined.astype(bool), only_tracked)
    np.testing.assert_allclose(flow[0][only_tracked], -2.0)  # it came from 2 m behind (-x)
    assert np.all(flow[:, cars & ~only_tracked] == 0)  # the newcomer: flow 0, and not defined


def test_correct_dogm_moves_occupied_mass_by_box_and_keeps_a_distribution():
    rng = np.random.default_rng(1)
    raw = rng.random((4, 10, 10)).astype(np.float32)
    P = raw / raw.sum(axis=0)
    original = P.copy()
    moving = np.zeros((10, 10), bool)
    moving[2:4, 2:5] = True
    still = np.zeros((10, 10), bool)
    still[6:8, 6:9] = True
    out = correct_dogm(P, moving, still)
    np.testing.assert_array_equal(P, original)  # the input is never touched
    np.testing.assert_allclose(out.sum(axis=0), 1.0, atol=1e-6)
    assert np.all(out[1][moving] == 0) and np.allclose(out[2][moving], P[1][moving] + P[2][moving])
    assert np.all(out[2][still] == 0) and np.allclose(out[1][still], P[1][still] + P[2][still])
    outside = ~(moving | still)
    np.testing.assert_array_equal(out[:, outside], P[:, outside])


def test_real_nuscenes_vehicle_raster_matches_the_box_footprints(realdata_dir):
    root = realdata_dir / "nuscenes-scene0061-kf0"
    frame = NuScenesAdapter(str(root), "v1.0-derived").load_scene("scene-0061").frames[0]
    grid = GridSpec(400, 400, 0.2)  # 80 x 80 m
    target = geometry.invert(frame.global_from_ego)
    ego = geometry.box_corners((1.1, 0.0), (1.73, 4.08, 1.56), 0.0)  # Renault Zoe about its rear axle
    rasters = rasterise_agents(frame.boxes, target, grid, ego_footprints=[ego])
    x, y = grid.cell_centres()
    vehicles = [b for b in frame.boxes if b.agent_class == AgentClass.VEHICLE]
    assert len(vehicles) >= 10
    expected = np.zeros(grid.shape, bool)  # cell centres inside a vehicle footprint, by shapely
    for box in vehicles:
        pose = geometry.se2_from_transform(target @ box.global_from_box())
        corners = geometry.box_corners(pose[:2, 2], box.size_wlh, float(np.arctan2(pose[1, 0], pose[0, 0])))
        expected |= shapely.contains_xy(Polygon(corners.T), x, y)
    assert expected.sum() > 1000
    assert iou(rasters.vehicle, expected) >= 0.95
    # the ego is not in it
    r, c, ok = grid.cell_index(*geometry.box_corners((1.1, 0.0), (1.5, 3.8, 1.5), 0.0).mean(axis=1))
    assert rasters.vehicle[r, c] == 0 and rasters.instance[r, c] == 0
    # a picture: raster in white, footprint outlines in orange, the ego in cyan
    picture = cv2.cvtColor(rasters.vehicle * 200, cv2.COLOR_GRAY2BGR)
    picture[rasters.pedestrian.astype(bool)] = (80, 80, 255)
    for box in frame.boxes:
        pose = geometry.se2_from_transform(target @ box.global_from_box())
        corners = geometry.box_corners(pose[:2, 2], box.size_wlh, float(np.arctan2(pose[1, 0], pose[0, 0])))
        cv2.polylines(
            picture, [np.round(grid.pixel_from_metres(corners)).astype(np.int32)], True, (0, 160, 255), 1
        )
    cv2.polylines(picture, [np.round(grid.pixel_from_metres(ego)).astype(np.int32)], True, (255, 255, 0), 1)
    os.makedirs(ARTIFACTS, exist_ok=True)
    cv2.imwrite(str(ARTIFACTS / "gt_vehicle_raster_real.png"), picture)

"""Allo-centric resampling onto the 60 m sample crop: walls stay put, the ego moves, x is up."""

from __future__ import annotations

import numpy as np
import pytest

from dogmflow.datasets import geometry
from dogmflow.datasets.grid import DOGM_GRID, SAMPLE_GRID
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.pipeline.labels.allocentric import resample_labels, resample_probabilities, resample_vectors
from dogmflow.pipeline.labels.ground_truth import polygon_cells


def iou(a, b):
    a, b = a.astype(bool), b.astype(bool)
    return (a & b).sum() / max((a | b).sum(), 1)


@pytest.fixture(scope="module")
def world(small_world):
    import json
    import os

    out = str(small_world)
    scene = NuScenesAdapter(out, "v1.0-synthetic").load_scene("scene-0001")
    truth = json.load(open(os.path.join(out, "v1.0-synthetic", "truth", "scene-0001.json")))
    return scene, truth


def solid_raster(solid, ego_from_global, grid):
    corners = geometry.box_corners(solid["center"], (solid["width"], solid["length"]), solid["yaw"])
    corners = geometry.transform_points(ego_from_global, np.vstack([corners, np.zeros((1, 4))]))[:2]
    mask = np.zeros(grid.shape, np.float32)
    mask[polygon_cells(corners, grid)] = 1.0
    return mask


@pytest.mark.slow
def test_a_static_wall_occupies_the_same_cells_in_all_8_frames(world):
    scene, truth = world
    keyframes = scene.keyframes[2:10]  # t-1.0 .. t+2.5 around keyframe 4 (t)
    t = keyframes[2]
    t_from_global = geometry.invert(t.global_from_ego)
    near = [
        s
        for s in truth["solids"]
        if np.hypot(
            *(
                geometry.transform_points(
                    t_from_global, np.array([[s["center"][0]], [s["center"][1]], [0.0]])
                )[:2, 0]
            )
        )
        < 28
    ]
    assert near
    expected = sum(solid_raster(s, t_from_global, SAMPLE_GRID) for s in near) > 0
    frames = []
    for kf in keyframes:
        tau_from_global = geometry.invert(kf.global_from_ego)
        source = (sum(solid_raster(s, tau_from_global, DOGM_GRID) for s in near) > 0).astype(np.float32)
        t_from_tau = t_from_global @ kf.global_from_ego
        frames.append(resample_probabilities(source[None], t_from_tau, DOGM_GRID, SAMPLE_GRID)[0] > 0.5)
        nearest = resample_labels(source.astype(np.uint8), t_from_tau, DOGM_GRID, SAMPLE_GRID)
        assert iou(nearest, expected) >= 0.9
    for grid_tau in frames:
        # same cells in all 8 frames (up to the parts outside one frame's 100 m grid)
        assert iou(grid_tau, expected) >= 0.93
        assert iou(grid_tau, frames[2]) >= 0.93


@pytest.mark.slow
def test_the_ego_moves_across_the_grid_as_its_pose_says(world):
    scene, _ = world
    keyframes = scene.keyframes[2:10]
    t = keyframes[2]
    t_from_global = geometry.invert(t.global_from_ego)
    for kf in keyframes:
        ego = np.zeros(DOGM_GRID.shape, np.float32)
        ego[polygon_cells(geometry.box_corners((1.2, 0.0), (1.9, 4.6, 1.6), 0.0), DOGM_GRID)] = 1.0
        t_from_tau = t_from_global @ kf.global_from_ego
        moved = resample_probabilities(ego[None], t_from_tau, DOGM_GRID, SAMPLE_GRID)[0]
        r, c = np.nonzero(moved > 0.5)
        x, y = SAMPLE_GRID.metres_from_cell(r.mean(), c.mean())
        expected = geometry.transform_points(t_from_tau, np.array([[1.2], [0.0], [0.0]]))[:2, 0]
        assert np.hypot(x - expected[0], y - expected[1]) < SAMPLE_GRID.resolution


def test_the_crop_is_centred_on_ego_t_with_x_up():
    source = np.zeros((1,) + DOGM_GRID.shape, np.float32)
    r, c, _ = DOGM_GRID.cell_index(np.array([10.0, 0.0]), np.array([0.0, 5.0]))  # 10 m ahead, 5 m left
    source[0, r, c] = 1.0
    out = resample_probabilities(source, np.eye(4), DOGM_GRID, SAMPLE_GRID)[0]
    assert out.sum() == pytest.approx(2 * (0.1 / 0.25) ** 2, rel=1e-4)  # area-conserving: two 0.1 m cells
    rr, cc, _ = SAMPLE_GRID.cell_index(np.array([10.0, 0.0]), np.array([0.0, 5.0]))
    assert out[rr[0], cc[0]] > 0 and out[rr[1], cc[1]] > 0
    assert rr[0] < 120 and cc[1] < 120  # ahead is up, left is left


def test_probabilities_sum_to_one_and_outside_is_unknown_and_vectors_rotate():
    rng = np.random.default_rng(0)
    raw = rng.random((4,) + DOGM_GRID.shape).astype(np.float32)
    P = raw / raw.sum(axis=0)
    t_from_tau = geometry.transform_from_yaw(
        0.6, (-40.0, 25.0, 0.0)
    )  # far: part of the crop is off the source grid
    out = resample_probabilities(P, t_from_tau, DOGM_GRID, SAMPLE_GRID, fill=(0.0, 0.0, 0.0, 1.0))
    np.testing.assert_allclose(out.sum(axis=0), 1.0, atol=1e-5)
    assert (out[3] > 0.999).sum() > 1000  # outside what the sensor grid covered: unknown
    V = np.zeros((2,) + DOGM_GRID.shape, np.float32)
    V[0] = 8.0
    moved = resample_vectors(V, geometry.transform_from_yaw(0.6, (5.0, 0.0, 0.0)), DOGM_GRID, SAMPLE_GRID)
    centre = moved[:, 120, 120]
    np.testing.assert_allclose(centre, [8 * np.cos(0.6), 8 * np.sin(0.6)], atol=1e-4)


def test_velocity_is_mass_weighted_on_a_half_occupied_cell():
    """A 0.2 m cell over four 0.1 m cells, two of them occupied at 2 m/s and two empty (V = 0,
    no mass): the coarse cell moves at 2 m/s, not at the area mean of 1 m/s."""
    from dogmflow.datasets.grid import GridSpec

    fine, coarse = GridSpec(4, 4, 0.1), GridSpec(2, 2, 0.2)
    V = np.zeros((2, 4, 4), np.float32)
    mass = np.zeros((4, 4), np.float32)
    V[0, 0:2, 0] = 2.0  # the left column of the top-left coarse cell: occupied, vx = 2 m/s
    mass[0:2, 0] = 0.8
    V[1, 2:4, 2:4] = -1.0  # the bottom-right coarse cell: fully occupied, vy = -1 m/s
    mass[2:4, 2:4] = 0.5
    out = resample_vectors(V, np.eye(4), fine, coarse, mass=mass)
    np.testing.assert_allclose(out[0], [[2.0, 0.0], [0.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(out[1], [[0.0, 0.0], [0.0, -1.0]], atol=1e-6)
    given = resample_probabilities(mass[None], np.eye(4), fine, coarse)[0]  # the same mass, resampled once
    again = resample_vectors(V, np.eye(4), fine, coarse, mass=mass, target_mass=given)
    np.testing.assert_allclose(again, out)
    plain = resample_vectors(V, np.eye(4), fine, coarse)
    assert plain[0, 0, 0] == pytest.approx(1.0)  # the area mean halves the speed at the edge

"""Transforms and the grid spec: round trips both ways and known answers."""

import numpy as np
import pytest
from pyquaternion import Quaternion

from dogmflow.datasets import geometry
from dogmflow.datasets.grid import DOGM_GRID, SAMPLE_GRID, GridSpec


def random_transform(rng):
    q = Quaternion(rng.normal(size=4)).normalised
    return geometry.transform_from_quaternion(q.elements, rng.normal(size=3) * 10)


def test_invert_and_compose_round_trip():
    rng = np.random.default_rng(0)
    a_from_b, b_from_c = random_transform(rng), random_transform(rng)
    pts_c = rng.normal(size=(3, 50))
    a_from_c = a_from_b @ b_from_c
    np.testing.assert_allclose(geometry.invert(a_from_b) @ a_from_b, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(
        geometry.transform_points(a_from_c, pts_c),
        geometry.transform_points(a_from_b, geometry.transform_points(b_from_c, pts_c)),
        atol=1e-9,
    )
    back = geometry.transform_points(geometry.invert(a_from_c), geometry.transform_points(a_from_c, pts_c))
    np.testing.assert_allclose(back, pts_c, atol=1e-9)


def test_yaw_quaternion_known_answers():
    q = geometry.quaternion_from_yaw(np.pi / 2)
    t = geometry.transform_from_quaternion(q, (1.0, 2.0, 3.0))
    # +x of the box points to +y of the parent after a 90 degree yaw.
    np.testing.assert_allclose(
        geometry.transform_points(t, np.array([[1.0], [0], [0]]))[:, 0], [1, 3, 3], atol=1e-12
    )
    assert geometry.yaw_from_quaternion(q) == pytest.approx(np.pi / 2)
    assert geometry.yaw_from_transform(geometry.transform_from_yaw(-2.5, (0, 0))) == pytest.approx(-2.5)
    rot = geometry.transform_from_yaw(0.7, (0, 0, 0))
    np.testing.assert_allclose(
        geometry.quaternion_from_rotation(rot), geometry.quaternion_from_yaw(0.7), atol=1e-12
    )


def test_rotate_vectors_ignores_translation():
    t = geometry.transform_from_yaw(np.pi, (100.0, -5.0, 2.0))
    np.testing.assert_allclose(
        geometry.rotate_vectors(t, np.array([[8.0], [0.0]]))[:, 0], [-8.0, 0.0], atol=1e-12
    )


def test_box_corners_counter_clockwise_from_front_left():
    c = geometry.box_corners((0.0, 0.0), (2.0, 4.0, 1.5), 0.0)
    np.testing.assert_allclose(c, [[2, -2, -2, 2], [1, 1, -1, -1]])
    area2 = np.sum(c[0] * np.roll(c[1], -1) - np.roll(c[0], -1) * c[1])
    assert area2 > 0  # positive shoelace = counter-clockwise


def test_bad_shapes_are_refused_with_a_message():
    with pytest.raises(ValueError, match="4x4"):
        geometry.invert(np.eye(3))
    with pytest.raises(ValueError, match="<3, n>"):
        geometry.transform_points(np.eye(4), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="resolution"):
        GridSpec(10, 10, 0.0)


def test_grid_axes_follow_design():
    g = GridSpec(rows=4, cols=6, resolution=0.5)
    x, y = g.metres_from_cell(0, 0)  # row 0 farthest ahead, column 0 farthest left
    assert (x, y) == (pytest.approx(0.75), pytest.approx(1.25))
    x, y = g.metres_from_cell(3, 5)
    assert (x, y) == (pytest.approx(-0.75), pytest.approx(-1.25))
    r, c, inside = g.cell_index(np.array([0.9, -0.9, 5.0]), np.array([1.4, -1.4, 0.0]))
    assert r[:2].tolist() == [0, 3] and c[:2].tolist() == [0, 5] and inside.tolist() == [True, True, False]


@pytest.mark.parametrize("grid", [DOGM_GRID, SAMPLE_GRID, GridSpec(7, 5, 0.3)])
def test_grid_cell_metre_round_trip(grid):
    rng = np.random.default_rng(1)
    r = rng.integers(0, grid.rows, 200)
    c = rng.integers(0, grid.cols, 200)
    x, y = grid.metres_from_cell(r, c)
    ri, ci, inside = grid.cell_index(x, y)
    assert inside.all() and (ri == r).all() and (ci == c).all()
    xs = rng.uniform(*grid.x_range, 200)
    ys = rng.uniform(*grid.y_range, 200)
    rf, cf = grid.cell_from_metres(xs, ys)
    xb, yb = grid.metres_from_cell(rf, cf)
    np.testing.assert_allclose(xb, xs, atol=1e-9)
    np.testing.assert_allclose(yb, ys, atol=1e-9)
    # The pixel affine agrees with the cell maps (u = column, v = row).
    uv1 = grid.pixel_from_ego() @ np.stack([xs, ys, np.ones_like(xs)])
    np.testing.assert_allclose(uv1[:2].T, grid.pixel_from_metres(np.stack([xs, ys])), atol=1e-9)
    assert GridSpec.from_dict(grid.to_dict()) == grid


def test_default_grids():
    assert DOGM_GRID.extent_m == (100.0, 100.0) and DOGM_GRID.shape == (1000, 1000)
    assert SAMPLE_GRID.extent_m == (60.0, 60.0) and SAMPLE_GRID.shape == (240, 240)

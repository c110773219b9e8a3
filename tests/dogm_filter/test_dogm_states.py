"""dogm_filter.states on its own: the static / dynamic decision from hand-made particle statistics.

Each case paints occupied cells with the velocity statistics the filter's particles would give
them (mean, covariance, the share that moves) and checks the four states: a wall and an L-shaped
building whose particles slide along their own edges (the aperture problem) stay static, a
parked car stays static, a walking pedestrian and a turning car read dynamic with their velocity.
The first checks of each static case show that a per-cell test would have called it moving.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.reference import static_dogm
from dogmflow.dogm_filter.states import four_states

CFG = DogmConfig(rows=160, cols=160, resolution=0.1)  # 16 x 16 m around the ego
VAR = 0.05  # (m/s)^2: the spread of a cell's resampled particles


class Cells:
    """The per-cell inputs of :func:`four_states` (flat <np.float64: H * W>) for a painted scene."""

    def __init__(self, cfg: DogmConfig = CFG) -> None:
        self.cfg = cfg
        n = cfg.rows * cfg.cols
        self.m_occ = np.full(n, 1e-5)
        self.m_free = np.full(n, 0.6)
        self.rho_p = np.zeros(n)
        self.mvx, self.mvy = np.zeros(n), np.zeros(n)
        self.cxx, self.cxy, self.cyy = np.zeros(n), np.zeros(n), np.zeros(n)
        self.fast, self.aged = np.zeros(n), np.zeros(n)

    def polyline(self, points_m, width_m: float = 0.1) -> np.ndarray:
        """Flat indices of the cells under a polyline of metric (x, y) vertices."""
        mask = np.zeros(self.cfg.grid.shape, np.uint8)
        px = np.round(self.cfg.grid.pixel_from_metres(np.asarray(points_m, float).T)).astype(np.int32)
        thickness = max(1, int(round(width_m / self.cfg.resolution)))
        cv2.polylines(mask, [px], False, 1, thickness)
        return np.flatnonzero(mask.reshape(-1))

    def square(self, centre_m, side_m: float) -> np.ndarray:
        x, y = self.cfg.grid.cell_centres()
        inside = (np.abs(x - centre_m[0]) <= side_m / 2) & (np.abs(y - centre_m[1]) <= side_m / 2)
        return np.flatnonzero(inside.reshape(-1))

    def paint(self, idx: np.ndarray, velocity, mass: float = 0.9, min_speed: float = 0.5) -> None:
        """Occupied cells whose aged particles move at ``velocity(x, y) -> (vx, vy)`` (m/s)."""
        x, y = self.cfg.grid.metres_from_cell(idx // self.cfg.cols, idx % self.cfg.cols)
        vx, vy = velocity(x, y)
        self.m_occ[idx] = mass
        self.m_free[idx] = 0.05
        self.rho_p[idx] = mass
        self.mvx[idx], self.mvy[idx] = vx, vy
        self.cxx[idx], self.cxy[idx], self.cyy[idx] = VAR, 0.0, VAR
        self.fast[idx] = np.where(np.hypot(vx, vy) > min_speed, 1.0, 0.0)
        self.aged[idx] = 1.0

    def states(self, past_from_now=None):
        """four_states on what particles.update_cells would hand it for these cells."""
        mean, var = (self.mvx, self.mvy), (self.cxx, self.cxy, self.cyy)
        P, V, cov = static_dogm(self.m_occ, self.m_free, self.rho_p, mean, var)
        rho_p, fast, aged = (q.astype(np.float32) for q in (self.rho_p, self.fast, self.aged))
        P, V, cov = four_states(P, V, cov, rho_p, fast, aged, self.cfg, past_from_now)
        np.testing.assert_allclose(P.sum(axis=0), 1.0, atol=1e-6)
        assert P.min() >= 0.0
        return P.reshape(4, -1), V.reshape(2, -1), cov

    def per_cell_test_says_moving(self, idx: np.ndarray) -> float:
        """Share of the cells that Nuss et al.'s per-cell test (mu^T Sigma^-1 mu >= 4, the
        velocity variance floored as states.py does) would call dynamic."""
        var = VAR + self.cfg.velocity_var_floor
        d2 = (self.mvx[idx] ** 2 + self.mvy[idx] ** 2) / var
        return float((d2 >= 4.0).mean())


def const(vx: float, vy: float):
    return lambda x, y: (np.full_like(x, vx), np.full_like(y, vy))


def test_a_wall_whose_particles_slide_along_it_is_static():
    cells = Cells()
    wall = cells.polyline([(-6.0, 4.0), (6.0, 4.0)])  # 12 m along x, at y = 4 m
    cells.paint(wall, const(1.5, 0.0))  # the aperture problem: drift along the wall
    assert cells.per_cell_test_says_moving(wall) == 1.0  # the test means something
    P, V, _ = cells.states()
    assert P[2][wall].max() == 0.0
    np.testing.assert_allclose(P[1][wall], 0.9, atol=1e-6)
    assert np.all(V[:, wall] == 0.0)  # the drift is not reported as motion: V is the dynamic mass's


def test_a_parked_car_is_static():
    rng = np.random.default_rng(0)
    cells = Cells()
    # the two faces the LiDAR sees of a 4.5 x 1.8 m car parked ahead-right: rear and left side
    car = cells.polyline([(3.0, -2.0), (3.0, -3.8), (7.5, -3.8)])
    cells.paint(car, lambda x, y: (rng.normal(0, 0.25, x.shape), rng.normal(0, 0.25, x.shape)))
    P, V, _ = cells.states()
    assert (P[1][car] > P[2][car]).mean() >= 0.98
    static = car[P[2][car] == 0]
    assert static.size and np.all(V[:, static] == 0.0)


def test_an_l_shaped_building_with_edge_drift_is_static():
    cells = Cells()
    leg_x = cells.polyline([(-5.0, 5.0), (0.0, 5.0)])  # along x
    leg_y = cells.polyline([(0.0, 4.9), (0.0, 0.5)])  # along y, from the corner
    cells.paint(leg_x, const(1.2, 0.0))  # each leg drifts along itself
    cells.paint(leg_y, const(0.0, -1.2))
    both = np.union1d(leg_x, leg_y)
    assert cells.per_cell_test_says_moving(both) == 1.0
    # a plain mass-weighted mean of the segment's velocities would move too
    assert np.hypot(cells.mvx[both].mean(), cells.mvy[both].mean()) > cells.cfg.dynamic_min_speed_mps
    P, _, _ = cells.states()
    assert P[2][both].max() == 0.0


def test_a_walking_pedestrian_is_dynamic_with_its_velocity():
    cells = Cells()
    person = cells.square((5.0, 2.0), 0.5)  # a 0.5 m blob: too short for any edge projection
    cells.paint(person, const(0.3, 1.3))
    P, V, _ = cells.states()
    assert (P[2][person] > P[1][person]).all()
    np.testing.assert_allclose(V[0][person], 0.3, atol=0.02)
    np.testing.assert_allclose(V[1][person], 1.3, atol=0.02)


def test_a_pedestrian_beside_a_wall_moves_the_wall_stays():
    cells = Cells()
    wall = cells.polyline([(-6.0, 4.0), (6.0, 4.0)])
    person = cells.square((0.0, 1.5), 0.5)  # 2 m from the wall: a segment of its own
    cells.paint(wall, const(-1.0, 0.0))
    cells.paint(person, const(1.4, 0.0))  # walking along the wall
    P, _, _ = cells.states()
    assert P[2][wall].max() == 0.0
    assert (P[2][person] > P[1][person]).all()


@pytest.mark.parametrize("omega", [0.0, 0.6])
def test_a_turning_car_is_dynamic(omega):
    """A car driving at 6 m/s along +x while yawing at omega rad/s: each visible cell moves
    with the rigid body, v + omega x (p - centre)."""
    cells = Cells()
    centre = np.array([2.25, -4.9])
    car = cells.polyline([(0.0, -4.0), (0.0, -5.8), (4.5, -5.8)])  # rear face + right side

    def rigid(x, y):
        return 6.0 - omega * (y - centre[1]), 0.0 + omega * (x - centre[0])

    cells.paint(car, rigid)
    P, V, _ = cells.states()
    assert (P[2][car] > P[1][car]).mean() >= 0.98
    speed = np.hypot(V[0][car], V[1][car])
    assert np.all(np.abs(speed - 6.0) < 1.0), speed.min()
    assert np.all(V[0][car] > 5.0)


def test_newborn_mass_stays_static_in_a_moving_segment():
    cells = Cells()
    person = cells.square((5.0, 2.0), 0.5)
    cells.paint(person, const(0.0, 1.4))
    half = person[: person.size // 2]
    cells.fast[half] = 0.5  # half of these cells' persistent mass is newborn or slow
    P, _, _ = cells.states()
    np.testing.assert_allclose(P[2][half], 0.45, atol=1e-6)
    np.testing.assert_allclose(P[1][half], 0.45, atol=1e-6)


def test_a_parked_car_coming_in_at_the_grid_edge_is_static():
    """The ego drives ahead at 8.5 m/s; a parked car ahead-right reaches past the grid's leading
    edge (x = 8 m), and the LiDAR sees its side and, at the edge, the face of a cabin. The only
    particles that can be in the cells that just came into the grid are those that move with
    the ego: the car flows in under them sweep after sweep. Without the ego's past frames their
    velocity moves the whole car; with them, those cells carry no velocity information."""
    cells = Cells()
    car = cells.polyline([(3.0, -3.0), (7.9, -3.0), (7.9, -4.8)])
    x, _ = cells.cfg.grid.metres_from_cell(car // cells.cfg.cols, car % cells.cfg.cols)
    cells.paint(car[x <= 6.0], const(0.0, 0.0))
    cells.paint(car[x > 6.0], const(8.5, 0.0))  # riding with the ego at the edge
    P, V, _ = cells.states()
    assert (P[2][car] > P[1][car]).mean() > 0.5  # the test means something
    step = np.array([[1.0, 0.0, 0.85], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # 0.85 m ahead per sweep
    past_from_now = [np.linalg.matrix_power(step, k) for k in (1, 2, 3)]
    P, V, _ = cells.states(past_from_now)
    assert P[2][car].max() == 0.0


def test_untracked_mass_takes_the_motion_of_what_it_joins():
    """states.add_untracked_mass (a top-surface return's mass, which the filter shows but does not
    track): out of the unknown mass only; in a cell of a segment it takes that cell's split; in a
    cell of no segment it is dynamic beside a moving cell (within BRIDGE_M), else static."""
    from dogmflow.dogm_filter.states import add_untracked_mass

    cfg = CFG
    W = cfg.cols
    P = np.zeros((4, cfg.rows * cfg.cols), np.float32)
    P[3] = 1.0
    walker, parked, head, roof, half = 50 * W + 50, 100 * W + 100, 50 * W + 53, 50 * W + 55, 120 * W + 20
    V = np.zeros((2, cfg.rows * cfg.cols), np.float32)
    V[:, walker] = (1.2, -0.4)
    P[:, walker] = (0.0, 0.1, 0.8, 0.1)  # a moving cell
    P[:, parked] = (0.0, 0.6, 0.0, 0.4)  # a still one
    P[:, half] = (0.2, 0.2, 0.2, 0.4)  # in a segment, half moving
    cells = np.array([head, roof, parked, half])
    mass = np.array([0.7, 0.7, 0.9, 0.9], np.float32)
    added = add_untracked_mass(P, V, cells, mass, cfg)
    np.testing.assert_allclose(P.sum(axis=0), 1.0, atol=1e-6)
    np.testing.assert_allclose(added, [0.7, 0.7, 0.3, 0.4], atol=1e-6)  # never more than the unknown
    assert P[2, head] > 0.69 and P[1, head] < 1e-6  # 0.3 m from the moving cell: dynamic,
    np.testing.assert_allclose(V[:, head], (1.2, -0.4))  # at its velocity
    assert np.all(V[:, roof] == 0.0)
    assert P[1, roof] > 0.69 and P[2, roof] < 1e-6  # 0.5 m from it, past BRIDGE_M: static
    assert P[1, parked] > 0.89 and P[2, parked] == 0.0
    np.testing.assert_allclose(P[1:3, half], [0.4, 0.4], atol=1e-6)  # the cell's own split
    assert P[0, half] == np.float32(0.2)  # free mass is not touched


def test_16_bit_labels_equal_32_bit_ones_just_below_the_guard():
    """states.four_states labels with CV_16U below 2^16 foreground pixels, on the ground that the
    labelling's provisional labels never outnumber them (OpenCV labels 16-bit images serially).
    62,500 isolated pixels (as many components, the worst case) on the filter's 1000 x 1000 grid
    must get the 32-bit labelling's labels and stats."""
    image = np.zeros((1000, 1000), np.uint8)
    image[::4, ::4] = 1
    n16, lab16, stats16, _ = cv2.connectedComponentsWithStats(image, connectivity=8, ltype=cv2.CV_16U)
    n32, lab32, stats32, _ = cv2.connectedComponentsWithStats(image, connectivity=8, ltype=cv2.CV_32S)
    assert n16 == n32 == 62_501
    np.testing.assert_array_equal(lab16.astype(np.int32), lab32)
    np.testing.assert_array_equal(stats16, stats32)

"""The ground of the synthetic world: sloped, crowned roads and sidewalks behind a curb.

Layout frame (x east, y north, z up), metres. The height is a sum of three parts:

- a longitudinal profile ``P(x)``: grade ``grade_west`` west of the crossing, ``grade_east``
  east of it, joined by a parabolic vertical curve over ``|x| < curve_half_m`` (as road design
  joins grades), with ``P(0) = 0``; it applies everywhere (the cross road tilts with it);
- a crown on the main road (``|y| < main_half_m``): ``crown_m * (1 - (y / main_half_m)^2)``,
  highest on the centre line and 0 at the kerb, so that the road surface stays continuous
  where the flat cross road meets it;
- a curb: everything off the two carriageways (sidewalks, gardens, building plots) is raised
  by ``curb_m``, a vertical step at the kerb line that the LiDAR hits as a face.

Inside each region between the lines ``x = +-cross_half_m``, ``x = +-curve_half_m`` and
``y = +-main_half_m`` the height is a quadratic in x and y, so a ray's height above the ground
is a quadratic in its range there: :func:`ray_ground` solves it in closed form, region by region.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

#: Layout of :meth:`Terrain.params`, the array that the Numba kernels take.
_N_PARAMS = 8


@dataclass(frozen=True)
class Terrain:
    """Ground height parameters of one scene (metres; grades are rise over run)."""

    grade_west: float = 0.0
    grade_east: float = 0.0
    curve_half_m: float = 40.0
    crown_m: float = 0.0
    curb_m: float = 0.0
    main_half_m: float = 9.0
    cross_half_m: float = 7.0

    def params(self) -> np.ndarray:
        """<np.float64: 8> (g_west, g_east, curve half length, crown, curb, main half width,
        cross half width, P at x = -curve half length) for :func:`ray_ground`."""
        L = self.curve_half_m
        p_a = -(self.grade_west * L + (self.grade_east - self.grade_west) * L / 4.0)
        return np.array(
            [
                self.grade_west,
                self.grade_east,
                L,
                self.crown_m,
                self.curb_m,
                self.main_half_m,
                self.cross_half_m,
                p_a,
            ],
            dtype=np.float64,
        )

    def height(self, x, y) -> np.ndarray:
        """<np.float64: like x> ground height at layout (x, y), metres."""
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        flat = _height_many(
            np.ascontiguousarray(x).reshape(-1), np.ascontiguousarray(y).reshape(-1), self.params()
        )
        return flat.reshape(x.shape)

    def footprint_range(self, rects: np.ndarray) -> np.ndarray:
        """Lowest and highest ground under yawed rectangles, sampled on a 7 x 7 grid each (the
        crown's apex and the curb line fall between corners, so corners alone are not enough).

        :param rects: <np.float64: n, 5> (cx, cy, length, width, yaw), layout frame, m and rad.
        :return: <np.float64: n, 2> (lowest, highest) height, m.
        """
        rects = np.asarray(rects, np.float64).reshape(-1, 5)
        u = np.linspace(-0.5, 0.5, 7)
        a, b = np.meshgrid(u, u, indexing="ij")
        a, b = a.reshape(1, -1) * rects[:, 2:3], b.reshape(1, -1) * rects[:, 3:4]
        c, s = np.cos(rects[:, 4:5]), np.sin(rects[:, 4:5])
        h = self.height(rects[:, 0:1] + c * a - s * b, rects[:, 1:2] + s * a + c * b)
        return np.stack([h.min(axis=1), h.max(axis=1)], axis=1)

    def to_dict(self) -> dict:
        return {
            "grade_west": self.grade_west,
            "grade_east": self.grade_east,
            "curve_half_m": self.curve_half_m,
            "crown_m": self.crown_m,
            "curb_m": self.curb_m,
            "main_half_m": self.main_half_m,
            "cross_half_m": self.cross_half_m,
        }


@nb.njit(cache=True)
def _coefficients(x, y, p):  # pragma: no cover - compiled
    """(h0, h1, h2, e0, e2) of the quadratic piece that holds (x, y):
    height = h0 + h1 x + h2 x^2 + e0 + e2 y^2."""
    g1, g2, L, crown, curb, w_main, w_cross, p_a = p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7]
    if x <= -L:
        h0, h1, h2 = p_a + g1 * L, g1, 0.0
    elif x >= L:
        p_b = p_a + (g1 + g2) * L
        h0, h1, h2 = p_b - g2 * L, g2, 0.0
    else:  # P = p_a + g1 (x + L) + (g2 - g1) / (4 L) (x + L)^2, expanded in x
        k = (g2 - g1) / (4.0 * L)
        h0, h1, h2 = p_a + g1 * L + k * L * L, g1 + 2.0 * k * L, k
    main = abs(y) < w_main
    cross = abs(x) < w_cross
    e0, e2 = 0.0, 0.0
    if main:
        e0, e2 = crown, -crown / (w_main * w_main)
    elif not cross:
        e0 = curb
    return h0, h1, h2, e0, e2


@nb.njit(cache=True)
def _height(x, y, p):  # pragma: no cover - compiled
    h0, h1, h2, e0, e2 = _coefficients(x, y, p)
    return h0 + h1 * x + h2 * x * x + e0 + e2 * y * y


@nb.njit(cache=True)
def _height_many(x, y, p):  # pragma: no cover - compiled
    out = np.empty(x.shape[0])
    for i in range(x.shape[0]):
        out[i] = _height(x[i], y[i], p)
    return out


# Not inline="always": inlined at the Numba-IR level into cast_rays' parallel loop it doubled that
# kernel's compile time (22 s against 13 s) for a 4 % faster cast; LLVM still inlines what pays.
@nb.njit(cache=True)
def ray_ground(ox, oy, oz, dx, dy, dz, p, t_max):  # pragma: no cover - compiled
    """Range of the first ground hit of the ray o + t d (|d| = 1), or ``inf`` if none before ``t_max``.

    The ray is cut where it crosses a region line; in each piece the clearance
    f(t) = z(t) - height(x(t), y(t)) is a quadratic a t^2 + b t + k, and its first root in
    the piece is the hit. A piece that starts below the ground is a curb face, hit at its start.
    """
    # A ray that climbs faster than the steepest ground never meets it (only curb steps could
    # bring it closer, by at most a few curb heights): most upper beams leave here.
    steepest = max(abs(p[0]), abs(p[1])) + 2.0 * p[3] / p[5]
    if dz > steepest and oz - _height(ox, oy, p) > 4.0 * p[4]:
        return np.inf
    # Cut points where the ray crosses a region line (scalars: no allocation per ray).
    c0 = _cut(p[6], ox, dx, t_max)
    c1 = _cut(-p[6], ox, dx, t_max)
    c2 = _cut(p[2], ox, dx, t_max)
    c3 = _cut(-p[2], ox, dx, t_max)
    c4 = _cut(p[5], oy, dy, t_max)
    c5 = _cut(-p[5], oy, dy, t_max)
    t0 = 0.0
    for _ in range(7):
        t1 = t_max  # the next cut after t0
        for c in (c0, c1, c2, c3, c4, c5):
            if t0 < c < t1:
                t1 = c
        tm = 0.5 * (t0 + t1)
        h0, h1, h2, e0, e2 = _coefficients(ox + tm * dx, oy + tm * dy, p)
        a = -(h2 * dx * dx + e2 * dy * dy)
        b = dz - h1 * dx - 2.0 * h2 * ox * dx - 2.0 * e2 * oy * dy
        k = oz - h0 - h1 * ox - h2 * ox * ox - e0 - e2 * oy * oy
        if a * t0 * t0 + b * t0 + k <= 0.0:  # the piece starts under its ground: a curb face
            return t0
        hit = _first_root(a, b, k, t0, t1)
        if hit < np.inf:
            return hit
        if t1 >= t_max:
            break
        t0 = t1
    return np.inf


@nb.njit(cache=True)
def _cut(line, o, d, t_max):  # pragma: no cover - compiled
    """Range at which the ray crosses the line ``o + t d = line`` (inf if not in (0, t_max))."""
    if abs(d) > 1e-12:
        t = (line - o) / d
        if 0.0 < t < t_max:
            return t
    return np.inf


@nb.njit(cache=True)
def _first_root(a, b, k, t0, t1):  # pragma: no cover - compiled
    """Smallest root of a t^2 + b t + k in (t0, t1], inf if none."""
    if abs(a) < 1e-14:
        if abs(b) > 1e-14:
            r = -k / b
            if t0 < r <= t1:
                return r
        return np.inf
    disc = b * b - 4.0 * a * k
    if disc < 0.0:
        return np.inf
    sq = np.sqrt(disc)
    q = -0.5 * (b + sq) if b >= 0 else -0.5 * (b - sq)  # the numerically stable pair
    r1 = q / a
    r2 = k / q if q != 0.0 else np.inf
    lo, hi = min(r1, r2), max(r1, r2)
    if t0 < lo <= t1:
        return lo
    if t0 < hi <= t1:
        return hi
    return np.inf


@nb.njit(cache=True)
def _ray_ground_many(origin, directions, p, t_max):  # pragma: no cover - compiled
    out = np.empty(directions.shape[0])
    for i in range(directions.shape[0]):
        out[i] = ray_ground(
            origin[0], origin[1], origin[2], directions[i, 0], directions[i, 1], directions[i, 2], p, t_max
        )
    return out


def ground_ranges(terrain: Terrain, origin: np.ndarray, directions: np.ndarray, t_max: float) -> np.ndarray:
    """<np.float64: n> range of each ray's ground hit (``inf``: none); for tests and tools."""
    return _ray_ground_many(
        np.asarray(origin, np.float64), np.ascontiguousarray(directions, np.float64), terrain.params(), t_max
    )

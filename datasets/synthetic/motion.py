"""Exact planar motion for the synthetic world: a path of straights and arcs, and a speed profile.

Both are analytic, so every pose, velocity and yaw rate at any time is known exactly: the truth
that the DOGM filter and the flow targets are checked against.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Segment:
    """A straight (``curvature == 0``) or a circular arc of signed curvature (1/m, left > 0)."""

    length: float
    curvature: float = 0.0


def straight(length: float) -> Segment:
    return Segment(float(length), 0.0)


def arc(radius: float, angle: float) -> Segment:
    """Arc of ``radius`` metres turning by ``angle`` radians (positive = left/counter-clockwise)."""
    return Segment(abs(radius * angle), float(np.sign(angle) / radius))


@dataclass(frozen=True)
class Path:
    """Start pose (x, y, heading) followed by segments; beyond the last one it runs straight on."""

    x0: float
    y0: float
    heading0: float
    segments: tuple[Segment, ...] = ()

    def pose(self, s: float) -> tuple[float, float, float, float]:
        """(x, y, heading, curvature) after arc length ``s`` metres (s < 0 extends backwards)."""
        x, y, h = self.x0, self.y0, self.heading0
        if s < 0:
            return x + s * np.cos(h), y + s * np.sin(h), h, 0.0
        for seg in self.segments:
            d = min(s, seg.length)
            x, y, h = _advance(x, y, h, seg.curvature, d)
            s -= d
            if s <= 0:
                return x, y, h, seg.curvature
        x, y, h = _advance(x, y, h, 0.0, s)
        return x, y, h, 0.0


def _advance(x: float, y: float, h: float, k: float, d: float) -> tuple[float, float, float]:
    if abs(k) < 1e-12:
        return x + d * np.cos(h), y + d * np.sin(h), h
    h1 = h + k * d
    return x + (np.sin(h1) - np.sin(h)) / k, y - (np.cos(h1) - np.cos(h)) / k, h1


@dataclass(frozen=True)
class SpeedProfile:
    """Piecewise-constant acceleration, speed clamped at zero (a braking car stops and stays).

    :param v0: speed at t = 0, m/s.
    :param phases: ((start time s, acceleration m/s^2), ...) in increasing time; before the first
        phase the acceleration is 0.
    """

    v0: float
    phases: tuple[tuple[float, float], ...] = ()
    _knots: tuple[tuple[float, float, float, float], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # Knots (t, s, v, a): a constant-acceleration piece starts at each; zero crossings of v
        # (a stop) are knots too, after which a = 0 until the next phase.
        times = [0.0] + [float(t) for t, _ in self.phases]
        accels = [0.0] + [float(a) for _, a in self.phases]
        knots, s, v = [], 0.0, float(self.v0)
        for i, (t_i, a_i) in enumerate(zip(times, accels)):
            t_end = times[i + 1] if i + 1 < len(times) else np.inf
            if v <= 0 and a_i <= 0:
                a_i, v = 0.0, 0.0
            knots.append((t_i, s, v, a_i))
            if a_i < 0 and v + a_i * (t_end - t_i) < 0:  # stops inside this piece
                t_stop = t_i - v / a_i
                s += v * (t_stop - t_i) / 2
                v = 0.0
                knots.append((t_stop, s, 0.0, 0.0))
                t_i, a_i = t_stop, 0.0
            if np.isfinite(t_end):
                dt = t_end - t_i
                s += v * dt + a_i * dt * dt / 2
                v += a_i * dt
        object.__setattr__(self, "_knots", tuple(knots))

    def at(self, t: float) -> tuple[float, float, float]:
        """(distance travelled m, speed m/s, acceleration m/s^2) at time ``t`` >= 0."""
        knot = self._knots[0]
        for k in self._knots:
            if k[0] <= t:
                knot = k
        t0, s0, v0, a = knot
        dt = t - t0
        return s0 + v0 * dt + a * dt * dt / 2, v0 + a * dt, a


@dataclass(frozen=True)
class Trajectory:
    """A path driven with a speed profile, starting ``s_offset`` metres along the path."""

    path: Path
    speed: SpeedProfile
    s_offset: float = 0.0

    def state(self, t: float) -> dict[str, float]:
        """Exact state at time ``t`` s: x, y, yaw (rad), vx, vy (m/s), speed, yaw_rate (rad/s)."""
        s, v, _ = self.speed.at(t)
        x, y, h, k = self.path.pose(self.s_offset + s)
        return {
            "x": float(x),
            "y": float(y),
            "yaw": float(h),
            "vx": float(v * np.cos(h)),
            "vy": float(v * np.sin(h)),
            "speed": float(v),
            "yaw_rate": float(v * k),
        }


def stationary(x: float, y: float, yaw: float) -> Trajectory:
    """A parked agent."""
    return Trajectory(Path(x, y, yaw), SpeedProfile(0.0))

"""One synthetic scene on a procedural street (:mod:`.streets`): the streets built, then populated.

The plan's routes make the carriageway; along its edge a kerb (low slabs of the drawn kerb
height, as wide as the sidewalk, which the LiDAR sees as a face and a raised walk), beyond the
sidewalk and the setback the buildings. Then, in this order so that the slower and smaller agents
keep their place: the ego, pedestrians on the crossings, cyclists at the lanes' right edge, parked
cars in the slots, moving traffic on every route at the drawn density (cars, trucks, buses, some of
them braking to a stop and going again), and pedestrians on the sidewalks, walking or standing.

No two agents ever overlap: each candidate is simulated over the whole scene (every 0.25 s) and
dropped if its bounding circle ever meets an accepted agent's (the ego's included).
"""

from __future__ import annotations

import numpy as np
import shapely
import shapely.affinity
from shapely.geometry import box

from .config import SynthConfig
from .layout import SIZES, Agent, GroundPatch, SceneLayout, Solid, _color, cyclist
from .motion import Path, SpeedProfile, Trajectory, stationary
from .streets import (
    StreetPlan,
    carriageway,
    edge_segments,
    offset_path,
    plan_streets,
    polygons_of,
    reverse_path,
    scanline_rects,
)
from .terrain import Terrain

ROAD_BGR, WALK_BGR = (70, 70, 75), (150, 155, 160)
#: Seconds between the instants at which candidate agents are checked against the accepted ones.
CHECK_STEP_S = 0.25
#: Gap kept between two agents' footprints (m), at least (their circles bulge a little beyond them).
CLEARANCE_M = 0.3
#: Longest kerb slab (m): straight kerbs are a few long slabs, curved ones many short ones.
KERB_PIECE_M = 20.0
VEHICLE_KINDS = (
    ("car", "vehicle.car", 0.84),
    ("truck", "vehicle.truck", 0.08),
    ("bus", "vehicle.bus.rigid", 0.08),
)


class Occupancy:
    """The accepted agents over the scene, each a row of circles along its length, and the test."""

    def __init__(self, duration_s: float) -> None:
        self.times = np.arange(0.0, duration_s + 1e-9, CHECK_STEP_S)
        self.centres = np.zeros((0, len(self.times), 2))  # <circles, T, 2>
        self.radii = np.zeros(0)

    def circles(self, traj: Trajectory, size_wlh) -> tuple[np.ndarray, np.ndarray]:
        """(<n, T, 2> centres, <n> radii): ``n`` circles covering the footprint along its length."""
        width, length = float(size_wlh[0]), float(size_wlh[1])
        n = max(1, int(np.ceil(2 * length / width)))  # circles bulge past the sides by ~5 % of the width
        along = np.linspace(-(length - width) / 2, (length - width) / 2, n) if n > 1 else np.zeros(1)
        states = [traj.state(float(t)) for t in self.times]
        xy = np.array([[st["x"], st["y"]] for st in states])
        heading = np.array([[np.cos(st["yaw"]), np.sin(st["yaw"])] for st in states])
        centres = xy[None] + along[:, None, None] * heading[None]
        return centres, np.full(n, np.hypot(width / 2, length / n / 2))

    def fits(self, traj: Trajectory, size_wlh) -> bool:
        """True (and the agent recorded) when it meets no accepted agent during the scene."""
        centres, radii = self.circles(traj, size_wlh)
        if len(self.radii):
            d = np.linalg.norm(self.centres[:, None] - centres[None], axis=3)  # <N, n, T>
            if (d < (self.radii[:, None] + radii[None])[:, :, None] + CLEARANCE_M).any():
                return False
        self.centres = np.concatenate([self.centres, centres])
        self.radii = np.concatenate([self.radii, radii])
        return True


def _kerbs(road: shapely.Geometry, plan: StreetPlan) -> list[Solid]:
    """Slabs along the carriageway's edge, on its outer side."""
    p, solids = plan.params, []
    width = min(p.sidewalk_w, 2.0)
    for a, b in edge_segments(road.simplify(0.05), KERB_PIECE_M):
        d = b - a
        length = float(np.hypot(*d))
        if length < 0.2:
            continue
        n = np.array([-d[1], d[0]]) / length
        mid = (a + b) / 2
        if road.contains(shapely.Point(*(mid + 0.3 * n))):
            n = -n  # point away from the road
        cx, cy = mid + n * width / 2
        solids.append(
            Solid(
                (float(cx), float(cy)),
                length + 0.05,
                width,
                p.kerb_m,
                float(np.arctan2(d[1], d[0])),
                WALK_BGR,
                kind="kerb",
            )
        )
    return solids


def _buildings(
    road: shapely.Geometry, plan: StreetPlan, rng: np.random.Generator, world_half: float
) -> list[Solid]:
    """Blocks beyond the sidewalk and the setback, facing the street, none overlapping."""
    frontage = road.buffer(plan.params.sidewalk_w + plan.params.setback_m)
    taken: list[shapely.Geometry] = []
    solids = []
    limit = box(-world_half, -world_half, world_half, world_half)
    for poly in polygons_of(frontage):
        ring = poly.exterior
        s = float(rng.uniform(0, 5))
        while s < ring.length:
            length, depth = float(rng.uniform(10, 25)), float(rng.uniform(8, 15))
            a = np.array(ring.interpolate(s).coords[0])
            b = np.array(ring.interpolate(min(s + 1.0, ring.length)).coords[0])
            t = (b - a) / max(np.hypot(*(b - a)), 1e-9)
            n = np.array([-t[1], t[0]])
            if frontage.contains(shapely.Point(*(a + 0.5 * n))):
                n = -n
            centre = a + t * length / 2 + n * (depth / 2 + 0.2)
            yaw = float(np.arctan2(t[1], t[0]))
            footprint = shapely.affinity.rotate(
                box(-length / 2, -depth / 2, length / 2, depth / 2), yaw, use_radians=True
            )
            footprint = shapely.affinity.translate(footprint, *centre)
            if (
                limit.contains(footprint)
                and not footprint.intersects(frontage)
                and not any(footprint.intersects(q) for q in taken)
            ):
                taken.append(footprint)
                solids.append(
                    Solid(
                        (float(centre[0]), float(centre[1])),
                        length,
                        depth,
                        float(rng.uniform(5, 18)),
                        yaw,
                        _color(rng, 90, 220),
                    )
                )
                s += length + float(rng.uniform(2, 6))
            else:
                s += 3.0
    return solids


def _start(route_len: float, v: float, duration: float, rng: np.random.Generator) -> tuple[float, float]:
    """(start s, speed) on a route, so that the agent never runs past its end (beyond it there is
    no road): slower if the route is too short for the scene at ``v``."""
    v = min(v, 0.9 * route_len / duration)
    return float(rng.uniform(0, max(route_len - v * duration, 0.0))), v


def _vehicle_kind(rng: np.random.Generator) -> tuple[str, str]:
    u, acc = rng.random(), 0.0
    for kind, category, share in VEHICLE_KINDS:
        acc += share
        if u < acc:
            return kind, category
    return VEHICLE_KINDS[0][:2]


def _crossing_speed(length: float, v: float, t_go: float) -> SpeedProfile:
    """Wait until ``t_go``, walk across at ``v`` and stop at the far side (2 m/s^2 either way)."""
    a = 2.0
    cruise = max(length - v * v / a, 0.0)
    t_cruise_end = t_go + v / a + cruise / v
    return SpeedProfile(0.0, ((t_go, a), (t_go + v / a, 0.0), (t_cruise_end, -a)))


def _pedestrian(key: str, traj: Trajectory, rng: np.random.Generator) -> Agent:
    return Agent(
        key,
        "human.pedestrian.adult",
        SIZES["pedestrian"],
        traj,
        _color(rng),
        "pedestrian.moving",
        "pedestrian.standing",
    )


class Population:
    """The agents of one plan, placed kind by kind (module docstring), none overlapping."""

    def __init__(self, plan: StreetPlan, rng: np.random.Generator, cfg: SynthConfig) -> None:
        self.plan, self.rng, self.cfg, self.T = plan, rng, cfg, cfg.scene_duration_s
        self.occupancy = Occupancy(self.T)
        self.agents: list[Agent] = []
        self.ego_route = int(rng.choice(plan.ego_routes))
        route = plan.routes[self.ego_route]
        v = float(rng.uniform(*route.speed))
        if route.bounded:
            s0, v = _start(route.length, v, self.T, rng)
        else:  # the ego reaches the street's feature (at REACH_M along every route) mid-scene
            s0 = float(max(0.0, route.length / 2 - v * self.T * rng.uniform(0.35, 0.65)))
        self.ego = Trajectory(route.path, SpeedProfile(v), s_offset=s0)
        self.occupancy.fits(self.ego, SIZES["car"])

    def add(self, agent: Agent) -> bool:
        if self.occupancy.fits(agent.trajectory, agent.size_wlh):
            self.agents.append(agent)
            return True
        return False

    def crossers(self) -> None:
        for k, (path, length) in enumerate(self.plan.crossings):
            for _ in range(4):  # a few start times: the first may meet a car
                go = float(self.rng.uniform(0, 0.6 * self.T))
                speed = _crossing_speed(length, float(self.rng.uniform(1.1, 1.6)), go)
                if self.add(_pedestrian(f"ped-cross-{k}", Trajectory(path, speed), self.rng)):
                    break

    def cyclists(self) -> None:
        cfg, rng = self.cfg, self.rng
        drive = [
            r for i, r in enumerate(self.plan.routes) if not r.bounded and i != self.ego_route
        ]  # the ego overtakes no one
        for k in range(int(rng.integers(cfg.n_cyclists[0], cfg.n_cyclists[1] + 1)) if drive else 0):
            r = drive[int(rng.integers(0, len(drive)))]
            s, v = _start(r.length, float(rng.uniform(4.0, 6.0)), self.T, rng)
            path = offset_path(r.path, -(r.width / 2 - 0.6))  # at the lane's right edge
            traj = Trajectory(path, SpeedProfile(v), s_offset=s)
            self.add(cyclist(f"cyclist-{k}", traj))

    def parked(self) -> None:
        fill = float(np.clip(self.plan.params.density / 4.0, 0.3, 0.9))  # share of parking slots taken
        for k, (x, y, yaw) in enumerate(self.plan.parking):
            if self.rng.random() < fill:
                self.add(
                    Agent(
                        f"car-parked-{k}",
                        "vehicle.car",
                        SIZES["car"],
                        stationary(x, y, yaw),
                        _color(self.rng),
                        attribute_still="vehicle.parked",
                    )
                )

    def traffic(self) -> None:
        rng = self.rng
        for i, r in enumerate(self.plan.routes):
            # one speed per lane, as traffic flows: cars in a lane do not run into each other
            lane_v = self.ego.speed.v0 if i == self.ego_route else float(rng.uniform(*r.speed))
            for k in range(int(rng.poisson(self.plan.params.density * r.length / 100.0))):
                kind, category = _vehicle_kind(rng)
                s, v = _start(r.length, lane_v * float(rng.uniform(0.97, 1.03)), self.T, rng)
                phases = ()
                if rng.random() < 0.15 and not r.bounded:  # brakes to a stop, waits, drives on
                    t_brake, decel = float(rng.uniform(0.1, 0.5) * self.T), float(rng.uniform(2.0, 3.5))
                    t_go = t_brake + v / decel + float(rng.uniform(1.0, 4.0))
                    phases = ((t_brake, -decel), (t_go, 2.0), (t_go + v / 2.0, 0.0))
                color = (0, 200, 230) if kind == "bus" else _color(rng)
                traj = Trajectory(r.path, SpeedProfile(v, phases), s_offset=s)
                self.add(Agent(f"{kind}-{i}-{k}", category, SIZES[kind], traj, color))

    def walkers(self) -> None:
        """Pedestrians on the sidewalks within 40 m of where the ego is mid-scene."""
        rng, plan = self.rng, self.plan
        mid = self.ego.state(self.T / 2)
        wanted = 2 * int(rng.integers(self.cfg.n_pedestrians[0], self.cfg.n_pedestrians[1] + 1))
        placed = 0
        for k in range(4 * wanted if plan.walkways else 0):  # some do not fit
            if placed >= wanted:
                break
            path, length = plan.walkways[int(rng.integers(0, len(plan.walkways)))]
            s = float(np.clip(_nearest_s(path, length, mid["x"], mid["y"]) + rng.uniform(-40, 40), 0, length))
            if rng.random() < 0.5:  # against the path's direction
                path, s = reverse_path(path, length), length - s
            # anywhere across the sidewalk: people pass each other side by side
            path = offset_path(path, float(rng.uniform(-0.5, 0.5) * max(plan.params.sidewalk_w - 0.8, 0.0)))
            if rng.random() < 0.25:
                x, y, h, _ = path.pose(s)
                traj = stationary(x, y, h)
            else:
                traj = Trajectory(path, SpeedProfile(float(rng.uniform(1.0, 1.6))), s_offset=s)
            placed += self.add(_pedestrian(f"ped-{k}", traj, rng))


def populate(
    plan: StreetPlan, rng: np.random.Generator, cfg: SynthConfig
) -> tuple[Trajectory, int, list[Agent]]:
    """The ego, the index of the route it drives, and the agents of ``plan`` (module docstring)."""
    pop = Population(plan, rng, cfg)
    pop.crossers()
    pop.cyclists()
    pop.parked()
    pop.traffic()
    pop.walkers()
    return pop.ego, pop.ego_route, pop.agents


def _nearest_s(path: Path, length: float, x: float, y: float) -> float:
    s = np.linspace(0, length, max(2, int(length / 2)))
    xy = np.array([path.pose(float(v))[:2] for v in s])
    return float(s[np.argmin(np.hypot(xy[:, 0] - x, xy[:, 1] - y))])


def build_procedural_scene(
    name: str, topology: str, rng: np.random.Generator, cfg: SynthConfig, world_half: float
) -> SceneLayout:
    """Lay out one scene on a ``topology`` street from ``rng``: same generator state, same scene."""
    plan = plan_streets(topology, rng, cfg.traffic_density)
    road = carriageway(plan).intersection(box(-world_half, -world_half, world_half, world_half))
    ego, ego_route, agents = populate(plan, rng, cfg)
    layout = SceneLayout(name=name, ego=ego, ego_plan=f"route {ego_route} of {len(plan.routes)}")
    layout.agents = agents
    layout.solids = _kerbs(road, plan) + _buildings(road, plan, rng, world_half)
    walk = road.buffer(plan.params.sidewalk_w)
    layout.ground = [GroundPatch(p, WALK_BGR) for p in scanline_rects(walk)] + [
        GroundPatch(p, ROAD_BGR) for p in scanline_rects(road)
    ]
    grade = float(rng.uniform(*cfg.road_grade))
    layout.terrain = Terrain(grade_west=grade, grade_east=grade)
    layout.street = {"topology": topology, "params": plan.params.to_dict()}
    layout.drivable = polygons_of(road)
    return layout

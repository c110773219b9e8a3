"""One synthetic scene: a four-way intersection with buildings, a wall, parked and moving traffic.

Global frame: x east, y north, z up, ground at z = 0. Right-hand traffic.

- Main road along x, 18 m wide: eastbound lanes (heading +x) at y = -1.75 (inner) and -5.25
  (outer), westbound at +1.75 / +5.25, parking strips at |y| = 8, sidewalks 9..12, buildings from 13.
- Cross road along y, 14 m wide: northbound (heading +y) lanes at x = +1.75 / +5.25, southbound
  at -1.75 / -5.25, sidewalks 7..10, buildings from 11.

The ego drives east and goes straight, turns left or turns right at the intersection (by seed).
Around it: oncoming traffic, a car that brakes to a stop and goes again, a car turning in from
the cross road, one turning across, a bus or truck, a car following the ego, parked cars, pedestrians
(walking, crossing, standing) and cyclists. Many start or end out of sensor range, so agents
enter and leave view. All motion is analytic (:mod:`.motion`), timed against the moment the ego
reaches the intersection so that no two agents are in one place at once.

The cases that real streets showed a flat, open world misses (a 3-D LiDAR sees over low things)
sit west of the crossing, where every scene's ego passes them:

- a row of parked cars on the ego's side (y = -8, x = -46 .. -27) with pedestrians walking and
  standing on the raised sidewalk right behind it;
- a row on the far side (y = +8) with a taller car (an SUV) standing behind one of its cars;
- a park (north-west block) behind a 1.2 m hedge and a yard (south-east block) behind a 0.9 m
  wall, with people in them;
- bicycles parked at the kerb;
- sloped and crowned roads, sidewalks behind a 15-20 cm curb (:mod:`.terrain`).

Agents carry a ``case`` label naming the case they belong to (in the truth sidecar).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..categories import AgentClass, nuscenes_agent_class
from .config import SynthConfig
from .motion import Path, SpeedProfile, Trajectory, arc, stationary, straight
from .terrain import Terrain

#: Annotated boxes sit this high above the ground (m), like nuScenes boxes around a real body.
ANNOTATION_Z0 = 0.1
#: The body that the LiDAR and cameras see is the annotated box shrunk by this much on every
#: side (m), so that range noise (2 cm) never pushes a body's returns out of its annotation, and
#: the ground below (z = 0) never falls inside it. Under a car, low beams reach the road.
BODY_MARGIN = 0.1
#: Where the layout's origin lies in the global frame (m): keeps global coordinates positive, as
#: nuScenes' map rasters expect.
WORLD_OFFSET = (250.0, 250.0)
#: Half the side of the square world (m); the map raster covers [0, 2 * WORLD_OFFSET].
WORLD_HALF = 220.0

#: Annotated sizes (width, length, height) m, by kind.
SIZES = {
    "car": (1.9, 4.6, 1.6),
    "bus": (2.9, 11.5, 3.4),
    "truck": (2.6, 8.5, 3.6),
    "pedestrian": (0.6, 0.6, 1.75),
    "cyclist": (0.7, 1.8, 1.7),
    "bicycle": (0.6, 1.7, 1.1),  # parked, no rider
    "suv": (2.0, 4.9, 1.9),  # taller than a car: seen over a parked car's roof
}
#: Park (north side) and yard (south side) blocks kept free of buildings: (x from, x to), layout x.
PARK_X = (-36.0, -12.0)
YARD_X = (14.0, 34.0)
#: The parked rows of the street cases: first car's x and the pitch between cars (m).
ROW_SOUTH_X0, ROW_NORTH_X0, ROW_PITCH = -46.0, -34.0, 5.5


@dataclass(frozen=True)
class Agent:
    """Anything that moves or could: annotated in the tables, exact in the truth sidecar."""

    key: str  # stable name inside the scene, e.g. "car-oncoming-0"
    category: str  # nuScenes category name
    size_wlh: tuple[float, float, float]
    trajectory: Trajectory
    color_bgr: tuple[int, int, int]
    attribute_moving: str = "vehicle.moving"
    attribute_still: str = "vehicle.stopped"
    case: str = ""  # the street case it belongs to (see the module docstring), "" for the traffic

    @property
    def agent_class(self) -> AgentClass:
        return nuscenes_agent_class(self.category)


@dataclass(frozen=True)
class Solid:
    """A static box (building or wall): hit by the LiDAR, drawn by the cameras, never annotated."""

    center: tuple[float, float]
    length: float  # along its yaw
    width: float
    height: float
    yaw: float
    color_bgr: tuple[int, int, int]
    kind: str = "building"  # building, wall (the tall garden wall), hedge, low-wall


@dataclass(frozen=True)
class GroundPatch:
    """A coloured ground polygon for the cameras (roads, sidewalks, markings)."""

    polygon: np.ndarray  # <np.float64: 2, k> x, y
    color_bgr: tuple[int, int, int]


@dataclass
class SceneLayout:
    name: str
    ego: Trajectory
    ego_plan: str
    agents: list[Agent] = field(default_factory=list)
    solids: list[Solid] = field(default_factory=list)
    ground: list[GroundPatch] = field(default_factory=list)
    terrain: Terrain = field(default_factory=Terrain)
    street: dict = field(default_factory=lambda: {"topology": "crossing"})  # topology and dimensions
    drivable: list = field(default_factory=list)  # procedural streets: the carriageway's polygons


def cyclist(key: str, traj: Trajectory) -> Agent:
    """A bicycle with its rider (nuScenes annotates the pair as one vehicle.bicycle box)."""
    return Agent(
        key, "vehicle.bicycle", SIZES["cyclist"], traj, (40, 170, 40), "cycle.with_rider", "cycle.with_rider"
    )


def _rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, x1, x1, x0], [y0, y0, y1, y1]], dtype=np.float64)


def _color(rng: np.random.Generator, lo: int = 40, hi: int = 230) -> tuple[int, int, int]:
    return tuple(int(v) for v in rng.integers(lo, hi, size=3))


def carriageways(world_half: float) -> list[np.ndarray]:
    """The drivable area: the main road and the cross road, <np.float64: 2, 4> each, layout frame."""
    return [_rect(-world_half, world_half, -9, 9), _rect(-7, 7, -world_half, world_half)]


def _ground(world_half: float) -> list[GroundPatch]:
    road, walk, paint = (70, 70, 75), (150, 155, 160), (235, 235, 235)
    patches = [
        GroundPatch(_rect(-world_half, world_half, -12, -9), walk),
        GroundPatch(_rect(-world_half, world_half, 9, 12), walk),
        GroundPatch(_rect(-10, -7, -world_half, world_half), walk),
        GroundPatch(_rect(7, 10, -world_half, world_half), walk),
    ] + [GroundPatch(poly, road) for poly in carriageways(world_half)]
    for x in np.arange(-world_half, world_half, 9.0):  # dashed lane lines on the main road
        if abs(x) < 12:
            continue
        for y in (-3.5, 3.5):
            patches.append(GroundPatch(_rect(x, x + 3, y - 0.08, y + 0.08), paint))
        patches.append(GroundPatch(_rect(x, x + 6, -0.12, 0.12), paint))
    for y in np.arange(-world_half, world_half, 9.0):
        if abs(y) < 12:
            continue
        patches.append(GroundPatch(_rect(-0.12, 0.12, y, y + 6), paint))
    patches.append(GroundPatch(_rect(-10.5, -10.0, -9, 0), paint))  # stop lines
    patches.append(GroundPatch(_rect(10.0, 10.5, 0, 9), paint))
    return patches


def _buildings(rng: np.random.Generator, world_half: float) -> list[Solid]:
    solids = []
    for side in (-1, 1):  # along the main road, both sides, both directions from the crossing
        for direction in (-1, 1):
            x = 11.0 + rng.uniform(0, 3)
            free = PARK_X if side == 1 else YARD_X  # in layout x; as distance from the crossing:
            lo, hi = sorted((direction * free[0], direction * free[1]))
            while x < world_half:
                length = rng.uniform(10, 25)
                depth = rng.uniform(8, 15)
                if x < hi and x + length > lo and lo > 0:  # the park / yard block stays open
                    x = hi + rng.uniform(1, 3)
                    continue
                cx = direction * (x + length / 2)
                if side == -1 and direction == -1 and 60 < x < 130:
                    # a long garden wall instead of houses: thin, low, continuous
                    solids.append(
                        Solid((cx, -13.15), length + 0.5, 0.3, 2.5, 0.0, (120, 130, 140), kind="wall")
                    )
                else:
                    solids.append(
                        Solid(
                            (cx, side * (13 + depth / 2)),
                            length,
                            depth,
                            rng.uniform(5, 18),
                            0.0,
                            _color(rng, 90, 220),
                        )
                    )
                x += length + rng.uniform(2, 6)
    for side in (-1, 1):  # along the cross road, beyond the corner blocks
        for direction in (-1, 1):
            y = 30.0 + rng.uniform(0, 3)
            while y < world_half:
                length = rng.uniform(10, 25)
                depth = rng.uniform(8, 15)
                solids.append(
                    Solid(
                        (side * (11 + depth / 2), direction * (y + length / 2)),
                        length,
                        depth,
                        rng.uniform(5, 18),
                        np.pi / 2,
                        _color(rng, 90, 220),
                    )
                )
                y += length + rng.uniform(2, 6)
    return solids


def _lane_drive(x0: float, y0: float, heading: float, v0: float, phases=()) -> Trajectory:
    return Trajectory(Path(x0, y0, heading), SpeedProfile(v0, tuple(phases)))


def _ego(rng: np.random.Generator, cfg: SynthConfig) -> tuple[Trajectory, str, float]:
    """The ego's trajectory, its plan and the time ``t_x`` it reaches the intersection."""
    plan = ["straight", "left", "right"][int(rng.integers(0, 3))]
    v_cruise = rng.uniform(7.0, 10.0)
    t_x = rng.uniform(0.40, 0.55) * cfg.scene_duration_s  # arrival at the turn / the crossing
    if plan == "straight":
        lane_y, arc_seg, x_turn, v_turn = -1.75, None, -7.0, v_cruise
        phases = ()
    else:
        v_turn = rng.uniform(4.0, 5.5)
        if plan == "left":  # inner lane, 7 m radius, onto the northbound inner lane
            lane_y, arc_seg, x_turn = -1.75, arc(7.0, np.pi / 2), -5.25
        else:  # outer lane, 4 m radius, onto the southbound outer lane
            lane_y, arc_seg, x_turn = -5.25, arc(4.0, -np.pi / 2), -9.25
        t_arc = arc_seg.length / v_turn
        phases = (
            (max(t_x - 3.0, 0.0), (v_turn - v_cruise) / min(3.0, t_x)),
            (t_x, 0.0),
            (t_x + t_arc, 1.5),
            (t_x + t_arc + 3.0, 0.0),
        )
    speed = SpeedProfile(v_cruise, phases)
    s_turn, _, _ = speed.at(t_x)
    x0 = x_turn - s_turn
    segments = (straight(x_turn - x0),) + ((arc_seg,) if arc_seg else ())
    return Trajectory(Path(x0, lane_y, 0.0, segments), speed), plan, t_x


def build_scene(
    name: str, rng: np.random.Generator, cfg: SynthConfig, world_half: float = WORLD_HALF
) -> SceneLayout:
    """Lay out one scene from ``rng``: same generator state, same scene."""
    ego, plan, t_x = _ego(rng, cfg)
    layout = SceneLayout(name=name, ego=ego, ego_plan=plan)
    layout.solids = _buildings(rng, world_half)
    layout.ground = _ground(world_half)
    agents = layout.agents
    car, other_lane_y = SIZES["car"], (-5.25 if plan != "right" else -1.75)

    # Oncoming car, westbound inner lane; clears the crossing 4 s before the ego arrives.
    v = rng.uniform(8, 12)
    agents.append(
        Agent("car-oncoming", "vehicle.car", car, _lane_drive(v * (t_x - 4.0), 1.75, np.pi, v), _color(rng))
    )

    # A car ahead in the ego's other lane brakes to a stop at the stop line, waits, drives on.
    # Timed as shares of the scene, so that a short test scene still holds the whole manoeuvre.
    duration = cfg.scene_duration_s
    v, t_brake = rng.uniform(7, 9), rng.uniform(0.1, 0.2) * duration
    decel = max(rng.uniform(2.0, 3.0), v / (0.25 * duration))
    x_stop, t_stop = -13.0, t_brake + v / decel
    x_start = x_stop - v * v / (2 * decel) - v * t_brake
    phases = ((t_brake, -decel), (t_stop + 0.15 * duration, 2.0), (t_stop + 0.15 * duration + 4.0, 0.0))
    agents.append(
        Agent(
            "car-braking", "vehicle.car", car, _lane_drive(x_start, other_lane_y, 0.0, v, phases), _color(rng)
        )
    )

    # From the cross road, northbound outer lane, turning right into the eastbound outer lane.
    v = rng.uniform(5, 7)
    y_arc = -11.25
    t_arc_start = t_x + 2.0
    path = Path(5.25, y_arc - v * t_arc_start, np.pi / 2, (straight(v * t_arc_start), arc(6.0, -np.pi / 2)))
    agents.append(Agent("car-turn-right", "vehicle.car", car, Trajectory(path, SpeedProfile(v)), _color(rng)))

    # Westbound inner lane turning left across the eastbound lanes, 5 s after the ego passed.
    v = rng.uniform(5, 7)
    t_arc_start = t_x + 4.0
    path = Path(5.25 + v * t_arc_start, 1.75, np.pi, (straight(v * t_arc_start), arc(7.0, np.pi / 2)))
    agents.append(Agent("car-turn-left", "vehicle.car", car, Trajectory(path, SpeedProfile(v)), _color(rng)))

    # A bus (or truck) westbound in the outer lane.
    kind = "bus" if rng.random() < 0.5 else "truck"
    v = rng.uniform(6, 8)
    x0 = v * (t_x - rng.uniform(-2, 2))
    agents.append(
        Agent(
            kind,
            "vehicle.bus.rigid" if kind == "bus" else "vehicle.truck",
            SIZES[kind],
            _lane_drive(x0, 5.25, np.pi, v),
            (0, 200, 230) if kind == "bus" else _color(rng),
        )
    )

    # A car following the ego 15 m behind on the ego's own path and speed profile: moving, yet
    # still relative to the ego (a case ego-motion compensation must get right).
    agents.append(
        Agent(
            "car-following", "vehicle.car", car, Trajectory(ego.path, ego.speed, s_offset=-15.0), _color(rng)
        )
    )

    # Parked cars in the parking strips, spaced along the road.
    n_parked = int(rng.integers(cfg.n_parked[0], cfg.n_parked[1] + 1))
    slots = [(x, 8.0, np.pi) for x in np.arange(-90, -20, 7.0)] + [
        (x, -8.0, 0.0) for x in np.arange(-90, -20, 7.0)
    ]
    slots += [(x, 8.0, np.pi) for x in np.arange(20, 90, 7.0)]
    slots = [slot for slot in slots if not -53.0 < slot[0] < -12.0]  # where the parked rows stand
    for i, k in enumerate(rng.choice(len(slots), size=min(n_parked, len(slots)), replace=False)):
        x, y, yaw = slots[int(k)]
        agents.append(
            Agent(
                f"car-parked-{i}",
                "vehicle.car",
                car,
                stationary(x + rng.uniform(-1, 1), y, yaw),
                _color(rng),
                attribute_still="vehicle.parked",
            )
        )

    # Pedestrians: walking along the sidewalks, one crossing the main road, some standing.
    ped, n_ped = SIZES["pedestrian"], int(rng.integers(cfg.n_pedestrians[0], cfg.n_pedestrians[1] + 1))
    x_cross, v_cross = 25.0, rng.uniform(1.2, 1.5)
    t_start = t_x + 3.0 - 12.0  # crosses the ego's lane ~5 s before the ego reaches x = 25
    path = Path(
        x_cross,
        -11.0 - v_cross * t_start,
        np.pi / 2,
        (straight(22.0 + v_cross * t_start), arc(1.0, -np.pi / 2)),
    )
    agents.append(
        Agent(
            "ped-crossing",
            "human.pedestrian.adult",
            ped,
            Trajectory(path, SpeedProfile(v_cross)),
            _color(rng),
            "pedestrian.moving",
            "pedestrian.standing",
        )
    )
    for i in range(n_ped - 1):
        side = 1 if rng.random() < 0.5 else -1
        x0, heading = ego.path.x0 + rng.uniform(0, 150), (0.0 if rng.random() < 0.5 else np.pi)
        y0 = side * rng.uniform(9.6, 11.4)
        traj = (
            stationary(x0, y0, heading) if i % 3 == 2 else _lane_drive(x0, y0, heading, rng.uniform(1.0, 1.6))
        )
        agents.append(
            Agent(
                f"ped-{i}",
                "human.pedestrian.adult",
                ped,
                traj,
                _color(rng),
                "pedestrian.moving",
                "pedestrian.standing",
            )
        )

    # Cyclists on the cross road's outer edges, from far away.
    for i in range(int(rng.integers(cfg.n_cyclists[0], cfg.n_cyclists[1] + 1))):
        north = i % 2 == 0
        v = rng.uniform(4, 6)
        y0 = (-1 if north else 1) * rng.uniform(40, 90)
        traj = _lane_drive(6.3 if north else -6.3, y0, np.pi / 2 if north else -np.pi / 2, v)
        agents.append(cyclist(f"cyclist-{i}", traj))
    agents.extend(_street_cases(rng))
    layout.solids.extend(_low_obstacles())
    layout.terrain = _terrain(rng, cfg)
    return layout


def _terrain(rng: np.random.Generator, cfg: SynthConfig) -> Terrain:
    """Grades west and east of the crossing, the main road's crown and the curb, from ``cfg``'s ranges."""
    return Terrain(
        grade_west=float(rng.uniform(*cfg.road_grade)),
        grade_east=float(rng.uniform(*cfg.road_grade)),
        crown_m=float(rng.uniform(*cfg.crown_m)),
        curb_m=float(rng.uniform(*cfg.curb_m)),
    )


def _low_obstacles() -> list[Solid]:
    """The hedge along the park and the low wall along the yard, at the sidewalks' back edge."""
    (p0, p1), (y0, y1) = PARK_X, YARD_X
    return [
        Solid(((p0 + p1) / 2, 12.4), p1 - p0, 0.8, 1.2, 0.0, (60, 120, 50), kind="hedge"),
        Solid(((y0 + y1) / 2, -12.2), y1 - y0, 0.3, 0.9, 0.0, (150, 150, 160), kind="low-wall"),
    ]


def _street_cases(rng: np.random.Generator) -> list[Agent]:
    """The agents of the street cases (module docstring), all west of the crossing or beside it."""
    out: list[Agent] = []
    ped, car = SIZES["pedestrian"], SIZES["car"]
    for i in range(4):  # the row on the ego's side, facing east, 0.9 m gaps
        x = ROW_SOUTH_X0 + i * ROW_PITCH + rng.uniform(-0.2, 0.2)
        out.append(
            Agent(
                f"car-row-s-{i}",
                "vehicle.car",
                car,
                stationary(x, -8.0, 0.0),
                _color(rng),
                attribute_still="vehicle.parked",
                case="parked-row",
            )
        )
    for i in range(4):  # the far-side row, facing west
        x = ROW_NORTH_X0 + i * ROW_PITCH + rng.uniform(-0.2, 0.2)
        out.append(
            Agent(
                f"car-row-n-{i}",
                "vehicle.car",
                car,
                stationary(x, 8.0, np.pi),
                _color(rng),
                attribute_still="vehicle.parked",
                case="parked-row",
            )
        )
    # Behind the near row, on the raised sidewalk: two walking (one each way), one standing.
    row_end = ROW_SOUTH_X0 + 3 * ROW_PITCH
    walkers = (
        ("ped-behind-row-0", ROW_SOUTH_X0 - 4.0, -9.75, 0.0),
        ("ped-behind-row-1", row_end + 2.0, -10.35, np.pi),
    )
    for key, x0, y0, heading in walkers:
        out.append(
            Agent(
                key,
                "human.pedestrian.adult",
                ped,
                _lane_drive(x0, y0, heading, rng.uniform(1.1, 1.5)),
                _color(rng),
                "pedestrian.moving",
                "pedestrian.standing",
                case="behind-parked-car",
            )
        )
    out.append(
        Agent(
            "ped-behind-row-still",
            "human.pedestrian.adult",
            ped,
            stationary(ROW_SOUTH_X0 + 2 * ROW_PITCH, -11.0, np.pi / 2),
            _color(rng),
            "pedestrian.moving",
            "pedestrian.standing",
            case="behind-parked-car",
        )
    )
    # A taller car standing on the far sidewalk behind the second car of the far row.
    out.append(
        Agent(
            "car-behind-row",
            "vehicle.car",
            SIZES["suv"],
            stationary(ROW_NORTH_X0 + ROW_PITCH, 10.95, np.pi),
            _color(rng),
            attribute_still="vehicle.stopped",
            case="behind-parked-car",
        )
    )
    # People in the park behind the hedge and in the yard behind the low wall.
    (p0, p1), q1 = PARK_X, YARD_X[1]
    out.append(
        Agent(
            "ped-park-walking",
            "human.pedestrian.adult",
            ped,
            _lane_drive(p0 + 2.0, 14.5, 0.0, rng.uniform(1.0, 1.4)),
            _color(rng),
            "pedestrian.moving",
            "pedestrian.standing",
            case="behind-hedge",
        )
    )
    out.append(
        Agent(
            "ped-park-standing",
            "human.pedestrian.adult",
            ped,
            stationary((p0 + p1) / 2 + rng.uniform(-3, 3), 13.6, 0.0),
            _color(rng),
            "pedestrian.moving",
            "pedestrian.standing",
            case="behind-hedge",
        )
    )
    out.append(
        Agent(
            "ped-yard-walking",
            "human.pedestrian.adult",
            ped,
            _lane_drive(q1 - 2.0, -13.5, np.pi, rng.uniform(1.0, 1.4)),
            _color(rng),
            "pedestrian.moving",
            "pedestrian.standing",
            case="behind-low-wall",
        )
    )
    # Bicycles parked at the kerb, just behind the curb line, parallel to it.
    for i, (x, y, yaw) in enumerate(((-20.0, -9.4, 0.0), (-17.6, -9.4, 0.0), (-13.0, 9.3, np.pi))):
        out.append(
            Agent(
                f"bike-parked-{i}",
                "vehicle.bicycle",
                SIZES["bicycle"],
                stationary(x, y, yaw),
                _color(rng),
                "cycle.without_rider",
                "cycle.without_rider",
                case="parked-bicycle",
            )
        )
    return out

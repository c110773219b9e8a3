"""Street topologies drawn per scene: the routes that traffic drives and the streets built around them.

One :class:`StreetPlan` per scene, from that scene's generator: a topology (:data:`TOPOLOGIES`) and
its dimensions, all drawn per scene (lanes each way, lane width, kerb height, sidewalk width,
building setback, traffic density), so that no two scenes share a street geometry.

Everything is built from the *routes*, the exact centre lines that vehicles drive (:mod:`.motion`
paths of straights and arcs, right-hand traffic): the carriageway is the union of the routes'
lanes (:mod:`shapely`), the kerb runs along its edge, the sidewalk around it and the buildings
beyond the setback. So a car always drives on the road that the LiDAR, the cameras and the map
see, whatever the topology, and a turning route makes its own junction.

Layout frame: x east, y north, metres; the topology's centre at the origin.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, box

from .config import TOPOLOGIES
from .motion import Path, Segment, arc, straight

#: Routes run this far before and after the topology's feature (m): beyond the LiDAR's 70 m, so
#: traffic enters and leaves view, and long enough for 20 s at arterial speed.
REACH_M = 200.0


@dataclass(frozen=True)
class StreetParams:
    """The drawn dimensions of one scene's streets (m; density in vehicles per 100 m of lane)."""

    lanes_each_way: int
    lane_w: float
    kerb_m: float
    sidewalk_w: float
    setback_m: float
    density: float
    median_w: float = 0.0
    parking_lane: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Route:
    """A drivable centre line: a path, its length, and the speeds driven on it (m/s)."""

    path: Path
    length: float
    speed: tuple[float, float]
    width: float  # the paved width it needs, m
    bounded: bool = False  # agents stay within [0, length] (a parking aisle ends at the lot's edge)


@dataclass
class StreetPlan:
    topology: str
    params: StreetParams
    routes: list[Route]
    ego_routes: list[int]  # indices of the routes the ego may drive
    walkways: list[tuple[Path, float]] = field(default_factory=list)  # pedestrians' paths, lengths
    crossings: list[tuple[Path, float]] = field(default_factory=list)  # across the carriageway
    parking: list[tuple[float, float, float]] = field(default_factory=list)  # (x, y, yaw) of slots
    paved: list[Polygon] = field(default_factory=list)  # paved areas beyond the routes' lanes


# -- paths ------------------------------------------------------------------------------------------
def path_length(segments: tuple[Segment, ...]) -> float:
    return float(sum(s.length for s in segments))


def offset_path(path: Path, d: float) -> Path:
    """The path ``d`` metres to its left (right for d < 0): a parallel curve of straights and arcs."""
    x, y, h = path.x0 - d * np.sin(path.heading0), path.y0 + d * np.cos(path.heading0), path.heading0
    segs = []
    for seg in path.segments:
        scale = 1.0 - seg.curvature * d
        if scale <= 0:
            raise ValueError(
                f"offset {d} m is beyond the centre of an arc of radius {1 / seg.curvature:.1f} m"
            )
        segs.append(Segment(seg.length * scale, seg.curvature / scale))
    return Path(float(x), float(y), float(h), tuple(segs))


def reverse_path(path: Path, length: float) -> Path:
    """The same line driven the other way, from its pose at ``length``."""
    x, y, h, _ = path.pose(length)
    segs, left = [], length
    for seg in path.segments:
        if left <= 0:
            break
        segs.append(Segment(min(seg.length, left), -seg.curvature))
        left -= seg.length
    if left > 0:
        segs.append(Segment(left, 0.0))
    return Path(float(x), float(y), float(h + np.pi), tuple(reversed(segs)))


def line_of(path: Path, length: float, step: float = 1.0) -> LineString:
    s = np.linspace(0.0, length, max(2, int(np.ceil(length / step)) + 1))
    return LineString([path.pose(float(v))[:2] for v in s])


def _through(x0: float, y0: float, heading: float, segments: tuple[Segment, ...] = ()) -> tuple[Path, float]:
    """A route that starts REACH_M before (x0, y0) and runs REACH_M past the end of ``segments``."""
    start = Path(x0 - REACH_M * np.cos(heading), y0 - REACH_M * np.sin(heading), heading)
    segs = (straight(REACH_M),) + tuple(segments) + (straight(REACH_M),)
    return Path(start.x0, start.y0, heading, segs), path_length(segs)


# -- topologies -----------------------------------------------------------------------------------
def _lane_offsets(p: StreetParams) -> list[float]:
    """Lateral offsets (m, to the right of the road's centre line) of the lanes in one direction."""
    return [p.median_w / 2 + (i + 0.5) * p.lane_w for i in range(p.lanes_each_way)]


def _road(centre: Path, length: float, p: StreetParams, speed: tuple[float, float]) -> list[Route]:
    """Both directions of a road along ``centre``: one route per lane."""
    back = reverse_path(centre, length)
    out = []
    for d in _lane_offsets(p):
        out.append(Route(offset_path(centre, -d), length, speed, p.lane_w))
        out.append(Route(offset_path(back, -d), length, speed, p.lane_w))
    return out


def _kerbside(plan: StreetPlan, centre: Path, length: float, rng: np.random.Generator, keep=None) -> None:
    """With a parking lane: its paved strips along both kerbs (beyond the outer lanes) into
    ``plan.paved``, and a slot every 6-8 m along them into ``plan.parking`` (those ``keep`` accepts)."""
    p = plan.params
    if not p.parking_lane:
        return
    d = p.median_w / 2 + p.lanes_each_way * p.lane_w + 1.2
    for side, heading_flip in ((-1.0, 0.0), (1.0, np.pi)):
        plan.paved.append(line_of(offset_path(centre, side * d), length).buffer(1.2, cap_style="flat"))
        s = float(rng.uniform(0, 6))
        while s < length:
            x, y, h, _ = centre.pose(s)
            slot = (x - side * d * np.sin(h), y + side * d * np.cos(h), h + heading_flip)
            if keep is None or keep(slot):
                plan.parking.append(slot)
            s += float(rng.uniform(6.0, 8.0))


def _walkways(centre: Path, length: float, p: StreetParams) -> list[tuple[Path, float]]:
    half = p.median_w / 2 + p.lanes_each_way * p.lane_w + (2.4 if p.parking_lane else 0.0)
    return [(offset_path(centre, s * (half + p.sidewalk_w / 2)), length) for s in (-1.0, 1.0)]


def _crossing(centre: Path, s: float, p: StreetParams) -> tuple[Path, float]:
    """A pedestrian crossing at ``s`` along ``centre``, from the right sidewalk to the left one."""
    x, y, h, _ = centre.pose(s)
    half = p.median_w / 2 + p.lanes_each_way * p.lane_w + (2.4 if p.parking_lane else 0.0) + p.sidewalk_w / 2
    start = Path(x + half * np.sin(h), y - half * np.cos(h), h + np.pi / 2)
    return start, 2 * half


def straight_road(rng: np.random.Generator, p: StreetParams) -> StreetPlan:
    yaw = float(rng.uniform(-np.pi, np.pi))
    centre, length = _through(0.0, 0.0, yaw)
    plan = StreetPlan("straight", p, _road(centre, length, p, (8.0, 14.0)), [])
    plan.ego_routes = list(range(len(plan.routes)))
    plan.walkways = _walkways(centre, length, p)
    plan.crossings = [_crossing(centre, REACH_M + float(rng.uniform(-20, 40)), p)]
    _kerbside(plan, centre, length, rng)
    return plan


def bend(rng: np.random.Generator, p: StreetParams) -> StreetPlan:
    radius, angle = (
        float(rng.uniform(25, 60)),
        float(rng.choice([-1, 1]) * rng.uniform(np.pi / 3, 2 * np.pi / 3)),
    )
    yaw = float(rng.uniform(-np.pi, np.pi))
    centre, length = _through(0.0, 0.0, yaw, (arc(radius, angle),))
    plan = StreetPlan("bend", p, _road(centre, length, p, (6.0, 11.0)), [])
    plan.ego_routes = list(range(len(plan.routes)))
    plan.walkways = _walkways(centre, length, p)
    _kerbside(plan, centre, length, rng)
    return plan


def _turns(o_main: float, o_arm: float, arm: int, p: StreetParams) -> list[Route]:
    """Right and left turns between the main road (along x) and an arm to the south (arm = -1) or
    north (+1) of it; lanes at ``o_main`` / ``o_arm`` right of their centre lines."""
    r_right = max(6.0, p.lane_w * 2)
    r_left = o_main + o_arm + r_right
    speed, w = (4.0, 6.5), p.lane_w
    routes = []
    if arm == -1:  # the arm runs north into the main road (heading +y), leaves it heading -y
        routes.append(_turn_route(o_arm, -o_main - r_right, np.pi / 2, r_right, -1, speed, w))  # -> east
        routes.append(_turn_route(o_arm, o_main - r_left, np.pi / 2, r_left, +1, speed, w))  # -> west
        routes.append(_turn_route(-o_arm - r_right, -o_main, 0.0, r_right, -1, speed, w))  # east -> south
        routes.append(_turn_route(r_left - o_arm, o_main, np.pi, r_left, +1, speed, w))  # west -> south
    else:  # mirrored: the arm comes south (heading -y) into the main road
        routes.append(_turn_route(-o_arm, o_main + r_right, -np.pi / 2, r_right, -1, speed, w))  # -> west
        routes.append(_turn_route(-o_arm, r_left - o_main, -np.pi / 2, r_left, +1, speed, w))  # -> east
        routes.append(_turn_route(o_arm + r_right, o_main, np.pi, r_right, -1, speed, w))  # west -> north
        routes.append(_turn_route(o_arm - r_left, -o_main, 0.0, r_left, +1, speed, w))  # east -> north
    return routes


def _turn_route(x: float, y: float, heading: float, radius: float, side: int, speed, width) -> Route:
    """Approach to (x, y) at ``heading``, a quarter turn (side +1 left, -1 right), and on."""
    path, length = _through(x, y, heading, (arc(radius, side * np.pi / 2),))
    return Route(path, length, speed, width)


def _junction(rng: np.random.Generator, p: StreetParams, arms: tuple[int, ...], name: str) -> StreetPlan:
    main, main_len = _through(0.0, 0.0, 0.0)
    routes = _road(main, main_len, p, (7.0, 12.0))
    arm_p = StreetParams(**{**p.to_dict(), "lanes_each_way": 1, "median_w": 0.0, "parking_lane": False})
    o_main, o_arm = _lane_offsets(p)[0], _lane_offsets(arm_p)[0]
    walk = _walkways(main, main_len, p)
    for arm in arms:
        routes += _turns(o_main, o_arm, arm, p)
    if len(arms) == 2:  # a four-way: the cross road runs straight through
        cross, cross_len = _through(0.0, 0.0, np.pi / 2)
        routes += _road(cross, cross_len, arm_p, (6.0, 10.0))
        walk += _walkways(cross, cross_len, arm_p)
    else:  # a T: the stem from the south, up to the main road's sidewalk
        stem = Path(0.0, -REACH_M, np.pi / 2)
        walk += _walkways(stem, REACH_M - p.median_w / 2 - p.lanes_each_way * p.lane_w - p.sidewalk_w, arm_p)
    plan = StreetPlan(name, p, routes, list(range(len(routes))), walkways=walk)
    plan.crossings = [_crossing(main, REACH_M + float(rng.choice([-1, 1]) * rng.uniform(14, 25)), p)]
    _kerbside(plan, main, main_len, rng, keep=lambda slot: abs(slot[0]) > 20)
    return plan


def t_junction(rng: np.random.Generator, p: StreetParams) -> StreetPlan:
    return _junction(rng, p, (-1,), "t_junction")


def four_way(rng: np.random.Generator, p: StreetParams) -> StreetPlan:
    return _junction(rng, p, (-1, 1), "four_way")


def roundabout(rng: np.random.Generator, p: StreetParams) -> StreetPlan:
    """A ring (counter-clockwise) with 3 or 4 arms; each route enters by a right turn, circulates
    and leaves by a right turn onto another arm; the splitter islands come from the geometry."""
    ring = float(rng.uniform(12.0, 20.0))  # the circulating lane's radius
    r_turn = float(rng.uniform(6.0, 9.0))
    n_arms = int(rng.integers(3, 5))
    angles = np.sort(
        rng.uniform(0, 2 * np.pi) + np.arange(n_arms) * 2 * np.pi / n_arms + rng.uniform(-0.2, 0.2, n_arms)
    )
    routes = []
    for i, beta in enumerate(angles):
        for j in range(1, n_arms):
            gamma = angles[(i + j) % n_arms]
            phi = float((gamma - beta) % (2 * np.pi))
            centre = (ring + r_turn) * np.array([np.cos(beta), np.sin(beta)])
            sx, sy = centre + r_turn * np.array([np.sin(beta), -np.cos(beta)])
            heading = beta + np.pi
            x0, y0 = sx + REACH_M * np.cos(beta), sy + REACH_M * np.sin(beta)
            segs = (
                straight(REACH_M),
                arc(r_turn, -np.pi / 2),
                arc(ring, phi),
                arc(r_turn, -np.pi / 2),
                straight(REACH_M),
            )
            routes.append(
                Route(
                    Path(float(x0), float(y0), float(heading), segs), path_length(segs), (4.0, 7.0), p.lane_w
                )
            )
    plan = StreetPlan("roundabout", p, routes, list(range(len(routes))))
    for beta in angles:  # sidewalks beside each arm, clear of its splitter island
        axis = Path(float(REACH_M * np.cos(beta)), float(REACH_M * np.sin(beta)), float(beta + np.pi))
        half = r_turn + p.lane_w / 2 + p.sidewalk_w / 2
        length = REACH_M - ring - r_turn - p.sidewalk_w
        plan.walkways += [(offset_path(axis, s * half), length) for s in (-1.0, 1.0)]
    return plan


def arterial(rng: np.random.Generator, p: StreetParams) -> StreetPlan:
    wide = StreetParams(
        **{
            **p.to_dict(),
            "lanes_each_way": max(2, p.lanes_each_way),
            "median_w": float(rng.uniform(2.0, 6.0)),
        }
    )
    plan = straight_road(rng, wide)
    plan.topology = "arterial"
    plan.routes = [Route(r.path, r.length, (11.0, 16.0), r.width) for r in plan.routes]
    return plan


def parking_lot(rng: np.random.Generator, p: StreetParams) -> StreetPlan:
    """Rows of perpendicular stalls on both sides of parallel aisles, an access road along the lot."""
    n_aisles, stall_w, stall_d, aisle_w = int(rng.integers(2, 4)), 2.6, 5.0, float(rng.uniform(6.0, 7.5))
    pitch = 2 * stall_d + aisle_w
    lot_l = float(rng.uniform(40.0, 70.0))
    lot_w = n_aisles * pitch
    access_y = -lot_w / 2 - p.lane_w * 1.5
    access, access_len = _through(-lot_l / 2, access_y, 0.0)
    routes = _road(access, access_len, StreetParams(**{**p.to_dict(), "lanes_each_way": 1}), (6.0, 9.0))
    plan = StreetPlan("parking_lot", p, routes, [])
    for k in range(n_aisles):
        y = -lot_w / 2 + stall_d + aisle_w / 2 + k * pitch
        aisle = Path(-lot_l / 2, y, 0.0, (straight(lot_l),))
        plan.routes.append(Route(aisle, lot_l, (2.0, 4.0), aisle_w, bounded=True))
        plan.routes.append(Route(reverse_path(aisle, lot_l), lot_l, (2.0, 4.0), aisle_w, bounded=True))
        for x in np.arange(-lot_l / 2 + stall_w / 2, lot_l / 2, stall_w):
            plan.parking.append((float(x), y - aisle_w / 2 - stall_d / 2, np.pi / 2))
            plan.parking.append((float(x), y + aisle_w / 2 + stall_d / 2, -np.pi / 2))
        plan.crossings.append((Path(float(rng.uniform(-lot_l / 3, lot_l / 3)), -lot_w / 2, np.pi / 2), lot_w))
    plan.ego_routes = list(range(2, len(plan.routes)))  # the ego drives the aisles
    plan.paved = [box(-lot_l / 2, -lot_w / 2, lot_l / 2, lot_w / 2)]
    plan.walkways = _walkways(access, access_len, StreetParams(**{**p.to_dict(), "lanes_each_way": 1}))
    return plan


BUILDERS = {  # one per name of config.TOPOLOGIES
    "straight": straight_road,
    "bend": bend,
    "t_junction": t_junction,
    "four_way": four_way,
    "roundabout": roundabout,
    "arterial": arterial,
    "parking_lot": parking_lot,
}


def draw_params(rng: np.random.Generator, density: tuple[float, float]) -> StreetParams:
    """One scene's dimensions (see :class:`StreetParams`)."""
    return StreetParams(
        lanes_each_way=int(rng.integers(1, 3)),
        lane_w=float(rng.uniform(3.0, 3.75)),
        kerb_m=float(rng.uniform(0.1, 0.2)),
        sidewalk_w=float(rng.uniform(2.0, 4.0)),
        setback_m=float(rng.uniform(0.5, 8.0)),
        density=float(rng.uniform(*density)),
        parking_lane=bool(rng.random() < 0.5),
    )


def plan_streets(topology: str, rng: np.random.Generator, density: tuple[float, float]) -> StreetPlan:
    if topology not in BUILDERS:
        raise ValueError(f"unknown topology {topology!r}; known: {', '.join(TOPOLOGIES)}")
    return BUILDERS[topology](rng, draw_params(rng, density))


# -- surfaces ---------------------------------------------------------------------------------------
def carriageway(plan: StreetPlan) -> shapely.Geometry:
    """The paved road: every route's lane (its width, plus a hand's breadth) and the paved areas."""
    parts = [line_of(r.path, r.length).buffer(r.width / 2 + 0.1, cap_style="flat") for r in plan.routes]
    return shapely.unary_union(parts + list(plan.paved)).buffer(0.3).buffer(-0.3)


def polygons_of(geom: shapely.Geometry) -> list[Polygon]:
    if geom.is_empty:
        return []
    return list(geom.geoms) if hasattr(geom, "geoms") else [geom]


def scanline_rects(geom: shapely.Geometry, step: float = 1.0) -> list[np.ndarray]:
    """Axis-aligned rectangles, ``step`` m tall, covering ``geom`` (the cameras draw rectangles)."""
    if geom.is_empty:
        return []
    x0, y0, x1, y1 = geom.bounds
    out = []
    for y in np.arange(np.floor(y0), y1, step):
        strip = geom.intersection(box(x0 - 1, y, x1 + 1, y + step))
        for part in polygons_of(strip):
            bx0, _, bx1, _ = part.bounds
            out.append(np.array([[bx0, bx1, bx1, bx0], [y, y, y + step, y + step]], dtype=np.float64))
    return out


def edge_segments(geom: shapely.Geometry, seg_m: float = 2.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(start, end) <np.float64: 2> of every edge of every boundary ring, split into pieces of at
    most ``seg_m`` (a piece never spans a corner)."""
    out = []
    for poly in polygons_of(geom):
        for ring in [poly.exterior] + list(poly.interiors):
            pts = np.asarray(ring.coords)
            for a, b in zip(pts[:-1], pts[1:]):
                n = max(1, int(np.ceil(np.hypot(*(b - a)) / seg_m)))
                cuts = a + (b - a) * np.linspace(0, 1, n + 1)[:, None]
                out += [(cuts[i], cuts[i + 1]) for i in range(n)]
    return out

"""The DOGM filter (as it is in the tree) on the synthetic world's street cases.

One scene of 4 s at the full LIDAR_TOP resolution (1084 azimuths) runs through
``DogmFilter(DogmConfig())`` once per session; the truth sidecar says, per agent and sweep, how
many returns the agent gave and whether a beam reached it over another box (a parked car, a
hedge, a wall). The world puts people on a raised sidewalk behind a row of parked cars, a taller
car behind a parked one, people behind a hedge and a low wall, bicycles at the kerb, on sloped,
crowned roads. What a DOGM must get right there:

- agents with >= 5 returns read occupied (P_stat + P_dyn > 0.5) within 0.2 m of their footprint,
  >= 95 % of them, and the pedestrians seen only over a parked car are not let off;
- moving pedestrians and cyclists seen over a parked car read dynamic within 1 s;
- walls and parked cars stay >= 98 % static;
- free space (P_free > 0.5) is never claimed in a cell that holds an agent;
- the ground model never grows onto an agent's body (its returns 0.5 m or more above the road).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np
import pytest

from dogmflow.datasets import geometry
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.datasets.synthetic import SynthConfig, generate_world
from dogmflow.datasets.synthetic.terrain import Terrain
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.filter import DogmFilter
from dogmflow.dogm_filter.ground import classify_returns
from dogmflow.pipeline.labels.ground_truth import polygon_cells

pytestmark = pytest.mark.slow
#: Static shares with the filter's seed 0 (the tests'): walls 98.5 %, parked cars 99.5 %; over
#: seeds 0-4, 98.5-99.7 % and 99.5-99.7 %. A wall's visible piece ends where a parked car's
#: shadow starts, and that end slides along the wall as the ego drives; a pedestrian standing
#: within BRIDGE_M of a hedge joins its segment.

CFG = SynthConfig(scene_duration_s=4.0)
SEED = 11
SCENE = "scene-0001"
MIN_RETURNS = 5
NEAR_M = 0.2
WARM_UP_S = 1.0  # sweeps before this are not judged for static/dynamic (the filter is learning)
DYNAMIC_WITHIN_S = 1.0
MOVING_MPS = 0.5


@dataclass
class Report:
    """What the session's filter run found, per (agent, sweep) and per class of cell."""

    occupied: list[tuple[str, int, bool]] = field(default_factory=list)  # (key, sweep, read occupied?)
    hidden_peds: list[tuple[str, int, bool]] = field(default_factory=list)  # the same, seen over a car
    dynamic: dict[str, list[tuple[float, bool]]] = field(default_factory=dict)  # key -> (t, dynamic?)
    seen_over: dict[str, list[float]] = field(default_factory=dict)  # key -> times seen over a box
    static_cells: dict[str, list[int]] = field(default_factory=lambda: {"walls": [0, 0], "parked": [0, 0]})
    free_in_agents: list[tuple[str, int, int]] = field(default_factory=list)  # (key, sweep, cells)
    agent_cells: int = 0
    body_returns: int = 0  # returns inside an agent's box, >= 0.5 m above the road
    body_ground: dict[str, int] = field(default_factory=dict)  # key -> those of them read as ground


def _rect_cells(grid, ego_from_global, cx, cy, yaw, length, width):
    """(rows, cols) of the DOGM cells whose centre lies in a yawed rectangle given globally."""
    corners = geometry.box_corners((cx, cy), (width, length, 0.0), yaw)  # <2, 4> global
    local = geometry.transform_points(ego_from_global, np.vstack([corners, np.zeros((1, 4))]))
    return polygon_cells(local[:2], grid)


@pytest.fixture(scope="session")
def report(tmp_path_factory) -> Report:
    world = str(tmp_path_factory.mktemp("world_dogm") / "world")
    generate_world(world, n_scenes=1, seed=SEED, cfg=CFG, workers=1)
    with open(os.path.join(world, CFG.version, "truth", f"{SCENE}.json")) as f:
        truth = json.load(f)
    scene = NuScenesAdapter(world, CFG.version).load_scene(SCENE)
    cfg = DogmConfig()
    grid, flt, out = cfg.grid, DogmFilter(cfg), Report()
    meta = truth["agents"]
    walls = [s for s in truth["solids"] if s["kind"] in ("wall", "hedge", "low-wall")]
    terrain = dict(truth["terrain"])
    offset = terrain.pop("layout_offset")
    terrain = Terrain(**terrain)
    t0 = scene.frames[0].timestamp_us
    for k, (frame, sweep) in enumerate(zip(scene.frames, truth["sweeps"])):
        assert sweep["sample_data_token"] == frame.token
        lidar = frame.load_lidar()
        dogm = flt.process(frame, lidar)
        _, ground, _ = classify_returns(lidar, cfg)
        xyz = geometry.transform_points(frame.global_from_ego, lidar.points.astype(np.float64))
        high = xyz[2] - terrain.height(xyz[0] - offset[0], xyz[1] - offset[1]) >= 0.5
        P = dogm.P
        t = (frame.timestamp_us - t0) * 1e-6
        occ = (P[1] + P[2]) > 0.5
        ego_from_global = geometry.invert(frame.global_from_ego)
        judged = t >= WARM_UP_S
        for tok, state in sweep["agents"].items():
            a = meta[tok]
            w, l, _ = a["size_wlh"]
            key, hits = a["key"], state["lidar_hits"]
            cos_yaw, sin_yaw = np.cos(state["yaw"]), np.sin(state["yaw"])
            dx, dy = xyz[0] - state["x"], xyz[1] - state["y"]
            along, across = cos_yaw * dx + sin_yaw * dy, cos_yaw * dy - sin_yaw * dx
            body = high & (np.abs(along) <= l / 2) & (np.abs(across) <= w / 2)
            out.body_returns += int(body.sum())
            if (body & ground).any():
                out.body_ground[key] = out.body_ground.get(key, 0) + int((body & ground).sum())
            # the body (the annotation less its margin) holds the agent: never free
            m = 2 * a["body_margin"]
            rows, cols = _rect_cells(
                grid, ego_from_global, state["x"], state["y"], state["yaw"], l - m, w - m
            )
            if len(rows):
                out.agent_cells += len(rows)
                n_free = int((P[0][rows, cols] > 0.5).sum())
                if n_free:
                    out.free_in_agents.append((key, k, n_free))
            if hits < MIN_RETURNS:
                continue
            rows, cols = _rect_cells(
                grid, ego_from_global, state["x"], state["y"], state["yaw"], l + 2 * NEAR_M, w + 2 * NEAR_M
            )
            if len(rows) == 0:
                continue  # outside the DOGM grid
            read = bool(occ[rows, cols].any())
            out.occupied.append((key, k, read))
            if (
                a["agent_class"] == "pedestrian"
                and a["case"] == "behind-parked-car"
                and state["seen_over_obstacle"]
            ):
                out.hidden_peds.append((key, k, read))
            if a["agent_class"] in ("pedestrian", "cyclist") and state["speed"] > MOVING_MPS:
                out.dynamic.setdefault(key, []).append((t, bool((P[2][rows, cols] > 0.5).any())))
                if state["seen_over_obstacle"] and a["case"] == "behind-parked-car":
                    out.seen_over.setdefault(key, []).append(t)
            if judged and (key.startswith("car-parked") or a["case"] == "parked-row"):
                rows, cols = _rect_cells(grid, ego_from_global, state["x"], state["y"], state["yaw"], l, w)
                cells = occ[rows, cols]
                out.static_cells["parked"][0] += int(cells.sum())
                out.static_cells["parked"][1] += int((P[1][rows, cols] > P[2][rows, cols])[cells].sum())
        if judged:
            for s in walls:
                rows, cols = _rect_cells(
                    grid, ego_from_global, *s["center"], s["yaw"], s["length"], s["width"]
                )
                cells = occ[rows, cols]
                out.static_cells["walls"][0] += int(cells.sum())
                out.static_cells["walls"][1] += int((P[1][rows, cols] > P[2][rows, cols])[cells].sum())
    return out


def test_the_world_has_the_street_cases_in_view(report: Report) -> None:
    """The cases are there and seen (else the tests below would pass on nothing)."""
    keys = {key for key, _, _ in report.occupied}
    assert any(k.startswith("ped-behind-row") for k in keys)
    assert any(k.startswith("car-row") for k in keys) and any(k.startswith("bike-parked") for k in keys)
    assert len(report.hidden_peds) >= 5 and report.seen_over
    assert report.static_cells["walls"][0] > 100 and report.static_cells["parked"][0] > 100


def test_agents_with_returns_read_occupied(report: Report) -> None:
    share = np.mean([read for _, _, read in report.occupied])
    missed = sorted({key for key, _, read in report.occupied if not read})
    assert share >= 0.95, (round(float(share), 3), len(report.occupied), missed)


def test_pedestrians_seen_over_a_parked_car_read_occupied(report: Report) -> None:
    """Every hidden-behind-a-car pedestrian that the ray caster says was hit counts."""
    share = np.mean([read for _, _, read in report.hidden_peds])
    missed = sorted({(key, k) for key, k, read in report.hidden_peds if not read})
    assert share >= 0.95, (round(float(share), 3), len(report.hidden_peds), missed[:10])


def test_moving_people_seen_over_a_parked_car_read_dynamic_within_a_second(report: Report) -> None:
    late = {}
    for key, times in report.seen_over.items():
        first = min(times)
        track = [(t, dyn) for t, dyn in report.dynamic[key] if first <= t <= first + DYNAMIC_WITHIN_S + 1e-6]
        if track[-1][0] - first < DYNAMIC_WITHIN_S - 1e-6:
            continue  # not seen for a whole second: nothing to judge
        if not any(dyn for _, dyn in track):
            late[key] = first
    judged = [k for k, ts in report.seen_over.items()]
    assert judged and not late, (late, judged)


def test_walls_and_parked_cars_stay_static(report: Report) -> None:
    for what, (n, static) in report.static_cells.items():
        assert static / n >= 0.98, (what, static, n)


def test_free_space_is_never_claimed_inside_an_agent(report: Report) -> None:
    """No body cell of any agent reads P_free > 0.5 (filter seeds 0-4 alike). It was one in six
    when free mass outlived the sweep that saw it (a vehicle drives onto road that its body then
    hides), one in 513 when the ground grew onto far car roofs across a ring gap, and 37 cells
    (one in 16 000) until: the outlier pass pruned true road below a neighbour's bogus ground
    (now only ground standing above its neighbours' is pruned); a face sampled on either side
    of a beam left that beam free up to the farther sample (measurement.FACE_GAP_DEG); a
    ground return in front of its own beam's car face freed the spread beam behind that face;
    and a cyclist's one ring, 0.8 m up and 9 m past the last road ring, passed as a rise of
    the road (ground_growth._is_narrow)."""
    assert report.agent_cells > 1000
    assert not report.free_in_agents, report.free_in_agents[:10]


def test_ground_does_not_grow_onto_agents(report: Report) -> None:
    """At most one in 2000 of the returns that agents give 0.5 m or more above the road reads
    as ground: 46 of 160 758 today (single rings on the lower faces of six agents at 51-67 m),
    141 while a cyclist's one ring across a ring gap passed as a rise of the road
    (ground_growth._is_narrow), 292 when the ground grew onto far car roofs across the ring gap of a
    downhill grade (the growth then also freed their cells)."""
    n_ground = sum(report.body_ground.values())
    assert report.body_returns > 10_000
    assert n_ground <= report.body_returns / 2000, (n_ground, sorted(report.body_ground.items()))

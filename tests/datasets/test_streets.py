"""The procedural streets (datasets/synthetic/streets.py, procedural.py): geometry and population."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import shapely
from shapely import STRtree
from shapely.geometry import Polygon

from dogmflow.datasets import geometry
from dogmflow.datasets.synthetic.config import TOPOLOGIES, SynthConfig
from dogmflow.datasets.synthetic.layout import SIZES, WORLD_HALF
from dogmflow.datasets.synthetic.motion import Path, arc, straight
from dogmflow.datasets.synthetic.procedural import CHECK_STEP_S, build_procedural_scene
from dogmflow.datasets.synthetic.streets import carriageway, offset_path, plan_streets, reverse_path

CFG = SynthConfig(scene_duration_s=8.0)


def test_an_offset_arc_keeps_its_centre_and_a_reversed_path_retraces_it():
    path = Path(0.0, 0.0, 0.0, (straight(10.0), arc(20.0, np.pi / 2), straight(5.0)))
    left = offset_path(path, 3.0)  # inside the left turn: radius 17
    assert left.segments[1].curvature == pytest.approx(1 / 17.0)
    assert left.segments[1].length == pytest.approx(17.0 * np.pi / 2)
    x, y, h, _ = left.pose(10.0 + 17.0 * np.pi / 2)
    assert (x, y) == pytest.approx((10.0 + 17.0, 20.0 - 0.0), abs=1e-9) and h == pytest.approx(np.pi / 2)
    length = 15.0 + 20.0 * np.pi / 2
    back = reverse_path(path, length)
    for s in (0.0, 7.0, 25.0, length):
        x0, y0, h0, _ = path.pose(s)
        x1, y1, h1, _ = back.pose(length - s)
        assert (x1, y1) == pytest.approx((x0, y0), abs=1e-9)
        assert np.cos(h1 - h0) == pytest.approx(-1.0)


@pytest.fixture(scope="module", params=TOPOLOGIES)
def scene(request):
    topology = request.param
    index = TOPOLOGIES.index(topology)
    layout = build_procedural_scene(
        f"s{index}", topology, np.random.default_rng([5, index, 0]), CFG, WORLD_HALF
    )
    road = shapely.unary_union(layout.drivable)
    return topology, layout, road


def _track(traj, duration: float) -> np.ndarray:
    return np.array(
        [[(s := traj.state(float(t)))["x"], s["y"]] for t in np.arange(0, duration + 1e-9, CHECK_STEP_S)]
    )


def test_every_topology_has_traffic_people_and_its_street(scene):
    topology, layout, road = scene
    assert layout.street["topology"] == topology and road.area > 1000
    kinds = {a.agent_class.value for a in layout.agents}
    assert {"vehicle", "pedestrian"} <= kinds
    moving = [a for a in layout.agents if a.agent_class.value == "vehicle" and a.trajectory.speed.v0 > 0]
    assert len(moving) >= 2
    assert any(s.kind == "kerb" for s in layout.solids) and any(s.kind == "building" for s in layout.solids)


def test_the_ego_and_the_traffic_drive_on_the_carriageway(scene):
    _, layout, road = scene
    grown = road.buffer(0.5)
    for traj in [layout.ego] + [
        a.trajectory for a in layout.agents if a.key.startswith(("car-", "bus", "truck"))
    ]:
        if traj.speed.v0 == 0:
            continue
        inside = [
            grown.contains(shapely.Point(*p))
            for p in _track(traj, CFG.scene_duration_s)
            if np.abs(p).max() < WORLD_HALF - 5
        ]
        assert all(inside)


def test_no_two_agents_ever_overlap(scene):
    """Their footprints (shapely boxes, independent of the generator's circles) at every step."""
    _, layout, _ = scene
    bodies = [(layout.ego, SIZES["car"])] + [(a.trajectory, a.size_wlh) for a in layout.agents]
    for t in np.arange(0, CFG.scene_duration_s + 1e-9, 0.5):
        boxes = []
        for traj, (w, length, _) in bodies:
            st = traj.state(float(t))
            boxes.append(Polygon(geometry.box_corners((st["x"], st["y"]), (w, length, 0.0), st["yaw"]).T))
        tree = STRtree(boxes)
        for i, j in zip(*tree.query(boxes, predicate="intersects")):
            assert i == j, f"t = {t}: {i} and {j} overlap"


def test_kerbs_sit_beside_the_road_and_buildings_off_it(scene):
    _, layout, road = scene
    for s in layout.solids:
        centre = shapely.Point(*s.center)
        assert not road.buffer(-0.05).contains(centre), s.kind
        if s.kind == "building":
            assert road.distance(centre) > s.width / 2


def test_each_scene_draws_its_own_street():
    seen = set()
    for i in range(6):
        plan = plan_streets("straight", np.random.default_rng([0, i, 0]), (1.0, 3.0))
        seen.add(tuple(sorted(plan.params.to_dict().items())))
        assert carriageway(plan).area > 0
    assert len(seen) == 6
    with pytest.raises(ValueError, match="unknown topology 'spiral'"):
        plan_streets("spiral", np.random.default_rng(0), (1.0, 3.0))


@pytest.mark.slow  # 7 scenes of 2 s: about 15 s
def test_a_world_of_every_topology_loads_in_the_devkit_with_its_maps_and_held_out_layouts(tmp_path):
    from nuscenes.nuscenes import NuScenes

    from dogmflow.datasets.synthetic import generate_world
    from dogmflow.datasets.synthetic.world import held_out_by_layout, scene_streets

    cfg = SynthConfig.small(scene_duration_s=2.0, n_azimuth=180, topologies=TOPOLOGIES)
    summary = generate_world(str(tmp_path), n_scenes=len(TOPOLOGIES), seed=1, cfg=cfg, workers=1)
    nusc = NuScenes(version=cfg.version, dataroot=str(tmp_path), verbose=False)
    assert [s["description"].split(",")[0] for s in nusc.scene] == [f"synthetic {t}" for t in TOPOLOGIES]
    assert len(nusc.map) == len(TOPOLOGIES)  # one drivable-area raster per procedural scene
    for record in nusc.map:
        mask = cv2.imread(str(tmp_path / record["filename"]), cv2.IMREAD_GRAYSCALE)
        assert mask is not None and 0 < (mask == 255).mean() < 0.2
    streets = scene_streets(str(tmp_path), cfg.version)
    assert [streets[s]["topology"] for s in summary.scenes] == list(TOPOLOGIES)
    assert held_out_by_layout(streets, summary.splits)
    crossing = {s: {"topology": "crossing"} for s in summary.scenes}
    assert not held_out_by_layout(crossing, summary.splits)  # one fixed geometry in both splits

"""Ground removal and the LiDAR inverse sensor model (dogm_filter.ground, dogm_filter.measurement).

Three worlds: the real nuScenes sweep of the realdata slice (boxes as truth for occupied and
free), the synthetic world (exact solids: shadows, max range), and LiDAR-like point sets on a
tilted plane and an uneven road (ground that a fixed z threshold gets wrong). Pictures of the
measurement grids land in $DOGMFLOW_TEST_ARTIFACTS, default <tmp>/dogmflow-test-artifacts/
(R = unknown, G = occupied, B = free).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import ARTIFACTS, SENSOR, cast_hdl32, footprint_mask, lidar_sweep, ray_entry

from dogmflow.datasets import geometry
from dogmflow.datasets.categories import AgentClass
from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.datasets.records import LidarSweep
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.filter import DogmFilter
from dogmflow.dogm_filter.ground import classify_returns, ego_box_mask, fit_ground, height_above_ground
from dogmflow.dogm_filter.measurement import measurement_grid


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def save_picture(name: str, m_occ: np.ndarray, m_free: np.ndarray) -> Path:
    """R = unknown, G = occupied, B = free (uint8 RGB, written as PNG)."""
    rgb = np.stack([1.0 - m_occ - m_free, m_occ, m_free], axis=-1)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / name
    cv2.imwrite(str(path), cv2.cvtColor(np.clip(rgb * 255.0, 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
    return path


def sample_segment(grid: GridSpec, a, b, step: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Cells (r, c) every `step` m from a to b (metres, ego frame), inside the grid only."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(int(np.linalg.norm(b - a) / step), 1)
    t = np.linspace(0.0, 1.0, n + 1)
    xy = a[:, None] + (b - a)[:, None] * t
    r, c, inside = grid.cell_index(xy[0], xy[1])
    return r[inside], c[inside]


def in_ego_box(cfg: DogmConfig, x, y) -> np.ndarray:
    x, y = np.asarray(x), np.asarray(y)
    return (
        (x >= cfg.ego_box_x[0]) & (x <= cfg.ego_box_x[1]) & (y >= cfg.ego_box_y[0]) & (y <= cfg.ego_box_y[1])
    )


def check_masses(m_occ: np.ndarray, m_free: np.ndarray, cfg: DogmConfig) -> None:
    eps = np.float32(cfg.mass_eps)
    assert m_occ.shape == m_free.shape == cfg.grid.shape
    assert m_occ.dtype == m_free.dtype == np.float32
    assert np.isfinite(m_occ).all() and np.isfinite(m_free).all()
    assert m_occ.min() >= eps and m_free.min() >= eps
    assert m_occ.max() <= 1 - eps and m_free.max() <= 1 - eps
    total = m_occ.astype(np.float64) + m_free
    assert total.max() <= 1 - cfg.mass_eps + 1e-6


# ---------------------------------------------------------------------------------------------
# the real nuScenes sweep
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def real(realdata_dir: Path):
    root = realdata_dir / "nuscenes-scene0061-kf0"
    frame = NuScenesAdapter(str(root), "v1.0-derived").load_scene("scene-0061").frames[0]
    sweep = frame.load_lidar()
    cfg = DogmConfig()
    m_occ, m_free, *_ = measurement_grid(sweep, cfg)
    return frame, sweep, cfg, m_occ, m_free


def _real_boxes_ego(frame):
    """(box, centre_xy, yaw) of every annotation, in the ego frame."""
    ego_from_global = geometry.invert(frame.global_from_ego)
    out = []
    for box in frame.boxes:
        ego_from_box = ego_from_global @ box.global_from_box()
        out.append((box, ego_from_box[:2, 3].copy(), geometry.yaw_from_transform(ego_from_box)))
    return out


def test_real_ground_removed(real):
    frame, sweep, cfg, _, _ = real
    pts = sweep.points
    obstacle, ground, height = classify_returns(sweep, cfg)
    assert obstacle.shape == ground.shape == height.shape == (pts.shape[1],)
    assert height.dtype == np.float32 and not (obstacle & ground).any()

    # an independent reference: a robust plane through the low points within 15 m
    r = np.hypot(pts[0], pts[1])
    near = (r > 2.5) & (r < 15.0) & ~ego_box_mask(pts, cfg)
    x, y, z = pts[0, near], pts[1, near], pts[2, near]
    sel = z < 0.5
    for _ in range(6):
        coef, *_ = np.linalg.lstsq(np.c_[x[sel], y[sel], np.ones(sel.sum())], z[sel], rcond=None)
        res = z - (coef[0] * x + coef[1] * y + coef[2])
        sel = np.abs(res) < 0.15
    on_plane = np.abs(res) < 0.3
    assert on_plane.sum() > 5000
    assert ground[near][on_plane].mean() >= 0.95
    assert obstacle[near][on_plane].mean() <= 0.02
    # the fitted ground near the ego is the ego frame's z = 0 (nuScenes' ego origin is on the road)
    model = fit_ground(pts, cfg, sweep.origin)
    ang = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    for radius in (0.0, 3.0, 6.0):
        g = model.height_at(radius * np.cos(ang), radius * np.sin(ang))
        assert np.abs(g).max() < 0.3, (radius, g)
    assert model.accepted[:, :3].sum() >= 200  # measured near the ego, not just the seed
    # obstacle returns exist and stand up from the road
    assert obstacle.sum() > 2000
    assert np.median(height[obstacle]) > 0.8


def test_real_ego_returns_removed(real):
    _, sweep, cfg, m_occ, m_free = real
    inside = ego_box_mask(sweep.points, cfg)
    assert inside.sum() > 1000  # the roof returns of the real sweep: the test means something
    obstacle, ground, _ = classify_returns(sweep, cfg)
    assert not obstacle[inside].any() and not ground[inside].any()
    x, y = cfg.grid.cell_centres()
    box_cells = in_ego_box(cfg, x, y)
    assert np.all(m_occ[box_cells] <= 2 * cfg.mass_eps) and np.all(m_free[box_cells] <= 2 * cfg.mass_eps)


def test_real_boxes_occupied_and_free_up_to_them(real):
    """Vehicles with >= 20 LiDAR points within 40 m (the truck and a car in this keyframe) and,
    for more cases, every other annotation with >= 10 points there (barriers, people, a cart).
    Sparser boxes here stand in the shadow of hedges and barriers: unknown, rightly."""
    frame, sweep, cfg, m_occ, m_free = real
    grid = cfg.grid
    boxes = _real_boxes_ego(frame)
    others = [footprint_mask(grid, c, b.size_wlh[:2], yaw, grow_m=0.5) for b, c, yaw in boxes]
    sensor = sweep.origin[:2]
    vehicles, occupied, shares = 0, [], []
    for box, centre, yaw in boxes:
        if box.num_lidar_pts < 10 or np.linalg.norm(centre - sensor) > 40.0:
            continue
        peak = m_occ[footprint_mask(grid, centre, box.size_wlh[:2], yaw)].max()
        if box.agent_class == AgentClass.VEHICLE and box.num_lidar_pts >= 20:
            assert peak > 0.5, f"{box.category} at {centre.round(1)} is not occupied"
            vehicles += 1
        occupied.append(peak > 0.5)
        # free space from the sensor up to the box: the segment to its centre, off every box
        rr, cc = sample_segment(grid, sensor, centre)
        xs, ys = grid.metres_from_cell(rr, cc)
        keep = ~in_ego_box(cfg, xs, ys)
        for m in others:
            keep &= ~m[rr, cc]
        if keep.sum() >= 20:
            shares.append(float((m_free[rr[keep], cc[keep]] > 0.5).mean()))
    assert vehicles >= 2
    assert len(occupied) >= 12 and np.mean(occupied) >= 0.9, occupied
    assert len(shares) >= 12
    assert np.median(shares) >= 0.8, shares
    assert np.mean(np.array(shares) >= 0.8) >= 0.75, shares


def test_real_masses_and_picture(real):
    _, sweep, cfg, m_occ, m_free = real
    check_masses(m_occ, m_free, cfg)
    # free space fans out around the ego, unknown dominates far away
    x, y = cfg.grid.cell_centres()
    r = np.hypot(x - sweep.origin[0], y - sweep.origin[1])
    ring = (r > 4.0) & (r < 8.0)
    assert (m_free[ring] > 0.5).mean() > 0.7
    beyond = r > cfg.max_range_m + 0.2
    assert (
        beyond.any()
        and np.all(m_occ[beyond] <= 2 * cfg.mass_eps)
        and np.all(m_free[beyond] <= 2 * cfg.mass_eps)
    )
    assert save_picture("dogm_measurement_real.png", m_occ, m_free).stat().st_size > 1000


def test_nonfinite_points_are_ignored(real):
    _, sweep, cfg, m_occ, m_free = real
    pts = sweep.points.copy()
    pts[:, ::97] = np.nan
    pts[2, 5::89] = np.inf
    dirty = LidarSweep(points=pts, intensity=sweep.intensity, origin=sweep.origin)
    o2, f2, *_ = measurement_grid(dirty, cfg)
    check_masses(o2, f2, cfg)
    # about 2 % of the points lost: the grid barely changes
    assert np.mean(np.abs(f2 - m_free) > 0.1) < 0.02
    h = height_above_ground(pts, cfg, sweep.origin)
    finite = np.isfinite(pts).all(axis=0)
    assert not np.isfinite(h[~finite]).any() and np.isfinite(h[finite]).all()


def test_empty_sweep_is_unknown():
    cfg = DogmConfig(rows=200, cols=200)
    sweep = LidarSweep(points=np.zeros((3, 0), np.float32), intensity=np.zeros(0, np.float32), origin=SENSOR)
    m_occ, m_free, *_ = measurement_grid(sweep, cfg)
    check_masses(m_occ, m_free, cfg)
    assert np.all(m_occ == np.float32(cfg.mass_eps)) and np.all(m_free == np.float32(cfg.mass_eps))
    obstacle, ground, height = classify_returns(sweep, cfg)
    assert obstacle.shape == ground.shape == height.shape == (0,)


# ---------------------------------------------------------------------------------------------
# the synthetic world: exact solids
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def synth(small_world):
    out = small_world
    scene = NuScenesAdapter(str(out), "v1.0-synthetic").load_scene("scene-0001")
    truth = json.loads((out / "v1.0-synthetic" / "truth" / "scene-0001.json").read_text())
    frame = scene.frames[0]
    sweep_truth = next(s for s in truth["sweeps"] if s["sample_data_token"] == frame.token)
    sweep = frame.load_lidar()
    # SynthConfig.small fires every 1 deg: a return speaks for the 0.25 deg beams 0.5 deg around
    cfg = DogmConfig(return_spread_deg=0.5)
    m_occ, m_free, *_ = measurement_grid(sweep, cfg)
    return frame, sweep, truth, sweep_truth, cfg, m_occ, m_free


def _synth_footprints(frame, truth, sweep_truth):
    """[(kind, centre_xy, (width, length), yaw)] of every solid and agent, ego frame."""
    ego_from_global = geometry.invert(frame.global_from_ego)
    yaw0 = geometry.yaw_from_transform(ego_from_global)
    out = []
    for s in truth["solids"]:
        c = geometry.transform_points(ego_from_global, np.array([[s["center"][0]], [s["center"][1]], [0.0]]))
        out.append(("solid", c[:2, 0], (s["width"], s["length"]), s["yaw"] + yaw0, s["height"]))
    for token, a in sweep_truth["agents"].items():
        c = geometry.transform_points(ego_from_global, np.array([[a["x"]], [a["y"]], [0.0]]))
        w, l, h = truth["agents"][token]["size_wlh"]
        out.append(("agent", c[:2, 0], (w, l), a["yaw"] + yaw0, h))
    return out


@pytest.mark.slow
def test_synth_wall_face_occupied_shadow_unknown_front_free(synth):
    frame, sweep, truth, sweep_truth, cfg, m_occ, m_free = synth
    grid = cfg.grid
    o = sweep.origin[:2]
    shapes = _synth_footprints(frame, truth, sweep_truth)
    checked = 0
    for angle in np.deg2rad(np.arange(0.0, 360.0, 2.0)):
        d = np.array([np.cos(angle), np.sin(angle)])
        hits = sorted((ray_entry(o, d, c, wl, yaw), kind, h) for kind, c, wl, yaw, h in shapes)
        t_hit, kind, height = hits[0]
        # a solid first, near enough that every ring hits its face, and the beam stays in the grid
        if kind != "solid" or not (6.0 < t_hit < 35.0) or height < 1.84 + 0.2 * t_hit:
            continue
        far = o + d * (t_hit + 10.0)
        if not (grid.x_range[0] < far[0] < grid.x_range[1] and grid.y_range[0] < far[1] < grid.y_range[1]):
            continue
        checked += 1
        p_hit = o + d * t_hit
        rr, cc = sample_segment(grid, o + d * (t_hit - 0.3), o + d * (t_hit + 0.3), 0.05)
        assert m_occ[rr, cc].max() > 0.5, f"wall face at {p_hit.round(1)} not occupied"
        rr, cc = sample_segment(grid, o + d * (t_hit + 3.0), o + d * (t_hit + 10.0))
        assert m_occ[rr, cc].max() < 0.05 and m_free[rr, cc].max() < 0.05, (
            f"behind {p_hit.round(1)} not unknown"
        )
        rr, cc = sample_segment(grid, o + d * 3.5, o + d * (t_hit - 1.0))
        assert (m_free[rr, cc] > 0.5).mean() >= 0.9, f"front of {p_hit.round(1)} not free"
    assert checked >= 10


@pytest.mark.slow
def test_synth_ground_free_and_beyond_range_unknown(synth):
    frame, sweep, truth, sweep_truth, cfg, m_occ, m_free = synth
    check_masses(m_occ, m_free, cfg)
    grid = cfg.grid
    # ground points are ground: within 5 cm of the world's terrain (sloped, crowned, curbs)
    from dogmflow.datasets.synthetic.terrain import Terrain

    obstacle, ground, height = classify_returns(sweep, cfg)
    t = dict(truth["terrain"])
    offset = np.asarray(t.pop("layout_offset"), float)
    glob = geometry.transform_points(frame.global_from_ego, sweep.points.astype(np.float64))
    road = np.abs(glob[2] - Terrain(**t).height(glob[0] - offset[0], glob[1] - offset[1])) < 0.05
    assert road.sum() > 3000 and ground[road].mean() > 0.99 and not obstacle[road].any()
    # cells 4-15 m away with a clear line of sight (no solid or agent footprint on it) are free
    blocked = np.zeros(grid.shape, bool)
    for _kind, c, wl, yaw, _ in _synth_footprints(frame, truth, sweep_truth):
        blocked |= footprint_mask(grid, c, wl, yaw, grow_m=0.5)
    o = sweep.origin[:2]
    rng = np.random.default_rng(0)
    n_ok, n_free = 0, 0
    for _ in range(400):
        r, a = rng.uniform(4.0, 15.0), rng.uniform(0, 2 * np.pi)
        p = o + r * np.array([np.cos(a), np.sin(a)])
        rr, cc = sample_segment(grid, o, p)
        if blocked[rr, cc].any():
            continue
        n_ok += 1
        n_free += m_free[rr[-1], cc[-1]] > 0.5
    assert n_ok > 100 and n_free / n_ok > 0.95
    # past the maximum range: unknown
    x, y = grid.cell_centres()
    beyond = np.hypot(x - o[0], y - o[1]) > cfg.max_range_m + 0.2
    assert beyond.sum() > 100
    assert m_occ[beyond].max() < 0.05 and m_free[beyond].max() < 0.05
    short = DogmConfig(rows=800, cols=800, max_range_m=25.0, return_spread_deg=0.5)
    o2, f2, *_ = measurement_grid(sweep, short)
    x, y = short.grid.cell_centres()
    beyond = np.hypot(x - o[0], y - o[1]) > 25.2
    assert o2[beyond].max() < 0.05 and f2[beyond].max() < 0.05
    assert (f2[~beyond] > 0.5).mean() > 0.2
    save_picture("dogm_measurement_synthetic.png", m_occ, m_free)


# ---------------------------------------------------------------------------------------------
# sloped and uneven ground, LiDAR-like point sets
# ---------------------------------------------------------------------------------------------


def test_tilted_plane_is_ground_box_is_obstacle():
    cfg = DogmConfig(rows=1000, cols=1000)

    def plane(x, y):
        return 0.08 * x + 0.03 * y  # 8 % uphill ahead, 3 % across

    boxes = [(20.0, 24.0, 3.0, 5.0, 1.6), (-30.0, -26.0, -4.0, -2.0, 1.6)]  # one uphill, one downhill
    pts, label = cast_hdl32(plane, boxes)
    sweep = lidar_sweep(pts)
    obstacle, ground, height = classify_returns(sweep, cfg)
    on_plane = label == -1
    # a fixed z band would call the uphill road an obstacle: the test means something
    assert (
        on_plane & (pts[2] > cfg.obstacle_min_height_m) & (pts[2] < cfg.obstacle_max_height_m)
    ).sum() > 1000
    far_up = on_plane & (pts[0] > 30.0)
    assert far_up.sum() > 200 and pts[2][far_up].max() > 3.0
    assert ground[on_plane].mean() > 0.99 and obstacle[on_plane].mean() < 0.005
    assert not obstacle[far_up].any()
    truth_h = pts[2] - plane(pts[0], pts[1])
    assert np.abs(height[on_plane] - truth_h[on_plane]).max() < 0.15
    for b in range(len(boxes)):
        tall = (label == b) & (truth_h > 0.35)
        assert tall.sum() > 20 and obstacle[tall].mean() > 0.95
    # the measurement grid: the box occupied, the uphill road free, never occupied
    m_occ, m_free, *_ = measurement_grid(sweep, cfg)
    check_masses(m_occ, m_free, cfg)
    grid = cfg.grid
    box = footprint_mask(grid, (22.0, 4.0), (2.0, 4.0), 0.0)
    assert m_occ[box].max() > 0.5
    x, y = grid.cell_centres()
    uphill = (x > 25) & (x < 45) & (y < -3) & (y > -20)
    assert m_occ[uphill].max() < 0.05 and (m_free[uphill] > 0.5).mean() > 0.8


def test_uneven_road_ramp_bump_camber():
    cfg = DogmConfig(rows=800, cols=800)

    def road(x, y):
        ramp = np.clip(x - 10.0, 0.0, 15.0) * 0.10  # 10 % up from 10 m to 25 m, then a plateau 1.5 m up
        bump = 0.4 * np.exp(-0.5 * ((x + 15.0) / 3.0) ** 2)  # a 0.4 m crest behind the ego
        camber = -0.02 * np.abs(y)  # the road falls 2 % to both sides
        return ramp + bump + camber

    # a car on the ramp, a person on the crest (a car on the plateau is ambiguous: only the
    # level ring reaches past the ramp's top, and it meets the car at 1.84 m, where the ramp
    # would continue)
    boxes = [(16.0, 20.0, -5.0, -3.0, 1.5), (-16.0, -15.4, 4.0, 4.6, 1.8)]
    pts, label = cast_hdl32(road, boxes)
    sweep = lidar_sweep(pts)
    obstacle, ground, height = classify_returns(sweep, cfg)
    on_road = label == -1
    assert ground[on_road].mean() > 0.99 and obstacle[on_road].mean() < 0.005
    truth_h = pts[2] - road(pts[0], pts[1])
    err = np.abs(height[on_road] - truth_h[on_road])
    # worst just past the crest, where the lee side hides the road's turn downward
    assert np.percentile(err, 99) < 0.1 and err.max() < 0.3
    for b in range(len(boxes)):
        tall = (label == b) & (truth_h > 0.35)
        assert tall.sum() > 10 and obstacle[tall].mean() > 0.95
    # a crest point is not an obstacle even though it stands 0.4 m above the ego's road
    crest = on_road & (np.abs(pts[0] + 15.0) < 2.0) & (np.abs(pts[1]) < 3.0)
    assert crest.sum() > 20 and pts[2][crest].max() > cfg.obstacle_min_height_m and not obstacle[crest].any()


# ---------------------------------------------------------------------------------------------
# evidence behind a first obstacle, and other mountings
# ---------------------------------------------------------------------------------------------
def test_a_person_behind_a_low_wall_is_occupied_and_road_beyond_is_free():
    """A 0.8 m wall 10 m ahead, a 1.75 m person 3 m behind it, flat road: the LiDAR sees the
    person over the wall (occupied), the road far beyond it (free), and nothing in the wall's
    shadow right behind it (unknown); the person's own cells are never free."""
    cfg = DogmConfig(rows=800, cols=800)

    def flat(x, y):
        return 0.0 * x

    wall = (10.0, 10.3, -6.0, 6.0, 0.8)
    person = (13.2, 13.6, -0.3, 0.3, 1.75)
    pts, label = cast_hdl32(flat, [wall, person])
    assert (label == 1).sum() >= 20  # the person is seen over the wall: the test means something
    sweep = lidar_sweep(pts)
    obstacle, _, _ = classify_returns(sweep, cfg)
    assert obstacle[label == 1].mean() > 0.9
    m_occ, m_free, *_ = measurement_grid(sweep, cfg)
    check_masses(m_occ, m_free, cfg)
    grid = cfg.grid
    body = footprint_mask(grid, (13.4, 0.0), (0.6, 0.4), 0.0)
    near = footprint_mask(grid, (13.4, 0.0), (0.6, 0.4), 0.0, grow_m=0.2)
    assert m_occ[near].max() > 0.5
    assert m_free[body].max() < 0.5
    # the shadow right behind the wall: no ray came within 0.25 m of the ground there
    x, y = grid.cell_centres()
    shadow = (x > 10.6) & (x < 12.0) & (np.abs(y) < 4.0)
    assert m_occ[shadow].max() < 0.05 and m_free[shadow].max() < 0.05
    # rays over the wall land on the road from ~14.8 m on: free there, beside the person
    beyond = (x > 17.0) & (x < 19.0) & (np.abs(y) > 1.0) & (np.abs(y) < 4.0)
    assert (m_free[beyond] > 0.5).mean() > 0.3
    assert m_occ[beyond].max() < 0.05


def _top_grid(grid, top_surface, top_occ) -> np.ndarray:
    """<float32: H, W> the top-surface occupied mass of a Measurement, 0 elsewhere."""
    out = np.zeros(grid.shape, np.float32).reshape(-1)
    out[top_surface] = top_occ
    return out.reshape(grid.shape)


def test_a_roof_is_shown_occupied_but_not_tracked_and_a_car_behind_it_is_seen():
    """A parked car (1.5 m) 6 m to the side and a taller van (2.0 m) 2.5 m behind it. The ring
    that lands on the car's roof is occupied (the roof is there), but as top-surface mass, kept
    out of the tracked grid: its place on the roof is fixed by the sensor's height, so it slides
    along with the ego, and particles born on it would read that as motion. The van's face,
    crossed by several rings at one range, is tracked as any face is."""
    cfg = DogmConfig(rows=800, cols=800)

    def flat(x, y):
        return 0.0 * x

    car = (-2.0, 2.5, 6.0, 7.8, 1.5)
    van = (-2.5, 2.5, 10.3, 12.3, 2.0)
    pts, label = cast_hdl32(flat, [car, van])
    roof = (label == 0) & (pts[2] > 1.45)
    assert roof.sum() >= 10 and (label == 1).sum() >= 20
    m_occ, _, top_surface, top_occ = measurement_grid(lidar_sweep(pts), cfg)
    grid = cfg.grid
    top = _top_grid(grid, top_surface, top_occ)
    r, c, inside = grid.cell_index(pts[0, roof], pts[1, roof])
    deep = inside & (pts[1, roof] > 6.0 + cfg.obstacle_depth_m + 0.5)  # roof returns well behind the face
    assert deep.sum() >= 5
    assert (top[r[deep], c[deep]] > 0.5).all() and m_occ[r[deep], c[deep]].max() < 0.5
    van_face = footprint_mask(grid, (0.0, 10.3), (0.4, 5.0), 0.0)
    assert m_occ[van_face].max() > 0.5 and top[van_face].max() < 0.05
    face = footprint_mask(grid, (0.25, 6.0), (0.4, 4.5), 0.0)  # the car's own face
    assert m_occ[face].max() > 0.5 and top[face].max() < 0.05


def test_a_head_seen_over_a_parked_car_by_one_ring_is_occupied():
    """A pedestrian (1.75 m) 0.4 m behind a parked car (1.45 m, 4 m long) 9 m ahead: one ring
    passes over the roof and hits the head, 4.4 m behind the car's face. Those returns are lone
    (one ring, one height: just like a roof stripe), so their mass is top-surface mass, which
    the filter shows static without tracking; but it is there (dropping lone returns would leave
    it no mass at all, as for the real keyframe's pedestrians at 18-29 m)."""
    cfg = DogmConfig(rows=800, cols=800)

    def flat(x, y):
        return 0.0 * x

    car, ped = (9.0, 13.0, -1.0, 1.0, 1.45), (13.4, 13.8, -0.25, 0.25, 1.75)
    pts, label = cast_hdl32(flat, [car, ped])
    head = label == 1
    assert head.sum() >= 5 and np.ptp(pts[2, head]) < 0.1  # one ring only
    m_occ, m_free, top_surface, top_occ = measurement_grid(lidar_sweep(pts), cfg)
    r, c, inside = cfg.grid.cell_index(pts[0, head], pts[1, head])
    assert inside.all() and _top_grid(cfg.grid, top_surface, top_occ)[r, c].min() > 0.5
    dogm = DogmFilter(cfg).update(m_occ, m_free, np.eye(4), 0, top_surface, top_occ)
    assert dogm.P[1][r, c].min() > 0.5 and dogm.P[2][r, c].max() < 0.01
    assert dogm.m_occ[r, c].min() > 0.5


def test_road_seen_under_a_far_car_proves_no_free_space_in_it():
    """A car 33-37.5 m ahead with 0.4 m of ground clearance, on flat road. A ring passes under
    its body and lands on the road 2 m behind it, and that ray ran within 0.25 m of the road
    for its last 5 m: the stretch that, behind a low wall, proves free space. Here it runs under the
    body, so it proves nothing: the car's cells stay unfree (they were claimed free up to the
    face's 0.2 m when the under-body check looked only 5 m in front of the ground return)."""
    cfg = DogmConfig(rows=1200, cols=1200)

    def flat(x, y):
        return 0.0 * x

    car = (33.0, 37.5, -0.95, 0.95, 1.5, 0.4)
    pts, label = cast_hdl32(flat, [car], noise=0.0)
    r = np.hypot(pts[0] - SENSOR[0], pts[1] - SENSOR[1])
    under = (label == -1) & (pts[0] > 0) & (np.abs(pts[1]) < 0.8) & (r > 37.5) & (r < 42.0)
    assert under.sum() >= 5 and (label == 0).sum() >= 10  # the case is there: rays under the body
    m_occ, m_free, *_ = measurement_grid(lidar_sweep(pts), cfg)
    body = footprint_mask(cfg.grid, (35.25, 0.0), (1.7, 4.3), 0.0)
    assert m_occ[footprint_mask(cfg.grid, (35.25, 0.0), (1.9, 4.5), 0.0, grow_m=0.2)].max() > 0.5
    assert m_free[body].max() < 0.5, int((m_free[body] > 0.5).sum())


def test_ground_seed_follows_a_lower_ego_origin():
    """The same street seen from an ego frame whose origin is 0.35 m above the road."""
    cfg = DogmConfig(rows=800, cols=800)

    def road(x, y):
        return -0.35 + 0.0 * x

    boxes = [(6.0, 10.5, -3.9, -2.1, 1.5), (14.0, 18.5, 2.1, 3.9, 1.5)]
    pts, label = cast_hdl32(road, boxes)
    sweep = lidar_sweep(pts)
    model = fit_ground(pts, cfg, sweep.origin)
    assert abs(model.seed_z + 0.35) < 0.03
    obstacle, ground, height = classify_returns(sweep, cfg)
    on_road = label == -1
    assert ground[on_road].mean() > 0.99 and obstacle[on_road].mean() < 0.005
    for b in range(len(boxes)):
        body = (label == b) & (pts[2] > -0.35 + 0.3)
        assert body.sum() > 20 and obstacle[body].mean() > 0.95 and not ground[body].any()

"""Hostile sweeps: the filter never crashes, never corrupts memory, and its outputs stay valid.

``int()`` of a 1e37 m range is INT64_MIN, and in the ground's binning (``ground_bins``) such an
index would write out of bounds (``malloc(): unaligned tcache chunk detected``). So every kernel
that turns a float into an index range-checks it first, and ``read_lidar_bin`` drops points
beyond 1e4 m and warns about empty and degenerate sweeps, naming the file.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from dogmflow.datasets.records import LidarSweep
from dogmflow.datasets.sensor_io import MAX_POINT_RANGE_M, POINT_DIMS, read_lidar_bin
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.filter import DogmFilter
from dogmflow.dogm_filter.ground import classify_returns
from dogmflow.dogm_filter.measurement import measurement_grid

CFG = DogmConfig(rows=200, cols=200, resolution=0.25, n_particles=20_000, n_births=2_000)
SENSOR = np.array([0.94, 0.0, 1.84])
F32_MAX = float(np.finfo(np.float32).max)  # 3.4e38


def _sweep(points: np.ndarray) -> LidarSweep:
    points = np.ascontiguousarray(points, dtype=np.float32)
    return LidarSweep(points=points, intensity=np.zeros(points.shape[1], np.float32), origin=SENSOR)


def _road(n: int, rng: np.random.Generator) -> np.ndarray:
    """<3, n> a plausible sweep: road returns and a few boxes' faces within 40 m."""
    r = rng.uniform(3.0, 40.0, n)
    a = rng.uniform(0, 2 * np.pi, n)
    z = np.where(rng.random(n) < 0.3, rng.uniform(0.3, 2.0, n), rng.normal(0.0, 0.02, n))
    return np.stack([r * np.cos(a), r * np.sin(a), z])


def _hostile(rng: np.random.Generator, n: int) -> np.ndarray:
    """<3, n> finite float32 of every magnitude, 1e-3 .. 3.4e38, either sign, some exact extremes."""
    mag = 10.0 ** rng.uniform(-3.0, 38.5, (3, n))
    pts = np.minimum(mag, F32_MAX) * rng.choice([-1.0, 1.0], (3, n))
    pts[:, ::17] = F32_MAX * rng.choice([-1.0, 1.0], (3, pts[:, ::17].shape[1]))
    return pts.astype(np.float32)


def _check_masses(m_occ: np.ndarray, m_free: np.ndarray, cfg: DogmConfig) -> None:
    assert m_occ.shape == m_free.shape == cfg.grid.shape
    assert np.isfinite(m_occ).all() and np.isfinite(m_free).all()
    assert m_occ.min() >= np.float32(cfg.mass_eps) and m_free.min() >= np.float32(cfg.mass_eps)
    assert (m_occ.astype(np.float64) + m_free).max() <= 1.0 - cfg.mass_eps + 1e-6


def _check_dogm(dogm) -> None:
    P, V = dogm.P, dogm.V
    assert np.isfinite(P).all() and np.isfinite(V).all() and np.isfinite(dogm.V_cov).all()
    assert P.min() >= 0.0 and P.max() <= 1.0 + 1e-6
    np.testing.assert_allclose(P.sum(axis=0), 1.0, atol=1e-5)
    assert np.abs(V).max() <= CFG.max_speed_mps + 1e-3


def _cases(rng: np.random.Generator) -> dict[str, np.ndarray]:
    cell = np.array([[10.0], [3.0], [1.0]])
    return {
        "hostile": _hostile(rng, 20_000),
        "hostile in a real sweep": np.concatenate([_road(20_000, rng), _hostile(rng, 2_000)], axis=1),
        "1e37 m among real points": np.concatenate(
            [_road(5_000, rng), np.full((3, 10), 1e37) * rng.choice([-1, 1], (3, 10))], axis=1
        ),
        "all at one place": np.repeat(cell, 50_000, axis=1),
        "all at the sensor": np.repeat(SENSOR[:, None], 1_000, axis=1),
        "all at the ego origin": np.zeros((3, 1_000)),
        "no points": np.zeros((3, 0)),
        "1e6 in one cell": cell + rng.uniform(-0.1, 0.1, (3, 1_000_000)) * [[1], [1], [5]],
        "1e6 ground points in one cell": np.array([[12.0], [-4.0], [0.0]])
        + rng.uniform(-0.1, 0.1, (3, 1_000_000)) * [[1], [1], [0.1]],
    }


def test_hostile_sweeps_never_crash_the_filter_and_outputs_stay_valid():
    rng = np.random.default_rng(15)
    flt = DogmFilter(CFG)
    pose = np.eye(4)
    t_us = 1_000_000
    for name, points in _cases(rng).items():
        sweep = _sweep(points)
        obstacle, ground, height = classify_returns(sweep, CFG)
        assert obstacle.shape == ground.shape == height.shape == (points.shape[1],), name
        assert not (obstacle & ground).any(), name
        m_occ, m_free, top_surface, top_occ = measurement_grid(sweep, CFG)
        _check_masses(m_occ, m_free, CFG)
        # one filter: the hostile sweeps follow each other
        dogm = flt.update(m_occ, m_free, pose, t_us, top_surface, top_occ)
        _check_dogm(dogm)
        t_us += 100_000
        pose = pose.copy()
        pose[0, 3] += 0.5


def test_points_beyond_the_grid_never_mark_it():
    """Points at 1e5 m .. 3e38 m, on every azimuth, leave the measurement grid unknown."""
    rng = np.random.default_rng(1)
    far = _hostile(rng, 50_000)
    far = far[:, np.hypot(far[0].astype(np.float64), far[1].astype(np.float64)) > 1e5]
    assert far.shape[1] > 10_000 and np.abs(far).max() > 1e38
    m_occ, m_free, *_ = measurement_grid(_sweep(far), CFG)
    _check_masses(m_occ, m_free, CFG)
    assert m_occ.max() <= 2 * CFG.mass_eps and m_free.max() <= 2 * CFG.mass_eps


def test_a_million_returns_in_one_cell_occupy_that_cell():
    rng = np.random.default_rng(2)
    x, y = CFG.grid.metres_from_cell(60, 88)  # a cell centre, 9.4 m from the sensor
    points = np.array([[x], [y], [1.0]]) + rng.uniform(-0.04, 0.04, (3, 1_000_000)) * [[1], [1], [10]]
    m_occ, m_free, *_ = measurement_grid(_sweep(points), CFG)
    _check_masses(m_occ, m_free, CFG)
    assert m_occ[60, 88] > 0.5
    assert (m_occ > 0.5).sum() < 20  # and nothing far from it


# ---------------------------------------------------------------------------------------------
# read_lidar_bin: the file boundary
# ---------------------------------------------------------------------------------------------
def _write(path, xyz: np.ndarray) -> str:
    rows = np.zeros((xyz.shape[1], POINT_DIMS), np.float32)
    rows[:, :3] = xyz.T
    rows.tofile(path)
    return str(path)


def test_points_beyond_range_are_dropped_counted_and_logged(tmp_path, caplog):
    rng = np.random.default_rng(3)
    good = _road(1_000, rng).astype(np.float32)
    far = np.array([[1e37, -3e38, 2e4, 0.0], [0.0, 5.0, 0.0, 1e5], [1.0, 0.0, 0.0, 0.0]], np.float32)
    path = _write(tmp_path / "far.pcd.bin", np.concatenate([good[:, :500], far, good[:, 500:]], axis=1))
    with caplog.at_level(logging.WARNING):
        points, dropped = read_lidar_bin(path, scene="scene-x")
    assert dropped == 4 and points.shape == (POINT_DIMS, 1_000)
    np.testing.assert_array_equal(points[:3], good)
    assert "far.pcd.bin" in caplog.text and "4 of 1004" in caplog.text and "scene-x" in caplog.text
    # the limit is a parameter; NaN and far points are counted together
    raw = np.concatenate([good[:, :10], np.full((3, 2), np.nan, np.float32), far[:, 2:3]], axis=1)
    path2 = _write(tmp_path / "mixed.pcd.bin", raw)
    assert read_lidar_bin(path2, max_range_m=1e5)[1] == 2
    assert read_lidar_bin(path2)[1] == 3
    assert MAX_POINT_RANGE_M == 1e4
    with pytest.raises(ValueError, match="max_range_m"):
        read_lidar_bin(path2, max_range_m=0.0)


def test_an_empty_file_warns_naming_it(tmp_path, caplog):
    path = tmp_path / "empty.pcd.bin"
    path.write_bytes(b"")
    with caplog.at_level(logging.WARNING):
        points, dropped = read_lidar_bin(str(path), scene="scene-y")
    assert points.shape == (POINT_DIMS, 0) and dropped == 0
    assert "empty.pcd.bin" in caplog.text and "empty" in caplog.text


def test_all_points_at_the_origin_warn_naming_the_file(tmp_path, caplog):
    path = _write(tmp_path / "origin.pcd.bin", np.zeros((3, 300), np.float32))
    with caplog.at_level(logging.WARNING):
        points, dropped = read_lidar_bin(path)
    assert points.shape == (POINT_DIMS, 300) and dropped == 0
    assert "origin.pcd.bin" in caplog.text and "origin" in caplog.text
    caplog.clear()
    only_far = _write(tmp_path / "allfar.pcd.bin", np.full((3, 5), 1e30, np.float32))
    with caplog.at_level(logging.WARNING):
        points, dropped = read_lidar_bin(only_far)
    assert points.shape == (POINT_DIMS, 0) and dropped == 5
    assert "no LiDAR point of 5 is left" in caplog.text


def test_a_normal_sweep_gives_no_warning(tmp_path, caplog):
    rng = np.random.default_rng(4)
    path = _write(tmp_path / "ok.pcd.bin", _road(2_000, rng).astype(np.float32))
    with caplog.at_level(logging.WARNING):
        points, dropped = read_lidar_bin(path)
    assert dropped == 0 and points.shape[1] == 2_000 and caplog.text == ""

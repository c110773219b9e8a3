"""The Numba kernels' metres <-> cell rule is GridSpec's, on random points, for both backends.

The kernels take the grid as a ``GridGeometry`` (x0, y0, res, H, W) and restate
``x = x0 - r * res`` (cell centres) and ``r = floor((x0 - x) / res + 0.5)`` (the cell of a point)
instead of calling :class:`~datasets.grid.GridSpec`: these tests pin them to
``GridSpec.cell_index`` / ``metres_from_cell`` on points all over and around the grid, odd sizes
and resolutions included.
"""

from __future__ import annotations

import numpy as np
import pytest

from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.records import LidarSweep
from dogmflow.dogm_filter import particles, reference
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.kernel_params import BirthModel, GridGeometry, MotionModel
from dogmflow.dogm_filter.measurement import measurement_grid

GRIDS = [GridSpec(200, 200, 0.1), GridSpec(121, 87, 0.25), GridSpec(64, 300, 0.3)]
BACKENDS = [particles, reference]
KEYS = np.arange(4, dtype=np.uint64)
SENSOR = np.array([0.943713, 0.0, 1.84023])  # nuScenes LIDAR_TOP in the ego frame


def _motion(dt: float, sigma_pos: float, sigma_vel: float, p_survival: float) -> MotionModel:
    return MotionModel(dt, sigma_pos, sigma_vel, p_survival, 30.0)


def _random_points(grid: GridSpec, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Float32 points over the grid and 20 % beyond each edge, and some exactly on cell borders."""
    rng = np.random.default_rng(seed)
    (xlo, xhi), (ylo, yhi) = grid.x_range, grid.y_range
    x = rng.uniform(1.2 * xlo, 1.2 * xhi, n)
    y = rng.uniform(1.2 * ylo, 1.2 * yhi, n)
    # a tenth on a cell border, where a restated rule would round the other way
    border = rng.random(n) < 0.1
    r = rng.integers(0, grid.rows, n)
    x[border] = grid.metres_from_cell(r[border] - 0.5, 0)[0]
    return x.astype(np.float32), y.astype(np.float32)


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: f"{g.rows}x{g.cols}@{g.resolution}")
@pytest.mark.parametrize("k", BACKENDS, ids=["numba", "numpy"])
def test_predict_puts_a_particle_in_gridspecs_cell(grid, k):
    n = 50_000
    px, py = _random_points(grid, n, seed=grid.rows)
    vx, vy = np.zeros(n, np.float32), np.zeros(n, np.float32)
    w = np.ones(n)
    age = np.zeros(n, np.uint8)
    # dt = 0, no noise, the identity motion: the particle stays where it is
    cell = k.predict(
        px, py, vx, vy, w, age, np.eye(3), KEYS, _motion(0.0, 0.0, 0.0, 1.0), GridGeometry.of(grid)
    )
    r, c, inside = grid.cell_index(px.astype(np.float64), py.astype(np.float64))
    expected = np.where(inside, r * grid.cols + c, -1)
    assert inside.mean() > 0.5 and (~inside).sum() > 1000  # both sides of the edge are exercised
    np.testing.assert_array_equal(cell, expected)
    assert np.all((w > 0) == inside)  # a particle that left the grid dies


@pytest.mark.parametrize("k", BACKENDS, ids=["numba", "numpy"])
def test_predict_survives_huge_and_nan_positions(k):
    grid = GRIDS[1]
    big = np.float32(3.0e38)
    px = np.array([big, -big, np.nan, 1e20, 0.0, np.inf], np.float32)
    py = np.array([0.0, big, 0.0, -1e20, np.nan, 0.0], np.float32)
    n = px.size
    w = np.ones(n)
    cell = k.predict(
        px,
        py,
        np.zeros(n, np.float32),
        np.zeros(n, np.float32),
        w,
        np.zeros(n, np.uint8),
        np.eye(3),
        KEYS,
        _motion(0.0, 0.0, 0.0, 1.0),
        GridGeometry.of(grid),
    )
    np.testing.assert_array_equal(cell, -1)
    assert np.all(w == 0)


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: f"{g.rows}x{g.cols}@{g.resolution}")
@pytest.mark.parametrize("k", BACKENDS, ids=["numba", "numpy"])
def test_births_land_inside_their_cell(grid, k):
    rng = np.random.default_rng(7)
    rho_b = np.zeros(grid.rows * grid.cols)
    chosen = rng.choice(rho_b.size, 300, replace=False)
    rho_b[chosen] = rng.uniform(0.1, 1.0, chosen.size)
    bx, by, _, _, bw = k.births(rho_b, 20_000, KEYS, 0.5, BirthModel(6.0, 30.0), GridGeometry.of(grid))
    r, c, inside = grid.cell_index(bx.astype(np.float64), by.astype(np.float64))
    assert inside.all()
    born_in = r * grid.cols + c
    assert set(born_in) <= set(chosen)
    # every newborn of a cell carries that cell's mass, shared: the weights sum back to rho_b
    np.testing.assert_allclose(np.bincount(born_in, weights=bw, minlength=rho_b.size), rho_b, atol=1e-9)


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: f"{g.rows}x{g.cols}@{g.resolution}")
@pytest.mark.parametrize("k", BACKENDS, ids=["numba", "numpy"])
def test_warp_grid_samples_where_gridspec_says(grid, k):
    rng = np.random.default_rng(11)
    src = rng.random(grid.shape).astype(np.float32)
    geometry = GridGeometry.of(grid)
    # the identity moves nothing
    np.testing.assert_allclose(k.warp_grid(src, np.eye(3), geometry), src, atol=1e-6)
    # a rotation + sub-cell translation: out[r, c] = src bilinear at old_from_new @ centre(r, c)
    a = 0.3
    old_from_new = np.array([[np.cos(a), -np.sin(a), 0.37], [np.sin(a), np.cos(a), -1.21], [0, 0, 1.0]])
    out = k.warp_grid(src, old_from_new, geometry)
    x, y = grid.cell_centres()
    xs = old_from_new[0, 0] * x + old_from_new[0, 1] * y + old_from_new[0, 2]
    ys = old_from_new[1, 0] * x + old_from_new[1, 1] * y + old_from_new[1, 2]
    rf, cf = grid.cell_from_metres(xs, ys)
    expected = np.zeros(grid.shape)
    r0, c0 = np.floor(rf).astype(int), np.floor(cf).astype(int)
    for dr in (0, 1):
        for dc in (0, 1):
            rr, cc = r0 + dr, c0 + dc
            wgt = (rf - r0 if dr else 1 - (rf - r0)) * (cf - c0 if dc else 1 - (cf - c0))
            ok = (rr >= 0) & (rr < grid.rows) & (cc >= 0) & (cc < grid.cols)
            expected[ok] += wgt[ok] * src[rr[ok], cc[ok]]
    np.testing.assert_allclose(out, expected, atol=1e-5)


@pytest.mark.parametrize("grid", GRIDS[:2], ids=lambda g: f"{g.rows}x{g.cols}@{g.resolution}")
def test_measurement_marks_the_cell_gridspec_names(grid):
    """A lone pole (returns stacked 0.5-1.5 m above flat ground) occupies GridSpec's cell of it."""
    cfg = DogmConfig(rows=grid.rows, cols=grid.cols, resolution=grid.resolution)
    rng = np.random.default_rng(5)
    origin = np.array([0.94, 0.0, 1.84])
    hits = 0
    for _ in range(12):
        r, c = rng.integers(5, grid.rows - 5), rng.integers(5, grid.cols - 5)
        x, y = (float(v) for v in grid.metres_from_cell(r, c))
        if np.hypot(x - origin[0], y - origin[1]) < 4.0:
            continue
        pole = np.stack([np.full(11, x), np.full(11, y), np.linspace(0.5, 1.5, 11)])
        sweep = LidarSweep(points=pole.astype(np.float32), intensity=np.zeros(11, np.float32), origin=origin)
        m_occ, *_ = measurement_grid(sweep, cfg)
        ri, ci, inside = grid.cell_index(np.array([x]), np.array([y]))
        assert inside[0] and (ri[0], ci[0]) == (r, c)
        assert m_occ[r, c] > 0.5 and m_occ[r, c] == m_occ.max()
        hits += 1
    assert hits >= 8


def test_counting_sort_matches_the_reference_on_an_odd_grid():
    """The blocked prefix sum: a cell count (121 x 87) that 64 blocks do not divide, dead and
    out-of-grid particles (-1), crowded and empty cells."""
    rs = np.random.default_rng(3)
    n_cells = 121 * 87
    cell = np.where(rs.random(50_000) < 0.1, -1, rs.integers(0, n_cells, 50_000) // 7 * 7)
    starts, order = particles.counting_sort(cell, n_cells)
    want_starts, want_order = reference.counting_sort(cell, n_cells)
    np.testing.assert_array_equal(starts, want_starts)
    np.testing.assert_array_equal(order, want_order)


@pytest.mark.parametrize("n", [1, 15, 16, 1001, 100_000])
def test_systematic_draws_match_the_reference(n):
    """The kernel's walk (a running sum beside the draws) picks what the reference's cumsum +
    searchsorted picks, for few and many draws, over masses with runs of zeros and a zero last
    cell."""
    rs = np.random.default_rng(n)
    mass = np.where(rs.random(20_000) < 0.7, 0.0, rs.exponential(1.0, 20_000))
    mass[-50:] = 0.0
    for offset in (0.0, 0.5, 0.999):
        got, total = particles._systematic_cells(mass, n, offset)
        want, want_total = reference._systematic_cells(mass, n, offset)
        assert total == want_total  # the same serial sum, to the bit
        np.testing.assert_array_equal(got, want)
        assert mass[got].min() > 0  # no draw lands on an empty cell
    empty, total = particles._systematic_cells(np.zeros(10), n, 0.5)
    assert empty.shape == (0,) and total == 0.0


@pytest.mark.parametrize("n_cells", [1, 5, particles.WALK_BLOCKS + 1, 10_007])
def test_the_blockwise_walk_picks_what_the_serial_one_does_where_draws_tie_with_the_sums(n_cells):
    """Equal masses put draws exactly on the running sums (a tie must go to the next cell), fewer
    cells than blocks leave blocks empty, and an offset just below 1 puts the last positions at
    the total (the serial walk clamps them to the last cell): the parallel walk matches the
    reference."""
    for mass in (np.full(n_cells, 1 / 3), np.full(n_cells, 0.125)):
        for n in (1, 3, n_cells, 8 * n_cells + 1):
            # just below 1, the last draws' positions may round up to the total: the last cell's
            for offset in (0.0, 0.5, np.nextafter(1.0, 0.0)):
                got, total = particles._systematic_cells(mass, n, offset)
                want, want_total = reference._systematic_cells(mass, n, offset)
                assert total == want_total
                np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("k", BACKENDS, ids=["numba", "numpy"])
def test_predict_leaves_dead_particles_as_they_are(k):
    """A dead particle (w = 0) keeps its state and age and has no cell; live ones move, age and
    lose weight (p_survival), in the same call: the kernel writes every particle branch-free."""
    grid = GRIDS[0]
    n = 1000
    rs = np.random.default_rng(2)
    px, py = (rs.uniform(-5, 5, n).astype(np.float32) for _ in range(2))
    vx, vy = (rs.uniform(-3, 3, n).astype(np.float32) for _ in range(2))
    w = np.where(np.arange(n) % 3 == 0, 0.0, 1.0)
    age = rs.integers(0, 256, n).astype(np.uint8)
    before = [a.copy() for a in (px, py, vx, vy, age)]
    cell = k.predict(
        px, py, vx, vy, w, age, np.eye(3), KEYS, _motion(0.1, 0.05, 0.3, 0.9), GridGeometry.of(grid)
    )
    dead = np.arange(n) % 3 == 0
    for a, b in zip((px, py, vx, vy, age), before):
        np.testing.assert_array_equal(a[dead], b[dead])
        assert (a[~dead] != b[~dead]).any()
    assert np.all(cell[dead] == -1) and np.all(cell[~dead] >= 0) and cell.dtype == np.int32
    np.testing.assert_array_equal(w, np.where(dead, 0.0, 0.9))
    np.testing.assert_array_equal(age[~dead], np.minimum(before[4][~dead].astype(int) + 1, 255))


def test_the_top_surface_channel_is_sampled_as_the_grid_is():
    """measurement._sample_channel reads a scan channel at given cells with the taps and weights
    of _to_grid: on channel 0 it gives _to_grid's occupied mass wherever no clamp applies."""
    from dogmflow.dogm_filter import measurement as M

    cfg = DogmConfig(rows=300, cols=300)
    rs = np.random.default_rng(5)
    pts = np.stack([rs.uniform(-14, 14, 4000), rs.uniform(-14, 14, 4000), rs.uniform(0.4, 1.6, 4000)])
    sweep = LidarSweep(points=pts.astype(np.float32), intensity=np.zeros(4000, np.float32), origin=SENSOR)
    n_beams, n_range = M._scan_size(cfg)
    tables = M._lookup_tables(
        cfg.grid, n_beams, n_range, cfg.range_bin_m, *SENSOR[:2], cfg.ego_box_x, cfg.ego_box_y
    )
    scan, last, _ = M.polar_scan(sweep, cfg)
    occ, free = M._to_grid(scan, last, tables, cfg.mass_eps)
    cells = np.flatnonzero((occ > 0.05) & (occ < 0.8) & (occ + free < 0.95))
    assert cells.size > 1000
    got = M._sample_channel(scan, 0, cells, tables, cfg.mass_eps)
    np.testing.assert_allclose(got, occ.reshape(-1)[cells], atol=1e-6)


def test_the_kernel_settings_are_typed_as_the_kernels_were_compiled():
    """Numba compiles a kernel per argument type: a setting that arrives as a JSON int or a NumPy
    float32 must still reach it as float64 (and a count as int64), or the kernel compiles again
    and rounds differently. Every NamedTuple of kernel_params casts at its boundary."""
    import typing

    import numba

    from dogmflow.dogm_filter import kernel_params as KP

    odd = DogmConfig(
        p_survival=1,
        max_speed_mps=np.float32(30.0),
        sigma_birth_vel_mps=6,
        p_birth=np.float32(0.02),
        velocity_min_age=np.int16(2),
        range_sigma_m=np.float32(0.1),
        ground_tol_m=np.float32(0.1),
        ground_cell_m=2,
    )
    origin = np.array([0.9, 0.0, 1.8], np.float32)

    def settings(cfg):
        return [
            KP.GridGeometry.of(cfg.grid),
            KP.MotionModel.of(cfg, np.float32(0.1)),
            KP.MassUpdate.of(cfg, 0.1),
            KP.VelocityMoments.of(cfg),
            KP.BirthModel.of(cfg),
            KP.ScanGeometry.of(cfg, origin),
            KP.ScanEvidence.of(cfg),
            KP.GrowthRules.of(cfg, np.float32(0.0)),
            KP.NarrowRule.of(cfg, np.nan),
        ]

    for got, want in zip(settings(odd), settings(DogmConfig())):
        assert numba.typeof(got) == numba.typeof(want), type(got).__name__
        hints = typing.get_type_hints(type(got))
        for name, value in zip(got._fields, got):
            assert type(value) is hints[name], (type(got).__name__, name, type(value))


def test_the_occupied_mass_chunks_cover_every_beam_once_and_a_phase_never_writes_a_row_twice():
    """_occupied_mass writes the even chunks in parallel, then the odd ones, then (where the count
    is odd) the last: within a phase no two chunks may write one scan row, a chunk writing its
    beams and `spread` more on either side, across the wrap."""
    from dogmflow.dogm_filter.scan_fill import occupied_chunks

    for n_beams in range(1, 200):
        for spread in range(0, 9):
            size, count = occupied_chunks(n_beams, spread)
            bounds = [(k * size, n_beams if k == count - 1 else (k + 1) * size) for k in range(count)]
            assert sorted(b for lo, hi in bounds for b in range(lo, hi)) == list(range(n_beams))
            paired = count - count % 2
            phases = [range(0, paired, 2), range(1, paired, 2), range(paired, count)]
            for phase in phases:
                seen: set[int] = set()
                for k in phase:
                    lo, hi = bounds[k]
                    rows = {(b + d) % n_beams for b in range(lo, hi) for d in range(-spread, spread + 1)}
                    assert not rows & seen, (n_beams, spread, k)
                    seen |= rows


WARM_UP_CHECK = """
from dogmflow.dogm_filter import measurement, particles, scan_fill, states, warmup
kernels = [particles.predict, particles.counting_sort, particles.update_cells, particles.births]
kernels += [particles.resample, particles.warp_grid, measurement._to_grid, scan_fill.fill_scan]
kernels += [states._structure_tensor]
assert not any(k.signatures for k in kernels)  # a fresh process: nothing compiled or loaded yet
assert warmup.compile_kernels() > 0
print([k.__name__ for k in kernels if not k.signatures])
"""


@pytest.mark.slow  # a process of its own
def test_the_warm_up_compiles_the_kernels_a_sweep_calls():
    """``warmup.compile_kernels`` (run by the demo beside its world writers, timed by the bench),
    in a fresh process: after it, the kernel of every step holds a compiled version (compiled, or
    loaded from the cache, which is what a later process then finds)."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", WARM_UP_CHECK], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "[]", f"kernels the warm-up leaves uncompiled: {done.stdout}"

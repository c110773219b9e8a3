"""Numba kernels of the particle DOGM filter (Nuss et al., IJRR 2018), one function per step.

Layout: particles are structure-of-arrays, state ``px, py`` (m) and ``vx, vy`` (m/s) as
<np.float32: n> in the ego frame of the current sweep, weights ``w`` <np.float64: n> (0 = dead).
Cells are flattened ``r * W + c`` on the :class:`~datasets.grid.GridSpec`; kernels take the
grid as a :class:`~dogm_filter.kernel_params.GridGeometry` (x0, y0, res, rows H, cols W) where
(x0, y0) is the metric centre of cell (0, 0), read off ``GridSpec.metres_from_cell(0, 0)``, so
that x = x0 - r * res, y = y0 - c * res, and a point's cell is floor(H / 2 - 0.5 - x / res +
0.5), ``GridSpec.cell_index``'s arithmetic to the last bit (tests/dogm_filter/test_dogm_kernels.py checks
both on random points and cell borders). A float becomes an index only after a range check, so
any finite or non-finite input is safe.

The filter's settings come grouped by meaning, as the NamedTuples of
:mod:`dogm_filter.kernel_params` (grid, motion, mass update, velocity moments, births). Every
kernel is deterministic whatever the thread count: parallel loops write disjoint outputs,
reductions run in a fixed order, and draws come from :mod:`dogm_filter.rng`.
:mod:`dogm_filter.reference` is the same algorithm in plain NumPy.
"""

from __future__ import annotations

import numba as nb
import numpy as np


# -- counter-based draws: the compiled twins of dogm_filter/rng.py (same bits) -----------------
@nb.njit(cache=True, inline="always")
def _splitmix_nb(z):  # pragma: no cover - compiled
    """splitmix64, as rng._splitmix_np."""
    z = z + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@nb.njit(cache=True, inline="always")
def uniform_nb(key, index):  # pragma: no cover - compiled
    z = _splitmix_nb(key + np.uint64(index))
    return np.float64(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@nb.njit(cache=True, inline="always")
def normal_pair_nb(key_a, key_b, index):  # pragma: no cover - compiled
    radius = np.sqrt(-2.0 * np.log(1.0 - uniform_nb(key_a, index)))
    angle = 2.0 * np.pi * uniform_nb(key_b, index)
    return radius * np.cos(angle), radius * np.sin(angle)


@nb.njit(cache=True, inline="always")
def near_normal_nb(key, index):  # pragma: no cover - compiled
    """rng.near_normal_np: the four 16-bit lanes of one splitmix64 draw, summed."""
    z = _splitmix_nb(key + np.uint64(index))
    total = 0.0
    for j in range(4):
        total += np.float64((z >> np.uint64(16 * j)) & np.uint64(0xFFFF))
    return ((total + 2.0) * (1.0 / 65536.0) - 2.0) * 1.7320508075688772


@nb.njit(parallel=True, cache=True)
def predict(px, py, vx, vy, w, age, new_from_old, keys, motion, grid):  # pragma: no cover
    """Constant-velocity prediction with noise, then the SE(2) ego motion; returns each particle's cell.

    :param px, py, vx, vy: <np.float32: n> particle state (m, m/s), updated in place; ``w``
        <np.float64: n> weights, times p_survival (0 once a particle leaves the grid).
    :param age: <np.uint8: n> sweeps each particle has been predicted (0 = newborn), incremented.
    :param new_from_old: <np.float64: 3, 3> planar transform from the previous ego frame to the new one.
    :param keys: <np.uint64: 4> stream keys of the noise on x, y, vx, vy (near-normals, see rng).
    :param motion: :class:`~dogm_filter.kernel_params.MotionModel` (dt, noise, survival, speed cap).
    :param grid: :class:`~dogm_filter.kernel_params.GridGeometry`.
    :return: <np.int32: n> flat cell index, -1 for dead particles and those that left the grid
        (int32: half the memory traffic of the sort that reads it twice; grids hold < 2^31 cells).
    """
    dt, sigma_pos, sigma_vel = motion.dt, motion.sigma_pos, motion.sigma_vel
    p_survival, max_speed = motion.p_survival, motion.max_speed
    res, H, W = grid.res, grid.rows, grid.cols
    n = px.shape[0]
    cell = np.empty(n, dtype=np.int32)
    c00, c01, c10, c11 = new_from_old[0, 0], new_from_old[0, 1], new_from_old[1, 0], new_from_old[1, 1]
    t0, t1 = new_from_old[0, 2], new_from_old[1, 2]
    # Branch-free (selects, every store made) so that LLVM vectorises the loop; the result is
    # bit-identical to an early exit for dead particles with conditional stores.
    for i in nb.prange(n):
        alive = w[i] > 0.0
        ax = vx[i] + sigma_vel * near_normal_nb(keys[2], i)
        ay = vy[i] + sigma_vel * near_normal_nb(keys[3], i)
        speed = np.sqrt(ax * ax + ay * ay)
        clip = max_speed / speed if speed > max_speed else 1.0
        ax *= clip
        ay *= clip
        bx = px[i] + vx[i] * dt + sigma_pos * near_normal_nb(keys[0], i)
        by = py[i] + vy[i] * dt + sigma_pos * near_normal_nb(keys[1], i)
        nx = np.float32(c00 * bx + c01 * by + t0)
        ny = np.float32(c10 * bx + c11 * by + t1)
        # GridSpec.cell_index's own arithmetic on the stored float32 position, so that a point on
        # a cell border falls the same way. The index is used only where the float is in range:
        # int() of a huge or NaN float is undefined (INT64_MIN on x86).
        rf = (H / 2.0 - 0.5 - np.float64(nx) / res) + 0.5
        cf = (W / 2.0 - 0.5 - np.float64(ny) / res) + 0.5
        inside = alive and (rf >= 0.0 and rf < H and cf >= 0.0 and cf < W)  # NaN fails too
        px[i] = nx if alive else px[i]
        py[i] = ny if alive else py[i]
        vx[i] = np.float32(c00 * ax + c01 * ay) if alive else vx[i]
        vy[i] = np.float32(c10 * ax + c11 * ay) if alive else vy[i]
        w[i] = w[i] * p_survival if inside else 0.0
        cell[i] = np.int32(np.int64(rf) * W + np.int64(cf)) if inside else -1  # floor: rf, cf >= 0
        a = age[i]
        age[i] = a + np.uint8(1) if (inside and a < 255) else a
    return cell


#: Cells per block of the counting sort's parallel prefix sum (any size gives the same result).
SORT_BLOCKS = 64


@nb.njit(parallel=True, cache=True)
def counting_sort(cell, n_cells):  # pragma: no cover
    """Particles grouped by cell: histogram, exclusive prefix sum, scatter. O(V + C).

    Parallel over a few contiguous chunks of particles, each with its own histogram; chunk k
    writes after chunks 0..k-1 within every cell, so the result is the serial one. The prefix
    sum runs over SORT_BLOCKS blocks of cells in parallel, after a serial pass over the blocks'
    totals (integers: exact in any order).

    :return: (starts <np.int32: n_cells + 1>, order <np.int32: n_alive>): the particles of cell c
        are ``order[starts[c]:starts[c + 1]]``, in increasing particle index (int32: the update
        and the resampling read both twice; a population holds < 2^31 particles).
    """
    n = cell.shape[0]
    # Two chunks run the particle passes in parallel; each keeps a histogram of every cell, so
    # more chunks would lengthen the passes over cells.
    n_chunks = 2
    bounds = np.linspace(0, n, n_chunks + 1).astype(np.int64)
    counts = np.zeros((n_chunks, n_cells), dtype=np.int32)  # counts, then write positions (< 2^31)
    for k in nb.prange(n_chunks):
        for i in range(bounds[k], bounds[k + 1]):
            if cell[i] >= 0:
                counts[k, cell[i]] += 1
    size = (n_cells + SORT_BLOCKS - 1) // SORT_BLOCKS
    block_start = np.zeros(SORT_BLOCKS + 1, dtype=np.int64)
    for b in nb.prange(SORT_BLOCKS):
        total = 0
        for c in range(b * size, min((b + 1) * size, n_cells)):
            for k in range(n_chunks):
                total += counts[k, c]
        block_start[b + 1] = total
    for b in range(SORT_BLOCKS):
        block_start[b + 1] += block_start[b]
    starts = np.empty(n_cells + 1, dtype=np.int32)
    starts[n_cells] = block_start[SORT_BLOCKS]
    for b in nb.prange(SORT_BLOCKS):  # per-chunk offsets inside each cell, then the cell's start
        run = block_start[b]
        for c in range(b * size, min((b + 1) * size, n_cells)):
            starts[c] = run
            for k in range(n_chunks):
                here = counts[k, c]
                counts[k, c] = run
                run += here
    order = np.empty(starts[n_cells], dtype=np.int32)
    for k in nb.prange(n_chunks):
        for i in range(bounds[k], bounds[k + 1]):
            c = cell[i]
            if c >= 0:
                order[counts[k, c]] = i
                counts[k, c] += 1
    return starts, order


@nb.njit(cache=True, inline="always")
def _updated_masses(w_sum, zo, zf, free_prev, mass):  # pragma: no cover - compiled
    """One cell's predicted masses, combined with its measurement (Dempster's rule), and the
    newborn share of the posterior occupied mass.

    :param w_sum: the cell's predicted particle weight; ``zo``, ``zf`` its measured occupied and
        free mass (float64); ``free_prev`` its last posterior free mass, warped (float32).
    :param mass: :class:`~dogm_filter.kernel_params.MassUpdate`.
    :return: (occupied, free, newborn) posterior masses, float64.
    """
    mo_p = min(w_sum, mass.max_cell_mass)
    if zo + zf < mass.unobserved_mass:
        mo_p *= mass.unobserved_decay
    mf_p = mass.free_decay * free_prev
    if zf < mass.unobserved_mass:
        mf_p *= mass.unseen_free_decay
    mf_p = min(mf_p, 1.0 - mo_p)
    mu_p = 1.0 - mo_p - mf_p
    zu = 1.0 - zo - zf
    k = mf_p * zo + mo_p * zf
    mo = (mo_p * zu + mu_p * zo + mo_p * zo) / (1.0 - k)
    mf = (mf_p * zu + mu_p * zf + mf_p * zf) / (1.0 - k)
    p_birth = mass.p_birth
    b = mo * p_birth * (1.0 - mo_p) / (mo_p + p_birth * (1.0 - mo_p))
    return mo, mf, b


@nb.njit(cache=True, inline="always")
def _reweight_and_moments(w, vx, vy, age, order, lo, hi, scale, min_age, min2):  # pragma: no cover
    """Scale the weights of one cell's particles ``order[lo:hi]`` by ``scale`` (in place), and
    return the moments of the aged ones' velocities: (mean x, mean y, var_x, cov_xy, var_y,
    share of the cell's weight aged and faster than sqrt(min2), share aged at all), all 0 where
    no particle is aged."""
    mx = my = vxx = vxy = vyy = f_share = a_share = 0.0
    s_all = s = sx = sy = sxx = sxy = syy = sf = 0.0
    for j in range(lo, hi):
        i = order[j]
        wi = w[i] * scale
        w[i] = wi
        s_all += wi
        if age[i] < min_age:
            continue
        ax, ay = np.float64(vx[i]), np.float64(vy[i])
        s += wi
        sx += wi * ax
        sy += wi * ay
        sxx += wi * ax * ax
        sxy += wi * ax * ay
        syy += wi * ay * ay
        if ax * ax + ay * ay > min2:
            sf += wi
    if s > 0.0:
        mx, my = sx / s, sy / s
        vxx = max(sxx / s - mx * mx, 0.0)
        vxy = sxy / s - mx * my
        vyy = max(syy / s - my * my, 0.0)
        f_share = sf / s_all
        a_share = s / s_all
    return mx, my, vxx, vxy, vyy, f_share, a_share


@nb.njit(parallel=True, cache=True)
def update_cells(starts, order, w, vx, vy, age, free_prev, z_occ, z_free, mass, moments):  # pragma: no cover
    """Per cell, in one pass: predicted masses, Dempster-Shafer update, persistent / newborn split,
    persistent reweighting ``w <- w rho_p / sum(w)``, the velocity moments, and the DOGM with
    every occupied cell static (states.four_states then splits off the dynamic mass).

    :param starts, order: the particles grouped by cell (:func:`counting_sort`); ``w``
        <np.float64: n> their weights, rescaled in place; ``vx, vy`` <np.float32: n>, ``age``
        <np.uint8: n>.
    :param free_prev: <np.float32: C> last posterior free mass, already warped into this frame;
        ``z_occ``, ``z_free`` <np.float32: C> the measurement.
    :param mass: :class:`~dogm_filter.kernel_params.MassUpdate`. Its ``unobserved_decay`` is the
        factor on the predicted occupied mass of cells the sweep did not observe (z_occ + z_free
        below ``unobserved_mass``): particles that wander into occluded or unseen space fade
        instead of being kept there uncontradicted. Its ``unseen_free_decay`` is the factor on the
        predicted free mass of cells the sweep does not see free (z_free below
        ``unobserved_mass``: hidden, occupied, or in an occupied Gaussian's tail). A road cell
        seen free one sweep ago may hold the vehicle that drove onto it and now hides it; kept,
        that memory reads free inside the vehicle's body.
    :param moments: :class:`~dogm_filter.kernel_params.VelocityMoments`. Only particles
        ``min_age`` sweeps old carry velocity. A newborn's velocity is a guess that a few sweeps
        of landing on occupied cells have yet to confirm, and counting it biases the mean toward
        zero at the edges where new occupancy appears.
    :return: (P, V, cov, rho_b, rho_p, fast, aged): P <np.float32: 4, C> [free, occupied, 0,
        unknown] masses; V <np.float32: 2, C> and cov <np.float32: 3, C> (var_x, cov_xy, var_y)
        the mean and covariance of the aged particles' velocities where the persistent mass
        exceeds 1e-6, else 0; rho_b <np.float64: C> newborn and rho_p <np.float32: C>
        persistent occupied mass; fast and aged <np.float32: C>: the share of the cell's
        persistent mass that is aged and faster than ``min_speed``, and that is aged at all.
    """
    n_cells = z_occ.shape[0]
    P = np.empty((4, n_cells), dtype=np.float32)
    V = np.empty((2, n_cells), dtype=np.float32)
    cov = np.empty((3, n_cells), dtype=np.float32)
    rho_b = np.empty(n_cells)
    rho_p = np.empty(n_cells, dtype=np.float32)
    fast = np.empty(n_cells, dtype=np.float32)
    aged = np.empty(n_cells, dtype=np.float32)
    min_speed, min_age = moments.min_speed, moments.min_age
    min2 = min_speed * min_speed
    for c in nb.prange(n_cells):
        lo, hi = starts[c], starts[c + 1]
        w_sum = 0.0
        for j in range(lo, hi):
            w_sum += w[order[j]]
        mo, mf, b = _updated_masses(w_sum, np.float64(z_occ[c]), np.float64(z_free[c]), free_prev[c], mass)
        P[0, c] = mf
        P[1, c] = mo
        P[2, c] = 0.0
        P[3, c] = max(1.0 - mo - mf, 0.0)
        rho_b[c] = b
        rho_p[c] = mo - b
        mx = my = vxx = vxy = vyy = f_share = a_share = 0.0
        if w_sum > 0.0:
            mx, my, vxx, vxy, vyy, f_share, a_share = _reweight_and_moments(
                w, vx, vy, age, order, lo, hi, (mo - b) / w_sum, min_age, min2
            )
        if not (mo - b > 1e-6):  # no persistent mass: no velocity to show
            mx = my = vxx = vxy = vyy = 0.0
        V[0, c], V[1, c] = mx, my
        cov[0, c], cov[1, c], cov[2, c] = vxx, vxy, vyy
        fast[c] = f_share
        aged[c] = a_share
    return P, V, cov, rho_b, rho_p, fast, aged


#: Blocks of cells that the systematic draws' walk runs over in parallel (any count gives the
#: same draws).
WALK_BLOCKS = 64


@nb.njit(parallel=True, cache=True)
def _systematic_cells(mass, n, offset):  # pragma: no cover
    """Cell of each of ``n`` systematic draws over ``mass``: the first c whose running sum
    exceeds the draw's position ``(j + offset) * total / n`` (the last cell if none does).

    The running sum is taken once, serially (the float64 additions in cell order, so every
    position compares against the same bits whatever the thread count), and recorded at the end
    of each of WALK_BLOCKS blocks of cells. The positions rise with j, so each block's draws are
    one run of j, found from those recorded sums; the blocks are then walked in parallel, each
    from its recorded start: the serial walk's result, bit for bit.

    :param mass: <np.float64: C> non-negative; :param n: draws; :param offset: in [0, 1).
    :return: (cells <np.int32: n>, empty if the total mass is 0 or n is 0; total mass).
    """
    n_cells = mass.shape[0]
    out = np.empty(n, dtype=np.int32)  # the filter holds < 2^31 cells and particles
    size = (n_cells + WALK_BLOCKS - 1) // WALK_BLOCKS
    sum_after = np.empty(WALK_BLOCKS)  # the running sum at the end of each block
    total = 0.0
    for b in range(WALK_BLOCKS):
        for c in range(b * size, min((b + 1) * size, n_cells)):
            total += mass[c]
        sum_after[b] = total
    if total <= 0.0 or n == 0:
        return out[:0], total
    step = total / n
    first = np.empty(WALK_BLOCKS + 1, dtype=np.int64)  # the first draw of each block
    first[0], first[WALK_BLOCKS] = 0, n
    for b in nb.prange(1, WALK_BLOCKS):  # the first j whose position reaches the blocks before
        if b * size >= n_cells:  # no cells: the draws past the last cell's sum stay with it (clamp)
            first[b] = n
            continue
        reach = sum_after[b - 1]
        guess = np.ceil(reach / step - offset)
        j = n if not (guess < n) else max(np.int64(guess), 0)  # compared as a float: no int of inf
        while j > 0 and (j - 1 + offset) * step >= reach:
            j -= 1
        while j < n and (j + offset) * step < reach:
            j += 1
        first[b] = j
    for b in nb.prange(WALK_BLOCKS):
        lo = b * size
        if lo >= n_cells:
            continue
        hi = min(lo + size, n_cells)
        c = lo
        acc = (sum_after[b - 1] if b > 0 else 0.0) + mass[lo]
        for j in range(first[b], first[b + 1]):
            pos = (j + offset) * step
            while acc <= pos and c < hi - 1:
                c += 1
                acc += mass[c]
            out[j] = c
    return out, total


@nb.njit(parallel=True, cache=True)
def births(rho_b, n_births, keys, offset, birth, grid):  # pragma: no cover
    """Newborn particles spread over the cells by rho_b (systematic), uniform inside their cell.

    :param rho_b: <np.float64: C> newborn occupied mass per flat cell; ``n_births`` draws.
    :param keys: <np.uint64: 4> streams: x, y, and the velocity pair.
    :param offset: the systematic draws' offset in [0, 1).
    :param birth: :class:`~dogm_filter.kernel_params.BirthModel` (velocity spread and cap).
    :param grid: :class:`~dogm_filter.kernel_params.GridGeometry`.
    :return: (px, py, vx, vy <np.float32: m>, w <np.float64: m>), each newborn of cell c weighing
        rho_b[c] / (newborns in c).
    """
    sigma_birth, max_speed = birth.sigma_vel, birth.max_speed
    x0, y0, res, W = grid.x0, grid.y0, grid.res, grid.cols
    cells, _ = _systematic_cells(rho_b, n_births, offset)
    m = cells.shape[0]
    per_cell = np.empty(m, dtype=np.int64)  # newborns in the cell of newborn j: the cells come sorted
    run = 0
    for j in range(m):  # forwards: the place in the cell's run ...
        run = run + 1 if j > 0 and cells[j] == cells[j - 1] else 1
        per_cell[j] = run
    for j in range(m - 2, -1, -1):  # ... backwards: the run's length
        if cells[j] == cells[j + 1]:
            per_cell[j] = per_cell[j + 1]
    bx = np.empty(m, dtype=np.float32)
    by = np.empty(m, dtype=np.float32)
    bvx = np.empty(m, dtype=np.float32)
    bvy = np.empty(m, dtype=np.float32)
    bw = np.empty(m)
    for j in nb.prange(m):
        c = cells[j]
        r, col = c // W, c % W
        bx[j] = x0 - (r + uniform_nb(keys[0], j) - 0.5) * res
        by[j] = y0 - (col + uniform_nb(keys[1], j) - 0.5) * res
        nx, ny = normal_pair_nb(keys[2], keys[3], j)
        ax = sigma_birth * nx
        ay = sigma_birth * ny
        speed = np.sqrt(ax * ax + ay * ay)
        if speed > max_speed:
            ax *= max_speed / speed
            ay *= max_speed / speed
        bvx[j] = ax
        bvy[j] = ay
        bw[j] = rho_b[c] / per_cell[j]
    return bx, by, bvx, bvy, bw


@nb.njit(parallel=True, cache=True)
def resample(px, py, vx, vy, w, age, order, bx, by, bvx, bvy, bw, n_out, offset):  # pragma: no cover
    """Systematic resampling of persistent + newborn particles down to ``n_out``, equal weights.

    The persistent particles are walked in ``order`` (grouped by cell), so the survivors come out
    grouped by cell too: the next sweep's per-cell loops then read memory almost sequentially.

    :return: (px, py, vx, vy, w, age) of the ``n_out`` survivors (newborns of age 0); all weights
        0 if nothing is occupied.
    """
    n_p = order.shape[0]
    weights = np.empty(n_p + bw.shape[0])
    for j in nb.prange(n_p):
        weights[j] = w[order[j]]
    weights[n_p:] = bw
    picks, total = _systematic_cells(weights, n_out, offset)
    if picks.shape[0] == 0:
        z = np.zeros(n_out, dtype=np.float32)
        return z, z.copy(), z.copy(), z.copy(), np.zeros(n_out), np.zeros(n_out, dtype=np.uint8)
    opx = np.empty(n_out, dtype=np.float32)  # every survivor is written below
    opy = np.empty(n_out, dtype=np.float32)
    ovx = np.empty(n_out, dtype=np.float32)
    ovy = np.empty(n_out, dtype=np.float32)
    ow = np.empty(n_out)
    oage = np.empty(n_out, dtype=np.uint8)
    share = total / n_out
    for k in nb.prange(n_out):
        j = picks[k]
        if j < n_p:
            i = order[j]
            opx[k], opy[k], ovx[k], ovy[k], oage[k] = px[i], py[i], vx[i], vy[i], age[i]
        else:
            i = j - n_p
            opx[k], opy[k], ovx[k], ovy[k], oage[k] = bx[i], by[i], bvx[i], bvy[i], 0
        ow[k] = share
    return opx, opy, ovx, ovy, ow, oage


@nb.njit(parallel=True, cache=True, error_model="numpy")
def warp_grid(src, old_from_new, grid):  # pragma: no cover
    """Resample a <np.float32: H, W> grid of the old ego frame into the new one (bilinear, 0 outside).

    :param old_from_new: <np.float64: 3, 3> planar transform from the new ego frame to the old one.
    :param grid: :class:`~dogm_filter.kernel_params.GridGeometry` (``res`` > 0: the NumPy error
        model lets the divisions vectorise, with no zero check).
    """
    x0, y0, res, H, W = grid.x0, grid.y0, grid.res, grid.rows, grid.cols
    out = np.zeros((H, W), dtype=np.float32)
    a00, a01, a10, a11 = old_from_new[0, 0], old_from_new[0, 1], old_from_new[1, 0], old_from_new[1, 1]
    t0, t1 = old_from_new[0, 2], old_from_new[1, 2]
    for r in nb.prange(H):
        x = x0 - r * res
        # A row's source coordinates first, in a loop without branches that LLVM vectorises (the
        # two divisions are most of the arithmetic); then the taps, which gather.
        rfs = np.empty(W)
        cfs = np.empty(W)
        for c in range(W):
            y = y0 - c * res
            rfs[c] = (x0 - (a00 * x + a01 * y + t0)) / res
            cfs[c] = (y0 - (a10 * x + a11 * y + t1)) / res
        for c in range(W):
            rf, cf = rfs[c], cfs[c]
            if not (rf > -1.0 and rf < H and cf > -1.0 and cf < W):  # no tap inside (or NaN)
                continue
            r0 = np.int64(np.floor(rf))
            c0 = np.int64(np.floor(cf))
            fr, fc = rf - r0, cf - c0
            acc = 0.0
            for dr in range(2):
                rr = r0 + dr
                if rr < 0 or rr >= H:
                    continue
                wr = fr if dr else 1.0 - fr
                for dc in range(2):
                    cc = c0 + dc
                    if cc < 0 or cc >= W:
                        continue
                    acc += wr * (fc if dc else 1.0 - fc) * src[rr, cc]
            out[r, c] = acc
    return out

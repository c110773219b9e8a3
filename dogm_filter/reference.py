"""The particle DOGM filter's steps in plain, vectorised NumPy: no Numba.

Each function mirrors the kernel of the same name in :mod:`dogm_filter.particles` and takes the
same arguments, so that the filter can run on either (``DogmFilter(backend='numpy')``). It is the
reference for the speed ratio in ``bench/dogm_filter.py`` and the cross-check in the tests: with
the same draws (:mod:`dogm_filter.rng`) both give the same DOGM to float tolerance.
"""

from __future__ import annotations

import numpy as np

from .rng import near_normal_np, normal_pair_np, uniform_np


def predict(px, py, vx, vy, w, age, new_from_old, keys, motion, grid):
    dt, sigma_pos, sigma_vel = motion.dt, motion.sigma_pos, motion.sigma_vel
    p_survival, max_speed = motion.p_survival, motion.max_speed
    res, H, W = grid.res, grid.rows, grid.cols
    alive = w > 0.0
    idx = np.arange(px.shape[0])
    # float64 arithmetic on float32 storage, as the kernel does (NumPy would stay in float32).
    px64, py64, vx64, vy64 = (a.astype(np.float64) for a in (px, py, vx, vy))
    ax, ay = vx64 + sigma_vel * near_normal_np(keys[2], idx), vy64 + sigma_vel * near_normal_np(keys[3], idx)
    speed = np.sqrt(ax * ax + ay * ay)
    scale = np.where(speed > max_speed, max_speed / np.maximum(speed, 1e-12), 1.0)
    ax, ay = ax * scale, ay * scale
    bx = px64 + vx64 * dt + sigma_pos * near_normal_np(keys[0], idx)
    by = py64 + vy64 * dt + sigma_pos * near_normal_np(keys[1], idx)
    R, t = new_from_old[:2, :2], new_from_old[:2, 2]
    nx, ny = R[0, 0] * bx + R[0, 1] * by + t[0], R[1, 0] * bx + R[1, 1] * by + t[1]
    nvx, nvy = R[0, 0] * ax + R[0, 1] * ay, R[1, 0] * ax + R[1, 1] * ay
    # the cell of the stored float32 position in GridSpec.cell_index's arithmetic, range-checked
    # before the cast, as in the kernel (a huge or NaN float has no int64)
    with np.errstate(over="ignore", invalid="ignore"):
        nx32, ny32 = nx.astype(np.float32).astype(np.float64), ny.astype(np.float32).astype(np.float64)
    rf, cf = (H / 2.0 - 0.5 - nx32 / res) + 0.5, (W / 2.0 - 0.5 - ny32 / res) + 0.5
    inside = alive & (rf >= 0) & (rf < H) & (cf >= 0) & (cf < W)
    r = np.where(inside, rf, 0.0).astype(np.int64)
    c = np.where(inside, cf, 0.0).astype(np.int64)
    px[alive], py[alive] = nx[alive], ny[alive]
    vx[alive], vy[alive] = nvx[alive], nvy[alive]
    w[:] = np.where(inside, w * p_survival, 0.0)
    age[inside] = np.minimum(age[inside].astype(np.int64) + 1, 255)
    return np.where(inside, r * W + c, -1).astype(np.int32)


def counting_sort(cell, n_cells):
    alive = np.flatnonzero(cell >= 0)
    order = alive[np.argsort(cell[alive], kind="stable")].astype(np.int32)
    starts = np.zeros(n_cells + 1, dtype=np.int32)
    np.cumsum(np.bincount(cell[alive], minlength=n_cells), out=starts[1:])
    return starts, order


def _cell_of_sorted(starts):
    """Cell index of each entry of ``order``."""
    return np.repeat(np.arange(starts.shape[0] - 1), np.diff(starts))


def update_cells(starts, order, w, vx, vy, age, free_prev, z_occ, z_free, mass, moments):
    """Masses, split, reweighting and moments: the two vectorised halves of the fused kernel."""
    m_occ, m_free, rho_b, rho_p, w_sum = _masses(starts, order, w, free_prev, z_occ, z_free, mass)
    mx, my, cxx, cxy, cyy, fast, aged = _reweight_and_moments(
        starts, order, w, vx, vy, age, w_sum, rho_p, moments.min_speed, moments.min_age
    )
    P, V, cov = static_dogm(m_occ, m_free, rho_p, (mx, my), (cxx, cxy, cyy))
    f32 = np.float32
    return P, V, cov, rho_b, rho_p.astype(f32), fast.astype(f32), aged.astype(f32)


def static_dogm(m_occ, m_free, rho_p, mean, var):
    """The DOGM that particles.update_cells writes, every occupied cell static: P <np.float32:
    4, C> [free, occupied, 0, unknown], V <np.float32: 2, C> the ``mean`` (vx, vy) and cov
    <np.float32: 3, C> the ``var`` (var_x, cov_xy, var_y) where rho_p > 1e-6, else 0."""
    f32 = np.float32
    P = np.stack([m_free, m_occ, np.zeros_like(m_occ), np.maximum(1.0 - m_occ - m_free, 0.0)]).astype(f32)
    shown = rho_p > 1e-6  # no persistent mass: no velocity to show
    V = np.stack([np.where(shown, q, 0.0) for q in mean]).astype(f32)
    cov = np.stack([np.where(shown, q, 0.0) for q in var]).astype(f32)
    return P, V, cov


def _masses(starts, order, w, free_prev, z_occ, z_free, mass):
    """The kernel's _updated_masses on every cell: (m_occ, m_free, rho_b, rho_p, w_sum) <np.float64: C>."""
    unobserved_mass, p_birth, max_cell_mass = mass.unobserved_mass, mass.p_birth, mass.max_cell_mass
    n_cells = z_occ.shape[0]
    w_sum = np.bincount(_cell_of_sorted(starts), weights=w[order], minlength=n_cells)
    zo, zf = z_occ.astype(np.float64), z_free.astype(np.float64)
    mo_p = np.minimum(w_sum, max_cell_mass)
    mo_p = np.where(zo + zf < unobserved_mass, mo_p * mass.unobserved_decay, mo_p)
    mf_p = mass.free_decay * free_prev.astype(np.float64)
    mf_p = np.minimum(np.where(zf < unobserved_mass, mf_p * mass.unseen_free_decay, mf_p), 1.0 - mo_p)
    mu_p = 1.0 - mo_p - mf_p
    zu = 1.0 - zo - zf
    k = mf_p * zo + mo_p * zf
    m_occ = (mo_p * zu + mu_p * zo + mo_p * zo) / (1.0 - k)
    m_free = (mf_p * zu + mu_p * zf + mf_p * zf) / (1.0 - k)
    rho_b = m_occ * p_birth * (1.0 - mo_p) / (mo_p + p_birth * (1.0 - mo_p))
    return m_occ, m_free, rho_b, m_occ - rho_b, w_sum


def _reweight_and_moments(starts, order, w, vx, vy, age, w_sum, rho_p, min_speed, min_age):
    n_cells = w_sum.shape[0]
    cell = _cell_of_sorted(starts)
    scale = np.divide(rho_p, w_sum, out=np.zeros(n_cells), where=w_sum > 0)
    wi = w[order] * scale[cell]
    w[order] = wi
    s_all = np.bincount(cell, weights=wi, minlength=n_cells)
    wi = wi * (age[order] >= min_age)
    ax, ay = vx[order].astype(np.float64), vy[order].astype(np.float64)
    sums = [
        np.bincount(cell, weights=wi * q, minlength=n_cells) for q in (1.0, ax, ay, ax * ax, ax * ay, ay * ay)
    ]
    sums.append(
        np.bincount(cell, weights=wi * (ax * ax + ay * ay > min_speed * min_speed), minlength=n_cells)
    )
    s = sums[0]
    ok = s > 0
    inv = np.divide(1.0, s, out=np.zeros(n_cells), where=ok)
    mx, my = sums[1] * inv, sums[2] * inv
    cxx = np.where(ok, np.maximum(sums[3] * inv - mx * mx, 0.0), 0.0)
    cxy = np.where(ok, sums[4] * inv - mx * my, 0.0)
    cyy = np.where(ok, np.maximum(sums[5] * inv - my * my, 0.0), 0.0)
    share = lambda x: np.divide(x, s_all, out=np.zeros(n_cells), where=s_all > 0)  # noqa: E731
    return mx, my, cxx, cxy, cyy, share(sums[6]), np.where(ok, share(s), 0.0)


def _systematic_cells(mass, n, offset):
    cumulative = np.cumsum(mass)  # sequential, like the kernel: the same total to the last bit
    total = float(cumulative[-1]) if mass.shape[0] else 0.0
    if total <= 0.0 or n == 0:
        return np.zeros(0, dtype=np.int64), total
    positions = (np.arange(n) + offset) * (total / n)
    picks = np.searchsorted(cumulative, positions, side="right")
    return np.minimum(picks, mass.shape[0] - 1), total


def births(rho_b, n_births, keys, offset, birth, grid):
    sigma_birth, max_speed = birth.sigma_vel, birth.max_speed
    x0, y0, res, W = grid.x0, grid.y0, grid.res, grid.cols
    cells, _ = _systematic_cells(rho_b, n_births, offset)
    per_cell = np.bincount(cells, minlength=rho_b.shape[0])
    j = np.arange(cells.shape[0])
    r, col = cells // W, cells % W
    bx = x0 - (r + uniform_np(keys[0], j) - 0.5) * res
    by = y0 - (col + uniform_np(keys[1], j) - 0.5) * res
    nx, ny = normal_pair_np(keys[2], keys[3], j)
    ax, ay = sigma_birth * nx, sigma_birth * ny
    speed = np.sqrt(ax * ax + ay * ay)
    scale = np.where(speed > max_speed, max_speed / np.maximum(speed, 1e-12), 1.0)
    f32 = np.float32
    return (
        bx.astype(f32),
        by.astype(f32),
        (ax * scale).astype(f32),
        (ay * scale).astype(f32),
        rho_b[cells] / per_cell[cells],
    )


def resample(px, py, vx, vy, w, age, order, bx, by, bvx, bvy, bw, n_out, offset):
    weights = np.concatenate((w[order], bw))
    picks, total = _systematic_cells(weights, n_out, offset)
    if picks.shape[0] == 0:
        z = np.zeros(n_out, dtype=np.float32)
        return z, z.copy(), z.copy(), z.copy(), np.zeros(n_out), np.zeros(n_out, dtype=np.uint8)
    newborn_age = np.zeros(bw.shape[0], dtype=np.uint8)
    cat = [
        np.concatenate((a[order], b))[picks]
        for a, b in ((px, bx), (py, by), (vx, bvx), (vy, bvy), (age, newborn_age))
    ]
    return cat[0], cat[1], cat[2], cat[3], np.full(n_out, total / n_out), cat[4]


def warp_grid(src, old_from_new, grid):
    x0, y0, res, H, W = grid.x0, grid.y0, grid.res, grid.rows, grid.cols
    r, c = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    x, y = x0 - r * res, y0 - c * res
    xs = old_from_new[0, 0] * x + old_from_new[0, 1] * y + old_from_new[0, 2]
    ys = old_from_new[1, 0] * x + old_from_new[1, 1] * y + old_from_new[1, 2]
    rf, cf = (x0 - xs) / res, (y0 - ys) / res
    some = (rf > -1.0) & (rf < H) & (cf > -1.0) & (cf < W)  # as the kernel: cast only in range
    rf, cf = np.where(some, rf, -2.0), np.where(some, cf, -2.0)
    r0, c0 = np.floor(rf).astype(np.int64), np.floor(cf).astype(np.int64)
    fr, fc = rf - r0, cf - c0
    out = np.zeros((H, W))
    for dr, wr in ((0, 1.0 - fr), (1, fr)):
        for dc, wc in ((0, 1.0 - fc), (1, fc)):
            rr, cc = r0 + dr, c0 + dc
            ok = (rr >= 0) & (rr < H) & (cc >= 0) & (cc < W)
            out[ok] += (wr * wc)[ok] * src[rr[ok], cc[ok]]
    return out.astype(np.float32)

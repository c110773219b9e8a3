"""The four DOGM states per cell, from the masses and the particles' velocity statistics.

How, and why that way:

- ``free = m_F`` and ``unk = m_U = 1 - m_O - m_F``: the Dempster-Shafer masses as they are. The
  unknown mass is what the sensor has not settled (never seen, occluded, or decayed since); it
  is kept as its own state, as the paper's input ``O_unk`` needs, instead of being shared out
  pignistically between free and occupied.
- The occupied mass ``m_O`` is split into ``dyn`` and ``stat`` by asking whether the thing the
  cell belongs to moves. Cell by cell the particles cannot always tell: along a wall, or the
  side of a car, any velocity *parallel* to the edge lands on occupied cells again (the
  aperture problem), so the particles there drift to an arbitrary common velocity with little
  spread, and a per-cell test (Nuss et al.'s ``mu^T Sigma^-1 mu``) reads a static wall as
  moving. So:

  1. each occupied cell's velocity estimate (mean ``mu``, covariance ``Sigma`` of its aged
     particles) is turned into an information matrix, from which the component along the local
     edge is projected out in proportion to how line-like the occupancy is there (structure
     tensor coherence): an edge only tells the motion across it. Short segments (under 1-2 m,
     a pedestrian) are exempt: their ends pin the motion along them;
  2. the information of every cell of one connected occupied segment (gaps up to ``BRIDGE_M``
     = 0.4 m bridged: a wall seen in dashes is one segment) is summed (a car's rear
     face pins the velocity along the car, its side the velocity across it), giving the
     segment's fused velocity ``v`` and its information per unit mass ``I``;
  3. the segment moves if ``v^T I v > dynamic_mahalanobis2`` and ``|v| > dynamic_min_speed_mps``,
     where directions holding under ``weak_information`` (a fifth) of the strongest one's
     information are left out (a wall's few corner cells, seen for a moment while turning, do
     not make it slide).
     In a moving segment a cell's dynamic mass is its persistent mass times the share of its
     particles that move (newborn mass has no velocity yet and stays static); in a still
     segment everything is static. A straight wall has no information along itself and
     zero velocity across it, so it stays static however its particles drift.

- ``free + stat + dyn + unk = 1`` by construction.

``V`` is the velocity of the cell's dynamic mass: the segment's fused velocity where the cell
holds dynamic mass, 0 elsewhere (a static cell reports no motion, however its particles drift), in
m/s in the ego frame; ``V_cov`` the cell's particle covariance ``(var_x, cov_xy, var_y)``.
"""

from __future__ import annotations

import cv2
import numba as nb
import numpy as np

from .config import DogmConfig

#: Structure-tensor window, cells (0.5 m at 0.1 m).
_TENSOR_WINDOW = 5
#: Segments bridge gaps up to this (m): a closing by floor(BRIDGE_M / resolution) + 1 cells, which
#: fills gaps of up to floor(BRIDGE_M / resolution) cells (5 x 5 at 0.1 m, none at 0.5 m). A low
#: wall or a hedge is seen in dashes whose ends slide with the sensor, and one by one each dash is
#: short and keeps that motion.
BRIDGE_M = 0.4


def _bridge_cells(resolution: float) -> int:
    """The widest gap (cells) that BRIDGE_M bridges at ``resolution``."""
    return int(np.floor(BRIDGE_M / resolution + 1e-9))


@nb.njit(parallel=True, cache=True)
def _structure_tensor(m_occ, rows, cols, half):  # pragma: no cover - compiled
    """Sobel-gradient structure tensor (J_rr, J_rc, J_cc) summed over a (2 half + 1)^2 window,
    at the given cells only (the occupied ones: a few percent of the grid)."""
    H, W = m_occ.shape
    n = rows.shape[0]
    jrr = np.zeros(n)
    jrc = np.zeros(n)
    jcc = np.zeros(n)
    for k in nb.prange(n):
        for i in range(max(rows[k] - half, 1), min(rows[k] + half + 1, H - 1)):
            for j in range(max(cols[k] - half, 1), min(cols[k] + half + 1, W - 1)):
                gr = (
                    m_occ[i + 1, j - 1]
                    + 2 * m_occ[i + 1, j]
                    + m_occ[i + 1, j + 1]
                    - m_occ[i - 1, j - 1]
                    - 2 * m_occ[i - 1, j]
                    - m_occ[i - 1, j + 1]
                )
                gc = (
                    m_occ[i - 1, j + 1]
                    + 2 * m_occ[i, j + 1]
                    + m_occ[i + 1, j + 1]
                    - m_occ[i - 1, j - 1]
                    - 2 * m_occ[i, j - 1]
                    - m_occ[i + 1, j - 1]
                )
                jrr[k] += gr * gr
                jrc[k] += gr * gc
                jcc[k] += gc * gc
    return jrr, jrc, jcc


def _edge_tangents(
    m_occ: np.ndarray, rows: np.ndarray, cols: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit edge tangent (tx, ty) in metric axes and coherence in [0, 1] at the given cells."""
    jxx, jxy, jyy = _structure_tensor(
        m_occ, rows, cols, _TENSOR_WINDOW // 2
    )  # rows ~ -x, cols ~ -y: signs cancel
    spread = np.sqrt((jxx - jyy) ** 2 + 4 * jxy**2)
    coherence = spread / np.maximum(jxx + jyy, 1e-12)
    normal_angle = 0.5 * np.arctan2(2 * jxy, jxx - jyy)  # gradient direction in metric x/y
    return -np.sin(normal_angle), np.cos(normal_angle), coherence


def _new_to_grid(grid, rows: np.ndarray, cols: np.ndarray, past_from_now: list[np.ndarray]) -> np.ndarray:
    """<np.bool_: n> cells whose centre lay outside the grid (``GridSpec.cell_index``'s rule) in
    any of the past ego frames (<np.float64: 3, 3> planar ``past_from_now``)."""
    xy = np.stack(grid.metres_from_cell(rows, cols))
    new = np.zeros(rows.shape[0], dtype=bool)
    for m in past_from_now:
        past = m[:2, :2] @ xy + m[:2, 2:3]
        new |= ~grid.cell_index(past[0], past[1])[2]
    return new


def _fused_segments(
    lab: np.ndarray,
    n_seg: int,
    info: tuple[np.ndarray, np.ndarray, np.ndarray],
    w: np.ndarray,
    ux: np.ndarray,
    uy: np.ndarray,
    cfg: DogmConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each segment's fused velocity and whether it moves (module doc, steps 2 and 3).

    :param lab: <np.uint16 or np.int32: k> the segment of each occupied cell, of ``n_seg`` (0:
        background).
    :param info: (i00, i01, i11) <np.float64: k> each cell's information matrix (mass-weighted).
    :param w: <np.float32: k> each cell's mass that carries a velocity estimate.
    :param ux, uy: <np.float32: k> each cell's own particle mean velocity (m/s).
    :return: (vx, vy <np.float64: n_seg> m/s, moving <np.bool_: n_seg>).
    """
    i00, i01, i11 = info
    sums = [
        np.bincount(lab, weights=x, minlength=n_seg)
        for x in (i00, i01, i11, i00 * ux + i01 * uy, i01 * ux + i11 * uy, w)
    ]
    s00, s01, s11, bx, by, sw = sums
    det_s = s00 * s11 - s01 * s01
    ok = det_s > 1e-12
    vx_f = np.where(ok, (s11 * bx - s01 * by) / np.where(ok, det_s, 1.0), 0.0)
    vy_f = np.where(ok, (s00 * by - s01 * bx) / np.where(ok, det_s, 1.0), 0.0)
    # v^T I v per unit mass, counting only directions with at least weak_information of the
    # strongest one: a wall's few corner cells must not decide its motion along itself.
    per_mass = np.maximum(sw, 1e-12)
    half_trace, half_gap = (s00 + s11) / 2, np.sqrt(((s00 - s11) / 2) ** 2 + s01**2)
    lam_hi, lam_lo = half_trace + half_gap, half_trace - half_gap
    angle = 0.5 * np.arctan2(2 * s01, s00 - s11)  # eigenvector of lam_hi
    v_hi = vx_f * np.cos(angle) + vy_f * np.sin(angle)
    v_lo = -vx_f * np.sin(angle) + vy_f * np.cos(angle)
    floor = cfg.weak_information * lam_hi
    d2 = (np.maximum(lam_hi - floor, 0) * v_hi**2 + np.maximum(lam_lo - floor, 0) * v_lo**2) / per_mass
    moving = ok & (d2 > cfg.dynamic_mahalanobis2) & (vx_f**2 + vy_f**2 > cfg.dynamic_min_speed_mps**2)
    moving[0] = False  # label 0 is the background
    return vx_f, vy_f, moving


def four_states(
    P: np.ndarray,
    V: np.ndarray,
    cov: np.ndarray,
    rho_p: np.ndarray,
    fast: np.ndarray,
    aged: np.ndarray,
    cfg: DogmConfig,
    past_from_now: list[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The four states from the filter's per-cell outputs (:func:`dogm_filter.particles.update_cells`).

    :param P: <np.float32: 4, C> [free, occupied, 0, unknown]: every occupied cell static. The
        moving segments' dynamic mass is moved from its second row to its third, in place.
    :param V: <np.float32: 2, C> the cells' own particle mean velocity (m/s, ego frame), 0
        without persistent mass; replaced in place by the dynamic mass's velocity (the segment's
        fused velocity where a cell holds dynamic mass, else 0).
    :param cov: <np.float32: 3, C> (var_x, cov_xy, var_y) of the cells' particle velocities.
    :param rho_p: <np.float32: C> persistent occupied mass; ``fast`` and ``aged`` <np.float32: C>
        the share of it that is aged and faster than ``dynamic_min_speed_mps``, and aged at all.
    :param past_from_now: <np.float64: 3, 3> planar transforms from this sweep's ego frame to
        those of the last few sweeps. A cell whose centre lay outside the grid in any of them has
        only just come in at the grid's edge: no particle can have reached it from inside, except
        one that moves with the ego, and those find the static world flowing in there sweep after
        sweep. So its particles' velocity carries no information (a parked car entering the grid
        ahead read as moving at the ego's speed).
    :return: (P <np.float32: 4, H, W> [free, stat, dyn, unk], V <np.float32: 2, H, W>,
        V_cov <np.float32: 3, H, W>): views of the arrays given.
    """
    grid, var_floor = cfg.grid, cfg.velocity_var_floor
    H, W = grid.shape
    m_occ = P[1]
    m_occ2 = m_occ.reshape(H, W)
    occupied = m_occ2 > cfg.segment_occupancy
    side = _bridge_cells(grid.resolution) + 1
    bridged = cv2.morphologyEx(occupied.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((side, side), np.uint8))
    # 16-bit labels halve the label image the labelling writes; its provisional labels never
    # outnumber the foreground pixels, so below 2^16 of those they cannot overflow.
    ltype = cv2.CV_16U if np.count_nonzero(bridged) < np.iinfo(np.uint16).max else cv2.CV_32S
    n_seg, labels, stats, _ = cv2.connectedComponentsWithStats(bridged, connectivity=8, ltype=ltype)
    idx = np.flatnonzero(occupied.reshape(-1))
    lab = labels.reshape(-1)[idx]
    # A short segment (a pedestrian's face) has ends that pin its motion along it: project the
    # tangent out only for segments longer than short_segment_m, fully from twice that.
    extent_m = np.maximum(stats[:, cv2.CC_STAT_WIDTH], stats[:, cv2.CC_STAT_HEIGHT]) * grid.resolution
    line_weight = np.clip(extent_m / cfg.short_segment_m - 1.0, 0.0, 1.0)

    # Per-cell information, the edge's tangent projected out by coherence.
    tx, ty, coherence = _edge_tangents(m_occ2, idx // W, idx % W)
    a, b, d = cov[0, idx] + var_floor, cov[1, idx], cov[2, idx] + var_floor
    det = a * d - b * b
    ia, ib, id_ = d / det, -b / det, a / det  # Sigma^-1
    q = coherence * line_weight[lab]  # Q = I - q t t^T
    qxx, qxy, qyy = 1 - q * tx * tx, -q * tx * ty, 1 - q * ty * ty
    # I_c = rho_p * Q A Q (all symmetric 2x2)
    m00, m01 = qxx * ia + qxy * ib, qxx * ib + qxy * id_
    m10, m11 = qxy * ia + qyy * ib, qxy * ib + qyy * id_
    w = rho_p[idx] * aged[idx]  # only mass that carries a velocity estimate has information
    if past_from_now:
        w = np.where(_new_to_grid(grid, idx // W, idx % W, past_from_now), 0.0, w)
    i00 = w * (m00 * qxx + m01 * qxy)
    i01 = w * (m00 * qxy + m01 * qyy)
    i11 = w * (m10 * qxy + m11 * qyy)
    vx_f, vy_f, moving = _fused_segments(lab, n_seg, (i00, i01, i11), w, V[0, idx], V[1, idx], cfg)

    seg_moving = moving[lab]
    dyn_idx = idx[seg_moving]
    dyn = np.minimum(rho_p[dyn_idx] * fast[dyn_idx], m_occ[dyn_idx])
    P[1, dyn_idx] -= dyn
    P[2, dyn_idx] = dyn
    # V is the velocity of the cell's dynamic mass: a static cell's particles drift (the aperture
    # problem, newborn spread), and a reader that moves cells by V (constant velocity, the network)
    # must not see that drift as motion.
    V[:] = 0.0
    has_dyn = dyn > 0
    V[0, dyn_idx[has_dyn]] = vx_f[lab[seg_moving]][has_dyn]
    V[1, dyn_idx[has_dyn]] = vy_f[lab[seg_moving]][has_dyn]
    return P.reshape(4, H, W), V.reshape(2, H, W), cov.reshape(3, H, W)


def add_untracked_mass(
    P: np.ndarray, V: np.ndarray, cells: np.ndarray, mass: np.ndarray, cfg: DogmConfig
) -> np.ndarray:
    """Raise the occupied mass of ``cells`` to ``mass`` where it is lower, out of the unknown mass
    (never out of the free mass): evidence of something there that the filter does not track,
    and so carries no motion of its own. It takes the split of what the filter holds in the cell
    (a pedestrian's head seen by one ring over a car, while the filter tracks the pedestrian);
    where the cell is in no segment (its mass is static by default, not by evidence), the mass
    is dynamic if a moving cell lies within BRIDGE_M (what the closing would have joined to a
    moving segment), with the velocity of the most dynamic one, else static (a roof stripe on a
    parked car).

    :param P: <np.float32: 4, C> [free, stat, dyn, unk], changed in place (it still sums to 1).
    :param V: <np.float32: 2, C> the DOGM's velocity, set in place where mass turns dynamic in a
        cell of no segment.
    :param cells: <np.int64: k> flat cells; ``mass`` <np.float32: k> their occupied mass.
    :return: <np.float32: k> the occupied mass added to each.
    """
    H, W = cfg.grid.shape
    held = P[1, cells] + P[2, cells]
    add = np.clip(mass - held, 0.0, P[3, cells]).astype(np.float32)
    moving = P[2, cells] / np.maximum(held, 1e-6)
    alone = held <= cfg.segment_occupancy  # in no segment: static by default, not by evidence
    if alone.any():  # the motion of the most dynamic moving cell within BRIDGE_M, if any
        reach = _bridge_cells(cfg.resolution)
        d = np.arange(-reach, reach + 1)
        r = np.clip(cells[alone, None, None] // W + d[None, :, None], 0, H - 1)
        c = np.clip(cells[alone, None, None] % W + d[None, None, :], 0, W - 1)
        around = (r * W + c).reshape(r.shape[0], -1)  # <k_alone, (2 reach + 1)^2> flat cells
        stat, dyn = P[1, around], P[2, around]
        lead = np.where((dyn > stat) & (stat + dyn > cfg.segment_occupancy), dyn, 0.0)
        source = around[np.arange(len(around)), lead.argmax(axis=1)]
        near = lead.max(axis=1) > 0  # a moving cell has dyn > stat >= 0
        moving[alone] = near
        joined = near & (add[alone] > 0)
        V[:, cells[alone][joined]] = V[:, source[joined]]
    moving = moving.astype(np.float32)
    P[1, cells] += add * (1 - moving)
    P[2, cells] += add * moving
    P[3, cells] -= add
    return add

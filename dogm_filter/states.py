"""The four DOGM states per cell, from the masses and the particles' velocity statistics.

How, and why that way:

- ``free = m_F`` and ``unk = m_U = 1 - m_O - m_F``: the Dempster-Shafer masses as they are. The
  unknown mass is what the sensor has not settled (never seen, occluded, or decayed since); it
  is kept as its own state, as the paper's input ``O_unk`` needs, instead of being shared out
  pignistically between free and occupied.
- The occupied mass ``m_O`` is split into ``dyn`` and ``stat``. Only the *persistent* part
  ``rho_p`` has a velocity estimate: newborn mass (first seen this sweep) has none yet, so it
  counts as static until particles show it moving. Of ``rho_p``, the dynamic share is the share
  of the cell's particle mass moving faster than ``dynamic_min_speed_mps`` (a soft, per-cell
  probability, smooth in time), and it counts only if the mean velocity is significant against
  the particles' own spread: ``mu^T Sigma^-1 mu > dynamic_mahalanobis2`` (Nuss et al.'s test),
  and ``|mu| > dynamic_min_speed_mps``. So a wall, whose particles spread around zero velocity,
  stays static, and a car whose particles agree on 8 m/s becomes dynamic.
- ``free + stat + dyn + unk = 1`` by construction.

``V`` is the cell's mean particle velocity (m/s, ego frame) where it has persistent mass, else 0;
the covariance (``var_x, cov_xy, var_y``) comes with it.
"""
from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(parallel=True, cache=True)
def four_states(m_occ, m_free, rho_p, mvx, mvy, cxx, cxy, cyy, fast, maha2, min_speed, var_floor):  # pragma: no cover
    """:return: (P <np.float32: 4, C> [free, stat, dyn, unk], V <np.float32: 2, C>, cov <np.float32: 3, C>)."""
    n = m_occ.shape[0]
    P = np.empty((4, n), dtype=np.float32)
    V = np.zeros((2, n), dtype=np.float32)
    cov = np.zeros((3, n), dtype=np.float32)
    for c in nb.prange(n):
        mo, mf = m_occ[c], m_free[c]
        dyn = 0.0
        if rho_p[c] > 1e-6:
            mx, my = mvx[c], mvy[c]
            a, b, d = cxx[c] + var_floor, cxy[c], cyy[c] + var_floor
            det = a * d - b * b
            d2 = (d * mx * mx - 2.0 * b * mx * my + a * my * my) / det
            if d2 > maha2 and mx * mx + my * my > min_speed * min_speed:
                dyn = min(rho_p[c] * fast[c], mo)
            V[0, c], V[1, c] = mx, my
            cov[0, c], cov[1, c], cov[2, c] = cxx[c], cxy[c], cyy[c]
        P[0, c] = mf
        P[1, c] = mo - dyn
        P[2, c] = dyn
        P[3, c] = max(1.0 - mo - mf, 0.0)
    return P, V, cov


def four_states_np(m_occ, m_free, rho_p, mvx, mvy, cxx, cxy, cyy, fast, maha2, min_speed, var_floor):
    """The same in plain NumPy (the reference backend)."""
    a, b, d = cxx + var_floor, cxy, cyy + var_floor
    d2 = (d * mvx**2 - 2.0 * b * mvx * mvy + a * mvy**2) / (a * d - b * b)
    has = rho_p > 1e-6
    moving = has & (d2 > maha2) & (mvx**2 + mvy**2 > min_speed**2)
    dyn = np.where(moving, np.minimum(rho_p * fast, m_occ), 0.0)
    P = np.stack([m_free, m_occ - dyn, dyn, np.maximum(1.0 - m_occ - m_free, 0.0)]).astype(np.float32)
    V = np.where(has, np.stack([mvx, mvy]), 0.0).astype(np.float32)
    cov = np.where(has, np.stack([cxx, cxy, cyy]), 0.0).astype(np.float32)
    return P, V, cov

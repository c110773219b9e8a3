"""The 6-channel allo-centric input of one past frame, computed as the shards stage computes it.

:func:`past_frame_into` is the body of :func:`pipeline.sequences.build_scene_samples` for a past
slot whose frame is a keyframe (the online loop keeps keyframes, so no interpolation): the same
calls of :mod:`pipeline.allocentric` with the same arguments, in the same order, so that the
online input equals the stored sample's float32 input bit for bit (``tests/test_online.py``).
"""

from __future__ import annotations

import numpy as np

from dogmflow.datasets.grid import GridSpec

from ..allocentric import resample_probabilities, resample_vectors
from ..sequences import UNKNOWN_FILL


def past_frame_into(
    out: np.ndarray,
    P: np.ndarray,
    V: np.ndarray,
    S: np.ndarray,
    t_from_k: np.ndarray,
    dogm_grid: GridSpec,
    s_grid: GridSpec,
    grid: GridSpec,
) -> None:
    """Write X = [O_unk, O_stat, O_dyn, vx, vy, S] of keyframe k, in ego(t)'s crop, into ``out``.

    :param out: <np.float32: 6, H, W> on ``grid`` (the sample grid), written in place.
    :param P: <np.float32: 4, h, w> [free, stat, dyn, unk] on ``dogm_grid``, ego(k) frame.
    :param V: <np.float32: 2, h, w> velocity of the dynamic mass (m/s), ego(k) frame.
    :param S: <np.float32: h', w'> LSS vehicle probability on ``s_grid``, ego(k) frame.
    :param t_from_k: <np.float64: 4, 4> ego(t)_from_ego(k).
    """
    # as build_scene_samples: P of one keyframe is sum([(1.0, p)]); V weighted by the dynamic mass
    P_t = sum([1.0 * resample_probabilities(P, t_from_k, dogm_grid, grid, fill=UNKNOWN_FILL)])
    V_t = resample_vectors(V, t_from_k, dogm_grid, grid, mass=P[2])
    S_t = sum([1.0 * resample_probabilities(S[None], t_from_k, s_grid, grid, fill=(0.0,))[0]])
    out[0], out[1], out[2] = P_t[3], P_t[1], P_t[2]
    out[3], out[4] = V_t[0], V_t[1]
    out[5] = S_t

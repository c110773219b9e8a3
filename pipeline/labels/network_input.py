"""The network input of one past frame: the one function that offline shards and online mode call.

A past frame is one keyframe, or two keyframes around an offset with interpolation weights (5 Hz
logs): its :class:`KeyframePart` list. :func:`frame_input` brings each part's DOGM P, velocity V
and LSS S from its own ego frame into ego(t)'s crop (:mod:`pipeline.labels.allocentric`), mixes the parts
(P and S linearly, V weighted by the dynamic mass it is the velocity of) and stacks
``X = [O_unk, O_stat, O_dyn, vx, vy, S]`` (:data:`datasets.shards.INPUT_CHANNELS`). Since the
shards stage (:func:`pipeline.labels.windows.build_scene_samples`) and the online loop
(:mod:`pipeline.online.forecaster`) both build X here, an online input equals the stored sample's
float32 input bit for bit by construction (``tests/pipeline/test_online.py`` checks it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.shards import INPUT_CHANNELS

from .allocentric import resample_probabilities, resample_vectors

#: [free, stat, dyn, unk] outside the DOGM grid: unknown.
UNKNOWN_FILL = (0.0, 0.0, 0.0, 1.0)
#: Rows of P ([free, stat, dyn, unk]) that make the O channels of X.
_O_ROWS = {"O_unk": 3, "O_stat": 1, "O_dyn": 2}


@dataclass(frozen=True)
class KeyframePart:
    """One keyframe's share of a past frame, in that keyframe's own ego frame.

    :param weight: its interpolation weight (1.0 for a frame that is a keyframe).
    :param P: <np.float32: 4, h, w> DOGM [free, stat, dyn, unk] on the DOGM grid.
    :param V: <np.float32: 2, h, w> velocity of the dynamic mass (m/s) on the DOGM grid.
    :param t_from_k: <np.float64: 4, 4> ego(t)_from_ego(k).
    :param S: <np.float32: h', w'> LSS vehicle probability on the LSS grid; None: S comes from
        elsewhere (the ground-truth raster, :func:`frame_input`'s ``S``).
    """

    weight: float
    P: np.ndarray
    V: np.ndarray
    t_from_k: np.ndarray
    S: np.ndarray | None = None


def crop_probabilities(
    parts: Sequence[KeyframePart], dogm_grid: GridSpec, grid: GridSpec
) -> list[np.ndarray]:
    """<np.float32: 4, H, W> each part's P in ego(t)'s crop on ``grid`` (unknown outside the DOGM)."""
    return [resample_probabilities(p.P, p.t_from_k, dogm_grid, grid, fill=UNKNOWN_FILL) for p in parts]


def mix(parts: Sequence[KeyframePart], grids: Sequence[np.ndarray]) -> np.ndarray:
    """The parts' weighted sum of ``grids`` (one per part)."""
    return sum(p.weight * g for p, g in zip(parts, grids))


def crop_velocity(
    parts: Sequence[KeyframePart], cropped_P: Sequence[np.ndarray], dogm_grid: GridSpec, grid: GridSpec
) -> np.ndarray:
    """<np.float32: 2, H, W> V in ego(t)'s crop, weighted by the dynamic mass within each keyframe
    (:func:`resample_vectors`) and across the parts; 0 where no part has dynamic mass.

    :param cropped_P: each part's P from :func:`crop_probabilities`.
    """
    Vs = [
        resample_vectors(p.V, p.t_from_k, dogm_grid, grid, mass=p.P[2], target_mass=c[2])
        for p, c in zip(parts, cropped_P)
    ]
    if len(Vs) == 1:
        return Vs[0]
    masses = [p.weight * c[2] for p, c in zip(parts, cropped_P)]
    total = sum(masses)
    V = sum(m * v for m, v in zip(masses, Vs)) / np.maximum(total, 1e-6)
    return np.where(total > 1e-6, V, 0.0)


def frame_input(
    parts: Sequence[KeyframePart],
    dogm_grid: GridSpec,
    s_grid: GridSpec | None,
    grid: GridSpec,
    S: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """X of one past frame in ego(t)'s crop, and the mixed P it was made from.

    :param s_grid: the LSS grid of the parts' S; None with ``S`` given.
    :param S: <np.float32: H, W> the S channel already on ``grid`` (the ground-truth raster);
        None: the parts' LSS S, resampled and mixed.
    :return: (<np.float32: 6, H, W> X in INPUT_CHANNELS' order, <np.float32: 4, H, W> mixed P).
    """
    if not parts:
        raise ValueError("a past frame needs at least one keyframe part")
    cropped = crop_probabilities(parts, dogm_grid, grid)
    P = mix(parts, cropped)
    V = crop_velocity(parts, cropped, dogm_grid, grid)
    if S is None:
        if s_grid is None or any(p.S is None for p in parts):
            raise ValueError("no S given and a keyframe part without its LSS S (or no LSS grid)")
        cropped_S = [resample_probabilities(p.S[None], p.t_from_k, s_grid, grid, fill=(0.0,)) for p in parts]
        S = mix(parts, cropped_S)[0]
    channels = {**{c: P[row] for c, row in _O_ROWS.items()}, "vx": V[0], "vy": V[1], "S": S}
    return np.stack([channels[c] for c in INPUT_CHANNELS]), P

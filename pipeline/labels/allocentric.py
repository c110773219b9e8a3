"""Into ego(t)'s frame: the exact SE(2) resampling of a frame's grids onto the 60 m sample crop.

Every grid of a training sample is drawn in ego(t)'s frame (allo-centric: the static scene stays
put, the ego moves) on :data:`~datasets.grid.SAMPLE_GRID` (240 x 240 at 0.25 m). A grid made in
ego(tau)'s frame at 0.1 m is brought over by one affine map of pixel coordinates, built from the
two :class:`~datasets.grid.GridSpec` s and ``target_from_source`` (= ego_t_from_ego_tau):

- probabilities: area-averaged (a 0.25 m cell is the mean of the 0.1 m cells it covers), then
  moved by the SE(2) map; outside the source grid they take ``fill`` (the DOGM's unknown:
  [0, 0, 0, 1]);
- labels: nearest source cell of each target cell centre, 0 outside;
- vectors (velocities, flows): resampled like probabilities, weighted by the occupied mass when
  it is given (a coarse cell's velocity is sum(m * v) / sum(m) over the fine cells it covers: the
  DOGM's V is 0 where there is no occupied mass, and an area mean would slow objects at their
  edges), then rotated into the target frame.
"""

from __future__ import annotations

import cv2
import numpy as np

from dogmflow.datasets import geometry
from dogmflow.datasets.grid import GridSpec


def _pixel_affine(target_from_source: np.ndarray, source: GridSpec, target: GridSpec) -> np.ndarray:
    """<np.float64: 2, 3> map of source pixels (u, v) to target pixels, for ``cv2.warpAffine``."""
    m = (
        target.pixel_from_ego()
        @ geometry.se2_from_transform(target_from_source)
        @ np.linalg.inv(source.pixel_from_ego())
    )
    return m[:2]


def resample_probabilities(
    grids: np.ndarray,
    target_from_source: np.ndarray,
    source: GridSpec,
    target: GridSpec,
    fill: tuple[float, ...] | None = None,
) -> np.ndarray:
    """Area-averaged resampling of <np.float32: C, H, W> probability grids.

    When the target cells are coarser and the source grid divides into them (0.1 m -> 0.25 m:
    1000 -> 400 cells), the source is first area-averaged to the target resolution in its own
    frame (OpenCV's exact INTER_AREA), then moved by the SE(2) map with bilinear sampling: 20x
    cheaper than warping at the fine resolution, and exact for the unrotated case. Otherwise the
    warp runs on a fine grid that tiles both cell sizes, then averages.

    :param target_from_source: <np.float64: 4, 4> between the two ego frames (its planar part is used).
    :param fill: per-channel value outside the source grid (default 0).
    :return: <np.float32: C, H', W'> on ``target``.
    """
    fill = fill if fill is not None else (0.0,) * grids.shape[0]
    scale = source.resolution / target.resolution
    coarse_rows, coarse_cols = source.rows * scale, source.cols * scale
    out = np.empty((grids.shape[0],) + target.shape, np.float32)
    if (
        scale < 1
        and abs(coarse_rows - round(coarse_rows)) < 1e-6
        and abs(coarse_cols - round(coarse_cols)) < 1e-6
    ):
        coarse = GridSpec(int(round(coarse_rows)), int(round(coarse_cols)), target.resolution)
        m = _pixel_affine(target_from_source, coarse, target)
        for i, channel in enumerate(grids):
            small = cv2.resize(
                np.ascontiguousarray(channel, np.float32),
                (coarse.cols, coarse.rows),
                interpolation=cv2.INTER_AREA,
            )
            out[i] = cv2.warpAffine(
                small,
                m,
                (target.cols, target.rows),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=float(fill[i]),
            )
        return out
    factor = _fine_factor(source.resolution, target.resolution)
    fine = GridSpec(target.rows * factor, target.cols * factor, target.resolution / factor)
    m = _pixel_affine(target_from_source, source, fine)
    for i, channel in enumerate(grids):
        warped = cv2.warpAffine(
            np.ascontiguousarray(channel, np.float32),
            m,
            (fine.cols, fine.rows),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=float(fill[i]),
        )
        out[i] = warped.reshape(target.rows, factor, target.cols, factor).mean(axis=(1, 3))
    return out


def _fine_factor(source_res: float, target_res: float) -> int:
    """Target cells per fine cell: the smallest split of the source cell that divides the target cell."""
    for k in range(1, 11):
        factor = target_res / (source_res / k)
        if abs(factor - round(factor)) < 1e-6 and round(factor) >= 1:
            return int(round(factor))
    return max(1, int(np.ceil(target_res / source_res)))


def resample_labels(
    labels: np.ndarray, target_from_source: np.ndarray, source: GridSpec, target: GridSpec
) -> np.ndarray:
    """Nearest-cell resampling of integer label grids <C, H, W> or <H, W> (0 outside the source)."""
    m = _pixel_affine(target_from_source, source, target)
    single = labels.ndim == 2
    stack = labels[None] if single else labels
    out = np.stack(
        [
            cv2.warpAffine(
                np.ascontiguousarray(ch),
                m,
                (target.cols, target.rows),
                flags=cv2.INTER_NEAREST,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
            for ch in stack
        ]
    )
    return out[0] if single else out


def resample_vectors(
    vectors: np.ndarray,
    target_from_source: np.ndarray,
    source: GridSpec,
    target: GridSpec,
    mass: np.ndarray | None = None,
    min_mass: float = 1e-6,
    target_mass: np.ndarray | None = None,
) -> np.ndarray:
    """<np.float32: 2, H, W> (x, y) vector field (m/s or m): resampled, then rotated into the target frame.

    :param mass: <np.float32: H, W> weight of each source cell (the DOGM's occupied mass
        O_stat + O_dyn): each target cell gets sum(m * v) / sum(m) over the source it covers, and
        0 where that mass is below ``min_mass``. Without it, the plain area mean.
    :param target_mass: <np.float32: H', W'> ``mass`` already resampled onto ``target`` the same way
        (e.g. O_stat + O_dyn of the resampled probabilities): saves resampling it again.
    """
    if mass is None:
        moved = resample_probabilities(vectors, target_from_source, source, target)
    else:
        mass = np.asarray(mass, np.float32)
        if mass.shape != vectors.shape[1:]:
            raise ValueError(f"mass must be {vectors.shape[1:]} like the vectors, got {mass.shape}")
        if target_mass is None:
            weighted = np.concatenate([vectors * mass, mass[None]]).astype(np.float32)
            sums = resample_probabilities(weighted, target_from_source, source, target)
            sums, m = sums[:2], sums[2]
        else:
            sums = resample_probabilities(vectors * mass, target_from_source, source, target)
            m = target_mass
        ok = m > min_mass
        moved = np.where(ok, sums / np.where(ok, m, 1.0), 0.0).astype(np.float32)
    rotated = geometry.rotate_vectors(target_from_source, moved.reshape(2, -1))
    return rotated.reshape(moved.shape).astype(np.float32)

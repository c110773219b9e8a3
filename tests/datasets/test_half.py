"""datasets/half.py: the fast float16 casts give NumPy's bits exactly."""

from __future__ import annotations

import numpy as np

from dogmflow.datasets.half import to_float16, to_float32


def _bits16(a: np.ndarray) -> np.ndarray:
    return a.view(np.uint16)


def test_every_float16_value_widens_to_numpys_float32():
    every = np.arange(2**16, dtype=np.uint32).astype(np.uint16).view(np.float16)
    ours, numpys = to_float32(every), every.astype(np.float32)
    assert ours.dtype == np.float32 and ours.shape == every.shape
    same = (ours.view(np.uint32) == numpys.view(np.uint32)) | (np.isnan(ours) & np.isnan(numpys))
    assert same.all()


def test_narrowing_matches_numpy_at_every_rounding_boundary_and_at_random():
    finite = np.arange(2**16, dtype=np.uint32).astype(np.uint16).view(np.float16)
    finite = finite[np.isfinite(finite)].astype(np.float32)
    finite = np.sort(finite[finite >= 0])
    mid = (finite[:-1].astype(np.float64) + finite[1:]) / 2  # the ties, exact in float32
    ties = mid.astype(np.float32)
    nudged = [np.nextafter(ties, np.float32(np.inf)), np.nextafter(ties, np.float32(-np.inf))]
    rng = np.random.default_rng(0)
    wide = rng.integers(0, 2**32, 200_000, dtype=np.uint64).astype(np.uint32).view(np.float32)
    special = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 65504, 65520, 65519.996, 1e-8, 3e38], np.float32)
    values = np.concatenate([finite, -finite, ties, -ties, *nudged, wide, special]).astype(np.float32)
    with np.errstate(over="ignore"):
        numpys = values.astype(np.float16)
    ours = to_float16(values)
    assert ours.dtype == np.float16 and ours.shape == values.shape
    nan = np.isnan(numpys)
    assert (np.isnan(ours) == nan).all()
    assert (_bits16(ours)[~nan] == _bits16(numpys)[~nan]).all()


def test_a_dogm_shaped_grid_keeps_its_shape_and_bits():
    rng = np.random.default_rng(1)
    P = (rng.random((4, 64, 48)) * 1e-5).astype(np.float32)[:, :, ::2]  # strided, subnormal in half
    assert _bits16(to_float16(P)).tolist() == _bits16(P.astype(np.float16)).tolist()
    assert to_float32(to_float16(P)).shape == P.shape


def test_widening_leaves_a_float32_or_float64_grid_unrounded():
    """A keyframe file may hold float32 grids (the online test's frames): read as they are."""
    P = np.array([[1 / 3, 1e-7]], np.float32)
    assert to_float32(P).tolist() == P.tolist() and to_float32(P.astype(np.float64)).dtype == np.float32

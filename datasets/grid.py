"""The BEV grid spec: the one place that fixes the axis convention (docs/design.md).

Ego-centric grid, ego at the centre, x forward pointing UP the image. Arrays are ``[..., C, H, W]``;
row 0 is the farthest ahead, column 0 the farthest left. The centre of cell (r, c) is

    x = (H/2 - r - 0.5) * res,   y = (W/2 - c - 0.5) * res.

So +x runs toward row 0 and +y toward column 0. Image pixel coordinates (u = column, v = row),
as OpenCV draws them, follow from the same two lines. Nothing else in dogmflow converts between
metres and cells by hand: call these methods.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class GridSpec:
    """A square-celled ego-centric BEV grid.

    :param rows: H, cells along x (forward is row 0).
    :param cols: W, cells along y (left is column 0).
    :param resolution: cell edge, metres.
    """

    rows: int
    cols: int
    resolution: float

    def __post_init__(self) -> None:
        if int(self.rows) <= 0 or int(self.cols) <= 0 or not self.resolution > 0:
            raise ValueError(f"grid needs rows, cols > 0 and resolution > 0 m, got {self}")

    # -- size ---------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return (int(self.rows), int(self.cols))

    @property
    def extent_m(self) -> tuple[float, float]:
        """Side lengths (along x, along y), metres."""
        return (self.rows * self.resolution, self.cols * self.resolution)

    @property
    def x_range(self) -> tuple[float, float]:
        """(min, max) x covered by the grid, metres."""
        return (-self.rows / 2 * self.resolution, self.rows / 2 * self.resolution)

    @property
    def y_range(self) -> tuple[float, float]:
        """(min, max) y covered by the grid, metres."""
        return (-self.cols / 2 * self.resolution, self.cols / 2 * self.resolution)

    # -- cell <-> metres ----------------------------------------------------------------------
    def metres_from_cell(self, r: np.ndarray | float, c: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Ego-frame (x, y) in metres of (fractional) cell indices; integer indices give centres."""
        r = np.asarray(r, dtype=np.float64)
        c = np.asarray(c, dtype=np.float64)
        x = (self.rows / 2.0 - r - 0.5) * self.resolution
        y = (self.cols / 2.0 - c - 0.5) * self.resolution
        return x, y

    def cell_from_metres(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (r, c) of metric (x, y); the exact inverse of :meth:`metres_from_cell`."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        r = self.rows / 2.0 - 0.5 - x / self.resolution
        c = self.cols / 2.0 - 0.5 - y / self.resolution
        return r, c

    def cell_index(
        self, x: np.ndarray | float, y: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Integer (r, c) of the cell containing (x, y), and a mask of points inside the grid.

        :return: (r <np.int64: n>, c <np.int64: n>, inside <np.bool_: n>); r, c are only valid
            where ``inside``.
        """
        r, c = self.cell_from_metres(x, y)
        ri = np.floor(r + 0.5).astype(np.int64)
        ci = np.floor(c + 0.5).astype(np.int64)
        inside = (ri >= 0) & (ri < self.rows) & (ci >= 0) & (ci < self.cols)
        return ri, ci, inside

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Metric centres of every cell: (x <np.float64: H, W>, y <np.float64: H, W>)."""
        r, c = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        return self.metres_from_cell(r, c)

    def pixel_from_metres(self, xy: np.ndarray) -> np.ndarray:
        """OpenCV pixel coordinates (u = column, v = row) of metric points.

        Pixel (u, v) is the *centre* of cell (r=v, c=u), as OpenCV's drawing functions assume.

        :param xy: <np.float: 2, n> metric (x, y).
        :return: <np.float64: n, 2> (u, v), the layout ``cv2.fillPoly`` wants.
        """
        xy = np.asarray(xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[0] != 2:
            raise ValueError(f"xy must be <2, n>, got shape {xy.shape}")
        r, c = self.cell_from_metres(xy[0], xy[1])
        return np.stack([c, r], axis=1)

    def pixel_from_ego(self) -> np.ndarray:
        """<np.float64: 3, 3> affine map from ego (x, y, 1) to pixel (u, v, 1); for warps."""
        res = self.resolution
        return np.array(
            [
                [0.0, -1.0 / res, self.cols / 2.0 - 0.5],
                [-1.0 / res, 0.0, self.rows / 2.0 - 0.5],
                [0.0, 0.0, 1.0],
            ]
        )

    # -- (de)serialisation, for attributes and saved configs -----------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["axes"] = "row 0 = +x (ahead), col 0 = +y (left); cell centre x=(H/2-r-0.5)*res, y=(W/2-c-0.5)*res"
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GridSpec:
        return cls(rows=int(d["rows"]), cols=int(d["cols"]), resolution=float(d["resolution"]))


#: The DOGM filter's default grid: 100 x 100 m at 0.1 m (paper, §V-A).
DOGM_GRID = GridSpec(rows=1000, cols=1000, resolution=0.1)
#: One training sample's grid: 60 x 60 m around ego(t) at 0.25 m.
SAMPLE_GRID = GridSpec(rows=240, cols=240, resolution=0.25)
#: The CPU preset (``configs/learning.json``): the same 60 m at 0.5 m, a quarter of the cells.
COARSE_SAMPLE_GRID = GridSpec(rows=120, cols=120, resolution=0.5)


#: The largest side of a recorded sample grid, cells: a store's attribute claiming more (200 000
#: cells: a 160 GB batch) is corrupt, and refused before anything is allocated for it.
MAX_SAMPLE_CELLS = 4096


def sample_grid_from(d: dict[str, Any] | None) -> GridSpec:
    """A recorded sample grid (a store's ``grid`` attribute, a config's ``grid``); None or empty:
    :data:`SAMPLE_GRID`, which is what everything recorded before grids were recorded used.

    :raises ValueError: a grid that is not ``{rows, cols, resolution}`` of numbers, or is larger
        than ``MAX_SAMPLE_CELLS`` a side.
    """
    if not d:
        return SAMPLE_GRID
    try:
        grid = GridSpec.from_dict(d)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"a sample grid must be {{rows, cols, resolution}} of numbers, got {d!r}") from exc
    if max(grid.shape) > MAX_SAMPLE_CELLS:
        raise ValueError(
            f"a sample grid of {grid.rows} x {grid.cols} cells is past {MAX_SAMPLE_CELLS} a side"
        )
    return grid

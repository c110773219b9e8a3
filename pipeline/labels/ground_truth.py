"""Ground truth from 3-D boxes (paper §V-A): agent rasters, backward flow, the future-DOGM correction.

Everything is rasterised directly in a *target* frame (``target_from_global``, e.g. ego(t) for
all 8 frames of a sample): box polygons are transformed, then filled, never a raster warped.
Cells follow :class:`~datasets.grid.GridSpec`; flow is in metres, docs/design.md's backward flow:
``flow(p) = (where the occupancy at p was at tau - 1) - p``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dogmflow.datasets import geometry
from dogmflow.datasets.categories import AgentClass
from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.records import Box
from dogmflow.dogm_filter.config import DogmConfig


@dataclass(frozen=True)
class AgentRasters:
    """<np.uint8: H, W> masks (1 = covered) and the instance raster of one frame in the target frame.

    :param instance: <np.int32: H, W> 0 = no agent, k = ``instance_tokens[k - 1]``.
    """

    vehicle: np.ndarray
    vehicle_dynamic: np.ndarray
    pedestrian: np.ndarray
    pedestrian_dynamic: np.ndarray
    cyclist: np.ndarray
    cyclist_dynamic: np.ndarray
    instance: np.ndarray
    instance_tokens: tuple[str, ...]


def ego_footprint(cfg: DogmConfig) -> np.ndarray:
    """<np.float64: 2, 4> the ego's body in its own frame, counter-clockwise (the same box the
    DOGM filter removes its own returns with), metres."""
    (x0, x1), (y0, y1) = cfg.ego_box_x, cfg.ego_box_y
    return np.array([[x1, x0, x0, x1], [y1, y1, y0, y0]], dtype=np.float64)


def target_from_box(box: Box, target_from_global: np.ndarray) -> np.ndarray:
    """<np.float64: 3, 3> planar pose of ``box`` in the target frame."""
    return geometry.se2_from_transform(target_from_global @ box.global_from_box())


def footprint_cells(
    target_from_box_se2: np.ndarray, size_wlh, grid: GridSpec
) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) <np.int64: k> of the cells whose centre lies inside a box footprint.

    Exact: half-plane tests of the cell centres of the footprint's bounding window against its
    four (counter-clockwise) edges. OpenCV's polygon fill also takes cells the edge only grazes.
    """
    yaw = float(np.arctan2(target_from_box_se2[1, 0], target_from_box_se2[0, 0]))
    corners = geometry.box_corners(target_from_box_se2[:2, 2], size_wlh, yaw)
    return polygon_cells(corners, grid)


def polygon_cells(corners: np.ndarray, grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """Cells whose centre is inside a convex counter-clockwise polygon <np.float64: 2, k> (metres)."""
    r, c = grid.cell_from_metres(corners[0], corners[1])
    r0, r1 = max(int(np.floor(r.min())), 0), min(int(np.ceil(r.max())), grid.rows - 1)
    c0, c1 = max(int(np.floor(c.min())), 0), min(int(np.ceil(c.max())), grid.cols - 1)
    if r0 > r1 or c0 > c1:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    rows, cols = np.meshgrid(np.arange(r0, r1 + 1), np.arange(c0, c1 + 1), indexing="ij")
    x, y = grid.metres_from_cell(rows, cols)
    inside = np.ones(rows.shape, bool)
    for i in range(corners.shape[1]):
        ax, ay = corners[:, i]
        bx, by = corners[:, (i + 1) % corners.shape[1]]
        inside &= (bx - ax) * (y - ay) - (by - ay) * (x - ax) >= 0  # left of (or on) every edge
    return rows[inside], cols[inside]


def rasterise_agents(
    boxes: list[Box] | tuple[Box, ...],
    target_from_global: np.ndarray,
    grid: GridSpec,
    dynamic_speed_mps: float = 0.5,
    ego_footprints: list[np.ndarray] = (),
) -> AgentRasters:
    """Fill every box footprint in the target frame.

    :param dynamic_speed_mps: an agent faster than this by its annotation is dynamic (docs/design.md).
    :param ego_footprints: convex counter-clockwise <np.float64: 2, k> polygons (target frame,
        metres) cleared from every mask: the ego is never an agent cell.
    """
    masks = {
        name: np.zeros(grid.shape, np.uint8)
        for name in (
            "vehicle",
            "vehicle_dynamic",
            "pedestrian",
            "pedestrian_dynamic",
            "cyclist",
            "cyclist_dynamic",
        )
    }
    instance = np.zeros(grid.shape, np.int32)
    tokens: list[str] = []
    kinds = {
        AgentClass.VEHICLE: "vehicle",
        AgentClass.PEDESTRIAN: "pedestrian",
        AgentClass.CYCLIST: "cyclist",
    }
    for box in boxes:
        kind = kinds.get(box.agent_class)
        if kind is None:
            continue
        cells = footprint_cells(target_from_box(box, target_from_global), box.size_wlh, grid)
        masks[kind][cells] = 1
        if box.is_dynamic(dynamic_speed_mps):
            masks[kind + "_dynamic"][cells] = 1
        tokens.append(box.instance_token)
        instance[cells] = len(tokens)
    for footprint in ego_footprints:
        cells = polygon_cells(np.asarray(footprint, dtype=np.float64), grid)
        for mask in list(masks.values()) + [instance]:
            mask[cells] = 0
    return AgentRasters(instance=instance, instance_tokens=tuple(tokens), **masks)


def tracked_pairs(
    boxes_now: list[Box] | tuple[Box, ...],
    boxes_before: list[Box] | tuple[Box, ...],
    classes: tuple[AgentClass, ...] = (AgentClass.VEHICLE,),
) -> list[tuple[Box, Box]]:
    """(box at tau, the same instance's box at tau - 1) of every agent of ``classes`` seen at both."""
    before = {b.instance_token: b for b in boxes_before}
    return [
        (box, before[box.instance_token])
        for box in boxes_now
        if box.agent_class in classes and box.instance_token in before
    ]


def flow_defined(
    boxes_now: list[Box] | tuple[Box, ...],
    boxes_before: list[Box] | tuple[Box, ...],
    target_from_global: np.ndarray,
    grid: GridSpec,
    classes: tuple[AgentClass, ...] = (AgentClass.VEHICLE,),
) -> np.ndarray:
    """<np.uint8: H, W> 1 on the cells where :func:`backward_flow` is defined: the footprints of the
    agents seen at both tau - 1 and tau. An agent that first appears at tau has no origin, so its
    flow (0 there) is no target."""
    defined = np.zeros(grid.shape, np.uint8)
    for box, _ in tracked_pairs(boxes_now, boxes_before, classes):
        rows, cols = footprint_cells(target_from_box(box, target_from_global), box.size_wlh, grid)
        defined[rows, cols] = 1
    return defined


def backward_flow(
    boxes_now: list[Box] | tuple[Box, ...],
    boxes_before: list[Box] | tuple[Box, ...],
    target_from_global: np.ndarray,
    grid: GridSpec,
    mode: str = "centroid",
    classes: tuple[AgentClass, ...] = (AgentClass.VEHICLE,),
) -> np.ndarray:
    """Backward flow at tau on the cells of each agent seen at both tau - 1 and tau.

    :param mode: ``"centroid"``: every cell of an agent gets the displacement of its centre
        (the paper's §V-A); ``"rigid"``: each cell gets the displacement of its own body point
        under the box's SE(2) motion, exact for turning agents.
    :return: <np.float32: 2, H, W> flow (x, y) in metres, 0 off agents.
    """
    if mode not in ("centroid", "rigid"):
        raise ValueError(f"mode must be 'centroid' or 'rigid', got {mode!r}")
    flow = np.zeros((2,) + grid.shape, np.float32)
    x, y = grid.cell_centres()
    for box, prev in tracked_pairs(boxes_now, boxes_before, classes):
        pose_now = target_from_box(box, target_from_global)
        pose_prev = target_from_box(prev, target_from_global)
        cells = footprint_cells(pose_now, box.size_wlh, grid)
        if mode == "centroid":
            flow[0][cells], flow[1][cells] = (
                pose_prev[0, 2] - pose_now[0, 2],
                pose_prev[1, 2] - pose_now[1, 2],
            )
        else:
            prev_from_now = pose_prev @ np.linalg.inv(pose_now)
            px, py = x[cells], y[cells]
            flow[0][cells] = prev_from_now[0, 0] * px + prev_from_now[0, 1] * py + prev_from_now[0, 2] - px
            flow[1][cells] = prev_from_now[1, 0] * px + prev_from_now[1, 1] * py + prev_from_now[1, 2] - py
    return flow


def correct_dogm(P: np.ndarray, moving: np.ndarray, still: np.ndarray) -> np.ndarray:
    """The future-DOGM target with annotation-corrected stat/dyn (the input DOGM is never touched).

    Occupied mass (stat + dyn) inside a moving box becomes dynamic, inside a still box static;
    free and unknown, and everything outside boxes, stay as they are.

    :param P: <np.float32: 4, H, W> [free, stat, dyn, unk]; ``moving``/``still`` <bool: H, W>.
    :return: a corrected copy; it still sums to 1 per cell.
    """
    out = np.array(P, dtype=np.float32, copy=True)
    occupied = out[1] + out[2]
    moving = moving.astype(bool)
    still = still.astype(bool) & ~moving
    out[1][moving], out[2][moving] = 0.0, occupied[moving]
    out[1][still], out[2][still] = occupied[still], 0.0
    return out

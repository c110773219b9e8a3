"""What one time step of a scene puts into a Rerun recording, one function per kind of data.

Each function takes the open ``rerun.RecordingStream`` and logs at the time the caller has set
(:mod:`pipeline.view.layout` names the paths). Arrays follow docs/design.md: grids ``[C, H, W]``
with row 0 ahead of the ego, metres and m/s in the frame the grid is drawn in.
"""

from __future__ import annotations

import cv2
import numpy as np
import rerun as rr

from dogmflow.datasets.categories import AgentClass
from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.pictures import block_peaks, dogm_rgb, fit_side
from dogmflow.datasets.records import Box, Camera, LidarSweep
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.ground import classify_returns

from . import layout

#: One arrow per block of this edge (metres): readable at any grid resolution.
ARROW_EVERY_M = 2.0
#: A block gets a velocity arrow when its most dynamic cell reaches this P_dyn.
MIN_DYNAMIC = 0.3
#: The ground-plane texture's longest side, pixels: a 1000 x 1000 DOGM each sweep would make the
#: recording 3 MB a step; the full-resolution grid is in the 2-D view (PNG, BEV_DOGM).
GROUND_TEXTURE_PX = 512


def log_static(rec) -> None:
    """The world's axes and the class legends, once."""
    rec.log(layout.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for path, classes in ((layout.LIDAR, layout.RETURN_CLASSES), (layout.BOXES, layout.AGENT_CLASSES)):
        rec.log(path, rr.AnnotationContext([(i, label, rgb) for i, label, rgb in classes]), static=True)
    rec.log(layout.BEV, rr.AnnotationContext([(i, l, c) for i, l, c in layout.AGENT_CLASSES]), static=True)


def return_classes(sweep: LidarSweep, cfg: DogmConfig) -> np.ndarray:
    """<np.uint8: n> the filter's class of each return (layout.RETURN_CLASSES).

    Ground and obstacle are :func:`~dogm_filter.ground.classify_returns`' split; a return
    farther than ``cfg.max_range_m`` from the sensor (planar) is beyond range whatever its height,
    since the filter leaves those cells unknown.
    """
    obstacle, ground, _ = classify_returns(sweep, cfg)
    classes = np.full(sweep.points.shape[1], layout.RETURN_OTHER, np.uint8)
    classes[ground] = layout.RETURN_GROUND
    classes[obstacle] = layout.RETURN_OBSTACLE
    planar = np.hypot(sweep.points[0] - sweep.origin[0], sweep.points[1] - sweep.origin[1])
    classes[planar > cfg.max_range_m] = layout.RETURN_BEYOND
    return classes


def log_pose(rec, global_from_ego: np.ndarray) -> None:
    rec.log(layout.EGO, rr.Transform3D(translation=global_from_ego[:3, 3], mat3x3=global_from_ego[:3, :3]))


def log_sweep(rec, sweep: LidarSweep, classes: np.ndarray) -> None:
    """The sweep in the ego frame, coloured by class through the static annotation context."""
    rec.log(layout.LIDAR, rr.Points3D(sweep.points.T, class_ids=classes, radii=0.04))


def log_boxes(rec, boxes: tuple[Box, ...] | list[Box], dynamic_speed_mps: float) -> None:
    """Annotated boxes in the global frame; the label is the category and the track (instance)."""
    if not boxes:
        rec.log(layout.BOXES, rr.Clear(recursive=False))
        return
    quats = [rr.Quaternion(xyzw=[b.rotation[1], b.rotation[2], b.rotation[3], b.rotation[0]]) for b in boxes]
    rec.log(
        layout.BOXES,
        rr.Boxes3D(
            centers=[b.center for b in boxes],
            half_sizes=[(b.size_wlh[1] / 2, b.size_wlh[0] / 2, b.size_wlh[2] / 2) for b in boxes],
            quaternions=quats,
            labels=[f"{b.category} #{b.instance_token[:8]}" for b in boxes],
            class_ids=[agent_class_id(b, dynamic_speed_mps) for b in boxes],
        ),
    )


def agent_class_id(box: Box, dynamic_speed_mps: float) -> int:
    base = layout.AGENT_CLASS_ID[box.agent_class]
    return base + 1 if box.agent_class is not AgentClass.OTHER and box.is_dynamic(dynamic_speed_mps) else base


def log_cameras(rec, cameras: dict[str, Camera]) -> list[str]:
    """Each camera's pose, pinhole and JPEG (not decoded: the viewer does); returns the missing files."""
    missing = []
    for channel, cam in cameras.items():
        path = f"{layout.CAMERAS}/{channel}"
        global_from_camera = cam.global_from_ego @ cam.ego_from_camera
        rec.log(
            path, rr.Transform3D(translation=global_from_camera[:3, 3], mat3x3=global_from_camera[:3, :3])
        )
        rec.log(
            path,
            rr.Pinhole(
                image_from_camera=cam.intrinsics,
                width=cam.width,
                height=cam.height,
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=2.0,
            ),
        )
        try:
            rec.log(path, rr.EncodedImage(path=cam.image_path))
        except OSError:
            missing.append(cam.image_path)
    return missing


def log_dogm(rec, P: np.ndarray, V: np.ndarray, grid: GridSpec) -> None:
    """The DOGM on the ground plane (3-D) and as a grid image (2-D), with velocity arrows.

    :param P: <np.float: 4, H, W> [free, stat, dyn, unk]; :param V: <np.float: 2, H, W> m/s, ego frame.
    """
    rgb = dogm_rgb(P)
    (x0, x1), (y0, y1) = grid.x_range, grid.y_range
    # Texture (u, v) = (0, 0) is the image's top-left corner: row 0 (+x) and column 0 (+y).
    rec.log(
        layout.DOGM_GROUND,
        rr.Mesh3D(
            vertex_positions=[[x1, y1, 0.0], [x1, y0, 0.0], [x0, y0, 0.0], [x0, y1, 0.0]],
            triangle_indices=[[0, 1, 2], [0, 2, 3]],
            vertex_texcoords=[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]],
            albedo_texture=fit_side(rgb, GROUND_TEXTURE_PX),
        ),
    )
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    rec.log(layout.BEV_DOGM, rr.EncodedImage(contents=png.tobytes(), media_type="image/png"))
    step = max(1, int(round(ARROW_EVERY_M / grid.resolution)))
    rows, cols = block_peaks(np.asarray(P[2], np.float32), step, MIN_DYNAMIC)
    vx, vy = (np.asarray(V[i, rows, cols], np.float64) for i in (0, 1))
    x, y = grid.metres_from_cell(rows, cols)
    rec.log(
        layout.DOGM_VELOCITY,
        rr.Arrows3D(
            origins=np.stack([x, y, np.full_like(x, 0.3)], 1),
            vectors=np.stack([vx, vy, 0 * vx], 1),
            radii=0.06,
        ),
    )
    rec.log(layout.BEV_VELOCITY, _grid_arrows(rows, cols, 0.5 * vx, 0.5 * vy, grid, (255, 255, 255)))


def _grid_arrows(rows, cols, dx_m, dy_m, grid: GridSpec, colour):
    """Arrows2D in grid pixels of metric displacements (dx, dy) at cells (rows, cols)."""
    # +x runs up the image (towards row 0) and +y to the left (towards column 0).
    vectors = np.stack([-np.asarray(dy_m), -np.asarray(dx_m)], 1) / grid.resolution
    return rr.Arrows2D(origins=np.stack([cols, rows], 1).astype(np.float64), vectors=vectors, colors=colour)


def agent_raster(grids: dict[str, np.ndarray]) -> np.ndarray:
    """<np.uint8: H, W> layout.AGENT_CLASSES of the frames store's agent masks (vehicle, ...)."""
    out = np.zeros(np.shape(grids["vehicle"]), np.uint8)
    for kind in (AgentClass.VEHICLE, AgentClass.PEDESTRIAN, AgentClass.CYCLIST):
        base = layout.AGENT_CLASS_ID[kind]
        out[np.asarray(grids[kind.value]) > 0] = base
        out[np.asarray(grids[f"{kind.value}_dynamic"]) > 0] = base + 1
    return out


def log_agents(rec, agents: np.ndarray, flow: np.ndarray | None, grid: GridSpec) -> None:
    """The ground-truth agent raster and, where given, its backward flow <np.float: 2, H, W> (m):
    one arrow per metre, at the cell of longest flow."""
    rec.log(layout.BEV_AGENTS, rr.SegmentationImage(agents, opacity=0.5))
    if flow is not None:
        length = np.hypot(flow[0], flow[1])
        _log_flow(rec, layout.BEV_FLOW, np.where(length > 0, length, -1.0), flow, grid, every_m=1.0)


def log_probability(rec, path: str, p: np.ndarray) -> None:
    """A probability grid <np.float: H, W> as an 8-bit grey image (black 0, white 1)."""
    rec.log(path, rr.Image(np.clip(np.asarray(p, np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)))


def log_forecast(rec, tau: int, truth: dict, pred: dict | None, grid: GridSpec) -> None:
    """Horizon ``tau`` (1-based) of one sample: the true vehicle grid and flow, and the forecast's.

    :param truth: ``fut_veh`` <H, W> and ``fut_flow`` <2, H, W> of that horizon (the store's arrays).
    :param pred: ``veh`` <H, W> and ``flow`` <2, H, W> of the network, or None.
    """
    log_probability(rec, layout.forecast_path(tau, "truth"), truth["fut_veh"])
    _log_flow(rec, layout.forecast_path(tau, "truth/flow"), _on(truth["fut_veh"]), truth["fut_flow"], grid)
    if pred is None:
        return
    log_probability(rec, layout.forecast_path(tau, "predicted"), pred["veh"])
    if "flow" in pred:
        _log_flow(rec, layout.forecast_path(tau, "predicted/flow"), _on(pred["veh"]), pred["flow"], grid)


def _on(p: np.ndarray) -> np.ndarray:
    """1 where a grid's probability passes 0.5, else -1: the arrow weight of a vehicle cell."""
    return np.where(np.asarray(p) > 0.5, 1.0, -1.0)


def _log_flow(
    rec, path: str, weight: np.ndarray, flow: np.ndarray, grid: GridSpec, every_m: float = ARROW_EVERY_M
) -> None:
    """Arrows of ``flow`` <2, H, W> (m) at the cell of largest positive ``weight`` per block."""
    rows, cols = block_peaks(weight, max(1, int(round(every_m / grid.resolution))), 1e-6)
    rec.log(path, _grid_arrows(rows, cols, flow[0, rows, cols], flow[1, rows, cols], grid, (255, 80, 80)))

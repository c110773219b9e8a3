"""``dogmflow inspect``: a summary row per scene, and overview pictures of a loaded scene (a BEV of
one keyframe beside its six camera images).

The BEV is drawn on a :class:`~datasets.grid.GridSpec`, so it follows the project's one axis
convention (x forward = up, y left = left): LiDAR points coloured by height, annotated boxes
coloured by agent class with their velocity arrows (1 s of motion), and the ego's path.
"""

from __future__ import annotations

import os
from collections import Counter

import cv2
import numpy as np

from dogmflow.datasets import geometry
from dogmflow.datasets.adapter import DatasetAdapter, SceneFailure, iter_scenes
from dogmflow.datasets.categories import AgentClass
from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.records import Frame, Scene

#: BGR colour of each agent class in the pictures.
CLASS_BGR = {
    AgentClass.VEHICLE: (60, 160, 255),
    AgentClass.PEDESTRIAN: (80, 80, 255),
    AgentClass.CYCLIST: (80, 220, 80),
    AgentClass.OTHER: (200, 200, 200),
}
CAMERA_LAYOUT = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)


OVERVIEW_GRID = GridSpec(800, 800, 0.1)  # 80 x 80 m at 0.1 m


def draw_bev(scene: Scene, frame: Frame, grid: GridSpec = OVERVIEW_GRID) -> np.ndarray:
    """<np.uint8: H, W, 3> BGR bird's-eye view of ``frame`` in its ego frame."""
    image = np.full(grid.shape + (3,), 25, dtype=np.uint8)
    sweep = frame.load_lidar()
    pts = sweep.points
    if pts.shape[1]:
        uv = grid.pixel_from_metres(pts[:2].astype(np.float64))
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        ok = (u >= 0) & (u < grid.cols) & (v >= 0) & (v < grid.rows)
        height = np.clip((pts[2] + 0.5) / 4.0, 0, 1)  # ground dark, tall bright
        colours = cv2.applyColorMap((height * 255).astype(np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)[:, 0]
        image[v[ok], u[ok]] = colours[ok]

    ego_from_global = geometry.invert(frame.global_from_ego)
    path = np.array([f.global_from_ego[:3, 3] for f in scene.frames]).T
    path_ego = geometry.transform_points(ego_from_global, path)[:2]
    cv2.polylines(
        image,
        [np.round(grid.pixel_from_metres(path_ego)).astype(np.int32)],
        False,
        (255, 255, 255),
        1,
        cv2.LINE_AA,
    )

    for box in frame.boxes:
        ego_from_box = ego_from_global @ box.global_from_box()
        corners = geometry.box_corners(
            ego_from_box[:3, 3], box.size_wlh, geometry.yaw_from_transform(ego_from_box)
        )
        poly = np.round(grid.pixel_from_metres(corners)).astype(np.int32)
        colour = CLASS_BGR[box.agent_class]
        cv2.polylines(image, [poly], True, colour, 2, cv2.LINE_AA)
        if np.all(np.isfinite(box.velocity)) and box.speed > 0.2:
            v_ego = geometry.rotate_vectors(ego_from_global, box.velocity.reshape(2, 1))[:, 0]
            tip = ego_from_box[:2, 3] + v_ego  # one second ahead
            a, b = np.round(grid.pixel_from_metres(np.stack([ego_from_box[:2, 3], tip], axis=1))).astype(int)
            cv2.arrowedLine(
                image, tuple(map(int, a)), tuple(map(int, b)), colour, 2, cv2.LINE_AA, tipLength=0.2
            )
    ego_poly = np.round(
        grid.pixel_from_metres(geometry.box_corners((1.0, 0.0), (1.9, 4.6, 1.6), 0.0))
    ).astype(np.int32)
    cv2.fillConvexPoly(image, ego_poly, (255, 255, 255))
    cv2.putText(
        image,
        f"{scene.name}  t={frame.timestamp_s - scene.frames[0].timestamp_s:.1f}s  {grid.extent_m[0]:.0f} m",
        (8, 22),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.6,
        (255, 255, 255),
        1,
        cv2.LINE_AA,
    )
    return image


def draw_cameras(frame: Frame, tile_width: int = 400) -> np.ndarray:
    """<np.uint8: H, W, 3> BGR: the six cameras, front row on top, each labelled."""
    rows = []
    for row in CAMERA_LAYOUT:
        tiles = []
        for channel in row:
            if channel in frame.cameras:
                rgb = frame.cameras[channel].load_image()
                tile = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
                tile = cv2.resize(
                    tile,
                    (tile_width, int(round(tile.shape[0] * tile_width / tile.shape[1]))),
                    interpolation=cv2.INTER_AREA,
                )
            else:
                tile = np.zeros((int(tile_width * 9 / 16), tile_width, 3), dtype=np.uint8)
            cv2.putText(
                tile, channel, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA
            )
            tiles.append(tile)
        height = min(t.shape[0] for t in tiles)
        rows.append(np.hstack([t[:height] for t in tiles]))
    return np.vstack(rows)


def scene_overview(scene: Scene, keyframe_index: int | None = None) -> np.ndarray:
    """BEV and cameras of one keyframe side by side (the middle keyframe by default)."""
    keyframes = scene.keyframes
    if not keyframes:
        raise ValueError(f"scene {scene.name!r} has no keyframe to draw")
    frame = keyframes[len(keyframes) // 2 if keyframe_index is None else keyframe_index]
    bev = draw_bev(scene, frame)
    cams = draw_cameras(frame)
    cams = cv2.resize(
        cams,
        (int(round(cams.shape[1] * bev.shape[0] / cams.shape[0])), bev.shape[0]),
        interpolation=cv2.INTER_AREA,
    )
    return np.hstack([bev, cams])


def scene_summary(scene: Scene) -> dict:
    """One row of ``dogmflow inspect``: frames, keyframes, duration, rates, cameras, points, classes."""
    classes = Counter(b.agent_class.value for f in scene.keyframes for b in f.boxes)
    first = scene.keyframes[0] if scene.keyframes else scene.frames[0]
    sweep = first.load_lidar()
    return {
        "scene": scene.name,
        "frames": len(scene.frames),
        "keyframes": len(scene.keyframes),
        "duration_s": round(scene.duration_s, 2),
        "sweep_hz": round((len(scene.frames) - 1) / scene.duration_s, 2) if scene.duration_s else None,
        "cameras": len(first.cameras),
        "points_first_keyframe": int(sweep.points.shape[1]),
        "annotations": dict(sorted(classes.items())),
    }


def print_summaries(rows: list[dict]) -> None:
    print(
        f"{'scene':<14}{'frames':>7}{'keyfr':>7}{'dur s':>7}"
        f"{'Hz':>6}{'cams':>5}{'points':>8}  annotations (all keyframes)"
    )
    for r in rows:
        print(
            f"{r['scene']:<14}{r['frames']:>7}{r['keyframes']:>7}{r['duration_s']:>7}{r['sweep_hz'] or 0:>6}"
            f"{r['cameras']:>5}{r['points_first_keyframe']:>8}  {r['annotations']}"
        )


def inspect_split(
    adapter: DatasetAdapter, split: str, out: str | None
) -> tuple[list[dict], list[SceneFailure]]:
    """Load every scene of ``split``, print a summary, and write overview pictures to ``out``.

    :return: (the summary rows, the scenes skipped with why).
    """
    rows, failures = [], []
    names = adapter.scene_names(split)
    # check_files: a scene with a missing sweep or image is skipped whole, before any work on it.
    for scene in iter_scenes(adapter, names, failures=failures, check_files=True):
        try:
            row = scene_summary(scene)
            if out:
                os.makedirs(out, exist_ok=True)
                row["overview"] = os.path.join(out, f"overview_{scene.name}.png")
                cv2.imwrite(row["overview"], scene_overview(scene))
        except DatasetError as exc:  # a file that exists but is corrupt
            failures.append(SceneFailure(scene.name, str(exc), exc))
            continue
        rows.append(row)
    print_summaries(rows)
    for failure in failures:
        print(f"SKIPPED {failure.scene}: {failure.reason}")
    return rows, failures

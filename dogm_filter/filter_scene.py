"""Run the DOGM filter over a scene and write its frames, pictures and GIF (``dogmflow dogm``).

Output folder::

    OUT/dogm_config.json             the resolved DogmConfig, scene, dataset and timings
    OUT/frames/<i>_<timestamp>.npz    P <float16: 4, H, W>, V, V_cov <float16>, global_from_ego, timestamp_us
                                     (every sweep, or keyframes only)
    OUT/png/<i>_<timestamp>.png       RGB: R = unknown, G = dynamic, B = static, black = free; arrows
    OUT/<scene>.gif                   the PNGs as an animation
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass

import cv2
import numpy as np
from tqdm import tqdm

from dogmflow.datasets.frames_store import write_npz
from dogmflow.datasets.half import to_float16
from dogmflow.datasets.records import Scene

from .config import DogmConfig
from .filter import Dogm, DogmFilter
from .render import GIF_SIDE, draw_dogm, fit_side, write_gif

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SceneRun:
    out: str
    gif: str
    n_frames: int
    n_written: int
    seconds: float


def save_dogm(path: str, dogm: Dogm) -> None:
    """One DOGM as a compressed .npz (float16 grids: 3 significant digits are plenty for pictures
    and inspection)."""
    write_npz(
        path,
        P=to_float16(dogm.P),
        V=to_float16(dogm.V),
        V_cov=to_float16(dogm.V_cov),
        global_from_ego=dogm.global_from_ego,
        timestamp_us=np.int64(dogm.timestamp_us),
    )


def run_scene(
    scene: Scene,
    out: str,
    cfg: DogmConfig | None = None,
    keyframes_only: bool = False,
    rate_hz: float = 10.0,
    backend: str = "numba",
) -> SceneRun:
    """Filter every sweep of ``scene`` (thinned to ``rate_hz``), write frames and pictures to ``out``.

    :param keyframes_only: write .npz frames at keyframes only (1.4 MB each at the default grid);
        the filter still runs on every sweep and every sweep gets its picture.
    """
    cfg = cfg or DogmConfig()
    scene = scene.at_rate(rate_hz)
    for sub in ("frames", "png"):
        os.makedirs(os.path.join(out, sub), exist_ok=True)
    flt = DogmFilter(cfg, backend=backend)
    start = time.perf_counter()
    pictures, written, dropped = [], 0, 0
    t0 = scene.frames[0].timestamp_us if scene.frames else 0
    for i, frame in enumerate(tqdm(scene.frames, desc=f"DOGM {scene.name}", unit="sweep")):
        sweep = frame.load_lidar()
        dropped += sweep.n_dropped
        dogm = flt.process(frame, sweep)
        stem = f"{i:04d}_{frame.timestamp_us}"
        if frame.is_keyframe or not keyframes_only:
            save_dogm(os.path.join(out, "frames", stem + ".npz"), dogm)
            written += 1
        title = f"{scene.name} t={(frame.timestamp_us - t0) * 1e-6:5.1f}s{' KF' if frame.is_keyframe else ''}"
        picture = draw_dogm(dogm.P, dogm.V, cfg.grid, title=title)
        cv2.imwrite(os.path.join(out, "png", stem + ".png"), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
        pictures.append(fit_side(picture, GIF_SIDE))  # keep only the small copy: 200 sweeps x 3 MB add up
    seconds = time.perf_counter() - start
    gif = os.path.join(out, f"{scene.name}.gif")
    if pictures:
        real_hz = (len(scene.frames) - 1) / scene.duration_s if scene.duration_s else rate_hz
        write_gif(gif, pictures, fps=min(rate_hz, real_hz))  # a 5 Hz log plays in real time too
    with open(os.path.join(out, "dogm_config.json"), "w") as f:
        json.dump(
            {
                "scene": scene.name,
                "dataset": scene.dataset,
                "backend": backend,
                "rate_hz": rate_hz,
                "frames": len(scene.frames),
                "written": written,
                "points_dropped": dropped,  # non-finite or beyond sensor_io.MAX_POINT_RANGE_M
                "seconds": round(seconds, 2),
                "step_seconds": {k: round(v, 3) for k, v in flt.timings.items()},
                "config": cfg.to_dict(),
            },
            f,
            indent=1,
        )
    return SceneRun(out, gif, len(scene.frames), written, seconds)

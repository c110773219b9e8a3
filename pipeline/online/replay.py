"""Replaying a log through :class:`OnlineForecaster`: pacing, truth for the pictures, panels, GIF.

The truth of a forecast made at t (the annotated vehicles at t + 0.5 ... t + 2.5 s, in ego(t)'s
frame, rasterised as the shards stage does) arrives 2.5 s later: each forecast waits in a queue
of at most ``ceil(2.5 s / keyframe period) + 1`` entries until its last future keyframe has passed,
then its panel is drawn. A log without annotations gets panels without truth.
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from dogmflow.datasets import geometry
from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.pictures import fit_side, ogm_rgb, write_gif
from dogmflow.datasets.records import Frame, Scene
from dogmflow.datasets.shards import FUTURE_S

from ..labels.ground_truth import ego_footprint, rasterise_agents
from .forecaster import EXACT_S, Forecast, OnlineForecaster, StepResult

log = logging.getLogger(__name__)
GIF_WIDTH = 1200  # px: the panel is 6 tiles wide


def require_cameras(scene: Scene) -> None:
    """The predictor needs S, and S needs the cameras: a scene whose keyframes have none stops here.

    :raises DatasetError: one line naming the scene and what is missing.
    """
    keyframes = scene.keyframes
    if not keyframes:
        raise DatasetError(f"scene {scene.name} has no keyframes: nothing to forecast at")
    if not any(kf.cameras for kf in keyframes):
        raise DatasetError(
            f"scene {scene.name} has no camera images: the online forecaster needs S, the LSS "
            "vehicle probability from the keyframes' cameras"
        )


@dataclass
class _Pending:
    forecast: Forecast
    truth: np.ndarray  # <uint8: T, H, W> vehicle truth per tau
    seen: np.ndarray  # <bool: T> which taus had an annotated keyframe


def _outline(image: np.ndarray, mask: np.ndarray, colour=(255, 60, 60)) -> np.ndarray:
    """``image`` with the outline of ``mask`` (the truth) drawn on it."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return cv2.drawContours(np.ascontiguousarray(image), contours, -1, colour, 1)


def _tile(p: np.ndarray, label: str, truth: np.ndarray | None = None) -> np.ndarray:
    if p.ndim == 2:
        p = np.repeat(np.clip(p * 255.0 + 0.5, 0, 255).astype(np.uint8)[..., None], 3, axis=-1)
    if truth is not None:
        p = _outline(p, truth)
    bar = np.zeros((20, p.shape[1], 3), np.uint8)
    cv2.putText(bar, label, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return np.vstack([bar, p])


def forecast_panel(forecast: Forecast, truth: np.ndarray | None, seen: np.ndarray | None, title: str):
    """<np.uint8: h, w, 3> RGB: row 1 the DOGM at t and W^veh per tau, row 2 S at t and P^veh per tau;
    the annotated vehicles (truth) outlined in red where a keyframe at t + tau had them."""
    x, out = forecast.inputs[-1], forecast.outputs
    T = out["veh"].shape[0]
    top, bottom = [_tile(ogm_rgb(x[:3]), "DOGM at t")], [_tile(x[5], "S (LSS) at t")]
    for tau in range(T):
        gt = truth[tau] if truth is not None and seen is not None and seen[tau] else None
        when = f"t+{FUTURE_S[tau]:.1f}s"
        w = out["w_veh"][tau] if "w_veh" in out else np.zeros_like(out["veh"][tau])
        top.append(_tile(w, f"{when} W^veh", gt))
        bottom.append(_tile(out["veh"][tau], f"{when} P^veh", gt))

    def row(tiles):
        sep = np.full((tiles[0].shape[0], 2, 3), 255, np.uint8)
        return np.hstack([c for t in tiles for c in (t, sep)][:-1])

    panel = np.vstack([row(top), np.full((2, row(top).shape[1], 3), 255, np.uint8), row(bottom)])
    bar = np.zeros((24, panel.shape[1], 3), np.uint8)
    cv2.putText(bar, title, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.vstack([bar, panel])


@dataclass
class ReplayReport:
    latency: dict
    sweeps: int = 0
    forecasts: int = 0
    skipped_sweeps: int = 0
    resets: int = 0
    events: list[str] = field(default_factory=list)  # the first 50 warnings
    deadline_misses: int | None = None  # --realtime: sweeps not done before the next one arrived
    max_lag_ms: float | None = None
    panels: list[str] = field(default_factory=list)
    gif: str | None = None
    #: the process's peak RSS (MB) after every 5 s of the log's time, and at its end ("end"): flat
    #: when the loop allocates nothing per step (its buffers are made once, latency is histograms)
    peak_rss_mb: dict[str, float] = field(default_factory=dict)


class PanelWriter:
    """Draws each forecast's panel once its truth is in, writes the PNGs and, at the end, the GIF."""

    def __init__(self, out: str, scene: str, grid: GridSpec, cfg, dynamic_speed_mps: float = 0.5) -> None:
        self.out, self.scene, self.grid = out, scene, grid
        self.ego_body = np.vstack([ego_footprint(cfg), np.zeros((1, 4))])
        self.dyn_speed = dynamic_speed_mps
        self.pending: deque[_Pending] = deque()
        self.frames: list[np.ndarray] = []  # GIF frames, GIF_WIDTH wide
        self.paths: list[str] = []
        self.t0_us: int | None = None
        os.makedirs(os.path.join(out, "panels"), exist_ok=True)

    def keyframe(self, frame: Frame) -> None:
        """A keyframe passed: its annotations are the truth of the pending forecasts at its time."""
        for p in self.pending:
            dt_s = (frame.timestamp_us - p.forecast.timestamp_us) * 1e-6
            for tau, offset in enumerate(FUTURE_S):
                if abs(dt_s - offset) <= EXACT_S and frame.boxes:
                    t_from_global = geometry.invert(p.forecast.global_from_ego)
                    ego_here = geometry.transform_points(t_from_global @ frame.global_from_ego, self.ego_body)
                    gt = rasterise_agents(
                        frame.boxes, t_from_global, self.grid, self.dyn_speed, ego_footprints=[ego_here[:2]]
                    )
                    p.truth[tau], p.seen[tau] = gt.vehicle, True
        while self.pending and (frame.timestamp_us - self.pending[0].forecast.timestamp_us) * 1e-6 >= (
            FUTURE_S[-1] - EXACT_S
        ):
            self._draw(self.pending.popleft())

    def add(self, forecast: Forecast) -> None:
        T = forecast.outputs["veh"].shape[0]
        if self.t0_us is None:
            self.t0_us = forecast.timestamp_us
        self.pending.append(_Pending(forecast, np.zeros((T,) + self.grid.shape, np.uint8), np.zeros(T, bool)))

    def _draw(self, p: _Pending) -> None:
        t_s = (p.forecast.timestamp_us - (self.t0_us or 0)) * 1e-6
        k = len(self.paths)
        title = (
            f"online {self.scene} forecast {k} at t={t_s:.1f} s (red: annotated vehicles at t+tau, "
            f"{int(p.seen.sum())}/{len(p.seen)} taus)"
        )
        panel = forecast_panel(p.forecast, p.truth, p.seen, title)
        path = os.path.join(self.out, "panels", f"{self.scene}_{k:03d}.png")
        cv2.imwrite(path, cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
        self.paths.append(path)
        self.frames.append(fit_side(panel, GIF_WIDTH))

    def finish(self) -> str | None:
        """Draw what is left (its truth partial) and write the GIF (2 fps: one frame per forecast)."""
        while self.pending:
            self._draw(self.pending.popleft())
        if not self.frames:
            return None
        gif = os.path.join(self.out, f"{self.scene}_online.gif")
        write_gif(gif, self.frames, fps=2.0, max_side=GIF_WIDTH)
        return gif


RSS_EVERY_S = 5.0  # log seconds between the peak-RSS records of a replay


def peak_rss_mb() -> float:
    """This process's peak resident set so far, MB (Linux reports ``ru_maxrss`` in KB)."""
    import resource

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)


def replay(
    forecaster: OnlineForecaster,
    frames: list[Frame] | tuple[Frame, ...],
    realtime: bool = False,
    panels: PanelWriter | None = None,
    on_step: Callable[[StepResult], None] | None = None,
    preload: bool = False,
) -> ReplayReport:
    """Feed ``frames`` to ``forecaster`` in the given order.

    :param realtime: pace the sweeps at their timestamps (wall clock) and count deadline misses.
    :param preload: read each sweep before its step, outside the timed step (bench: the DOGM time
        without the disk).
    """
    rep = ReplayReport(latency={})
    wall0 = ts0 = None
    log0_us, next_mark_s = (frames[0].timestamp_us if frames else 0), RSS_EVERY_S
    misses, max_lag_ms = 0, float("-inf")  # counters, not a list: a long log costs nothing more
    for i, frame in enumerate(frames):
        if realtime:
            if wall0 is None:
                wall0, ts0 = time.perf_counter(), frame.timestamp_us
            due = wall0 + (frame.timestamp_us - ts0) * 1e-6
            if due > time.perf_counter():
                time.sleep(due - time.perf_counter())
        sweep = None
        if preload:
            try:
                sweep = frame.load_lidar()
            except (DatasetError, OSError, ValueError):
                sweep = None  # the step reads it again and reports it
        res = forecaster.step(frame, sweep)
        rep.sweeps += 1
        rep.skipped_sweeps += res.skipped
        rep.resets += res.reset
        rep.events.extend(res.events[: max(0, 50 - len(rep.events))])
        if realtime and i + 1 < len(frames):
            next_due = wall0 + (frames[i + 1].timestamp_us - ts0) * 1e-6
            late_ms = (time.perf_counter() - next_due) * 1e3
            misses += late_ms > 0
            max_lag_ms = max(max_lag_ms, late_ms)
        if res.forecast is not None:
            rep.forecasts += 1
            if panels is not None:
                panels.add(res.forecast)
        if panels is not None and frame.is_keyframe and not res.skipped:
            panels.keyframe(frame)
        if on_step is not None:
            on_step(res)
        while (frame.timestamp_us - log0_us) * 1e-6 >= next_mark_s:  # a gap in the log passes marks
            rep.peak_rss_mb[f"{next_mark_s:g}"] = peak_rss_mb()
            next_mark_s += RSS_EVERY_S
    rep.peak_rss_mb["end"] = peak_rss_mb()
    if realtime:
        rep.deadline_misses = int(misses)
        rep.max_lag_ms = round(max_lag_ms, 1) if np.isfinite(max_lag_ms) else 0.0
    if panels is not None:
        rep.gif = panels.finish()
        rep.panels = panels.paths
    rep.latency = forecaster.latency.report()
    return rep

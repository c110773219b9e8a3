"""The online forecaster: a sweep in, a forecast out at every keyframe, in fixed memory.

:class:`OnlineForecaster` runs the DOGM filter on every sweep; at each keyframe it runs the LSS on
the keyframe's cameras and keeps (P, V, S, pose) in a preallocated ring of past keyframes; when
the ring holds the keyframes at t - 1.0 s and t - 0.5 s (within 25 ms, as the shards stage's
windows), it assembles the 6-channel input of the three past frames in ego(t)'s frame
(:func:`pipeline.labels.network_input.frame_input`, the shards stage's own) and runs the predictor. Nothing
goes through a frames store or Zarr, and no buffer grows with the log.

The assembled input is rounded to float16 before the predictor, as the sample store keeps it:
the network was trained on those values, and so the forecast equals ``dogmflow predict`` on the
stored sample. ``Forecast.inputs`` keeps the float32 values before that rounding.

Bad input never stops the loop; each case is logged as a warning and named in the step's result:

- a sweep at or before the previous one's time (out of order, duplicated): skipped, the filter's
  state kept;
- a gap of more than ``max_gap_s`` since the previous sweep (sweeps missing): the filter and the
  history reset, as the filter itself does at a pose jump (no window spans a reset, as offline);
- a sweep file that cannot be read: skipped;
- a keyframe whose cameras are missing or unreadable: no S, so that keyframe cannot serve as a
  past frame; the forecasts that need it are skipped until the history holds three good ones.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from dogmflow.datasets import geometry
from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.grid import SAMPLE_GRID, GridSpec
from dogmflow.datasets.records import Frame, LidarSweep
from dogmflow.datasets.shards import INPUT_CHANNELS, N_PAST, PAST_S
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.filter import Dogm, DogmFilter

from ..labels.network_input import KeyframePart, frame_input
from .latency import LatencyLog
from .lss import load_lss, missing_cameras, s_of_keyframe

log = logging.getLogger(__name__)

OUTPUT_KEYS = ("det", "veh", "flow", "ogm", "w_veh", "w_dyn")
EXACT_S = 0.025  # a past keyframe within 25 ms of t - 0.5 s / t - 1.0 s (plan_windows' exact_s)


@dataclass
class Forecast:
    """The forecast at keyframe t, in ego(t)'s frame on the sample grid the network was trained on.

    :param inputs: <np.float32: 3, 6, H, W> X at t-1.0, t-0.5, t (before the float16 rounding).
    :param outputs: the predictor's outputs without the batch axis: ``veh`` <T, H, W> P^veh,
        ``flow`` <T, 2, H, W> P^flow (m), ``w_veh`` <T, H, W> W^veh, ``ogm`` <T, 3, H, W> O =
        [O_unk, O_stat, O_dyn], ``det`` <2, H, W> and ``w_dyn`` where the network has them; T = 5
        (tau = 0.5 ... 2.5 s).
    """

    timestamp_us: int
    token: str
    global_from_ego: np.ndarray
    inputs: np.ndarray
    outputs: dict[str, np.ndarray]


@dataclass
class StepResult:
    """What one :meth:`OnlineForecaster.step` did.

    :param dogm: the filter's output at this sweep (None when the sweep was skipped).
    :param forecast: the forecast, at a keyframe with a complete history.
    :param events: warnings of this step (a skipped sweep, a reset, a keyframe without S).
    :param timings_ms: the stages that ran, milliseconds.
    """

    timestamp_us: int
    is_keyframe: bool
    dogm: Dogm | None = None
    forecast: Forecast | None = None
    reset: bool = False
    skipped: bool = False
    events: list[str] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)


class KeyframeHistory:
    """A ring of the last ``slots`` keyframes' P, V, S and pose, allocated once."""

    def __init__(self, slots: int, dogm_grid: GridSpec, s_grid: GridSpec) -> None:
        self.P = np.zeros((slots, 4) + dogm_grid.shape, np.float32)
        self.V = np.zeros((slots, 2) + dogm_grid.shape, np.float32)
        self.S = np.zeros((slots,) + s_grid.shape, np.float32)
        self.pose = np.zeros((slots, 4, 4), np.float64)
        self.timestamp_us = np.zeros(slots, np.int64)
        self.valid = np.zeros(slots, bool)  # False: empty, or a keyframe without S
        self._next = 0

    def clear(self) -> None:
        self.valid[:] = False

    def push(self, timestamp_us: int, pose: np.ndarray, P, V, S) -> int:
        """Store one keyframe (``S`` None: no S; the slot is kept but marked unusable)."""
        k = self._next
        self._next = (k + 1) % len(self.valid)
        self.timestamp_us[k], self.pose[k] = timestamp_us, pose
        np.copyto(self.P[k], P)
        np.copyto(self.V[k], V)
        if S is not None:
            np.copyto(self.S[k], S)
        self.valid[k] = S is not None
        return k

    def find(self, timestamp_us: int) -> int | None:
        """The slot of the keyframe within :data:`EXACT_S` of ``timestamp_us`` (any, valid or not)."""
        dt = np.abs(self.timestamp_us - timestamp_us)  # an empty slot's 0 is decades away
        k = int(np.argmin(dt))
        return k if dt[k] <= EXACT_S * 1e6 else None


class OnlineForecaster:
    """Sweeps in (time order), forecasts out (see the module doc).

    :param dogm_cfg: the DOGM filter's config (the one the frames stage used for training).
    :param lss_run: an LSS run or checkpoint folder (or a LiftSplatShoot module).
    :param model_run: a forecaster run or checkpoint folder (or a network module).
    :param device: ``'cpu'`` or ``'cuda'``.
    :param grid: the sample grid of the inputs (None: the one the network was trained on).
    :param max_gap_s: a longer silence between sweeps resets the filter and the history.
    :param history_slots: keyframes kept (6 covers 1 s of keyframes at up to 5 Hz).
    """

    def __init__(
        self,
        dogm_cfg: DogmConfig,
        lss_run,
        model_run,
        device: str = "cpu",
        grid: GridSpec | None = None,
        max_gap_s: float = 0.5,
        history_slots: int = 6,
    ) -> None:
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError("--device cuda, but torch sees no CUDA device")
        self.cfg, self.max_gap_s = dogm_cfg, max_gap_s
        self.filter = DogmFilter(dogm_cfg)
        self.lss, self.lss_cfg = load_lss(lss_run, self.device)
        self.model = self._load_model(model_run)
        self.grid = grid = grid or self._trained_grid(model_run)
        self.history = KeyframeHistory(history_slots, dogm_cfg.grid, self.lss_cfg.bev_grid)
        shape = (N_PAST, len(INPUT_CHANNELS)) + grid.shape
        self.inputs = np.zeros(shape, np.float32)
        self._stored = torch.zeros((1,) + shape, dtype=torch.float32, device=self.device)
        self.latency = LatencyLog()
        self.last_timestamp_us: int | None = None

    def _load_model(self, model_run) -> torch.nn.Module:
        if isinstance(model_run, torch.nn.Module):
            return model_run.to(self.device).eval()
        from dogmflow.model.predict import load_forecaster

        return load_forecaster(model_run, self.device)

    @staticmethod
    def _trained_grid(model_run) -> GridSpec:
        """The sample grid the network was trained on (its run's config; a module: the paper's)."""
        if isinstance(model_run, torch.nn.Module):
            return SAMPLE_GRID
        from dogmflow.model.checkpoint import load_config

        return load_config(model_run).sample_grid

    def reset(self) -> None:
        """Forget the filter state and the history (the next sweep starts afresh)."""
        self.filter.reset()
        self.history.clear()
        self.last_timestamp_us = None

    # -- the loop ---------------------------------------------------------------------------------
    def step(self, frame: Frame, sweep: LidarSweep | None = None) -> StepResult:
        """One sweep (``sweep``: its points if already read): the DOGM; at a keyframe, S and a forecast."""
        start = time.perf_counter()
        res = StepResult(int(frame.timestamp_us), bool(frame.is_keyframe))
        if self.last_timestamp_us is not None:
            dt_s = (res.timestamp_us - self.last_timestamp_us) * 1e-6
            if dt_s <= 0:
                self._warn(
                    res,
                    f"sweep {frame.token} at {res.timestamp_us} us is {-dt_s:.3f} s "
                    "before the previous one: skipped",
                )
                res.skipped = True
                return res
            if dt_s > self.max_gap_s:
                self._warn(res, f"no sweep for {dt_s:.2f} s before {frame.token}: filter and history reset")
                self.reset()
        if sweep is None:
            tick = time.perf_counter()
            try:
                sweep = frame.load_lidar()
            except (DatasetError, OSError, ValueError) as exc:
                self._warn(res, f"sweep {frame.token} unreadable, skipped: {str(exc).splitlines()[0]}")
                res.skipped = True
                return res
            res.timings_ms["read"] = _ms(tick)
        tick = time.perf_counter()
        dogm = self.filter.process(frame, sweep)
        res.timings_ms["dogm"] = _ms(tick)
        res.dogm, res.reset = dogm, bool(dogm.reset)
        self.last_timestamp_us = res.timestamp_us
        if dogm.reset:
            self.history.clear()  # a window never spans a filter reset
        if frame.is_keyframe:
            self._keyframe(frame, dogm, res)
        res.timings_ms["total"] = _ms(start)
        if res.forecast is not None:
            res.timings_ms["end_to_end"] = res.timings_ms["total"]
        self.latency.add(res.timings_ms)
        return res

    def _keyframe(self, frame: Frame, dogm: Dogm, res: StepResult) -> None:
        tick = time.perf_counter()
        S = None
        lacking = missing_cameras(frame, self.lss_cfg.cameras)
        if lacking:
            self._warn(res, f"keyframe {frame.token}: no camera {', '.join(lacking)}: no S, no forecast")
        else:
            try:
                S = s_of_keyframe(self.lss, self.lss_cfg, frame, dogm.P, self.cfg.grid, self.device)
            except (DatasetError, FloatingPointError) as exc:
                self._warn(res, f"{str(exc).splitlines()[0]}: no S, no forecast")
        res.timings_ms["lss"] = _ms(tick)
        self.history.push(res.timestamp_us, frame.global_from_ego, dogm.P, dogm.V, S)
        if S is None:
            return
        slots = [self.history.find(res.timestamp_us + int(round(dt * 1e6))) for dt in PAST_S]
        if any(k is None or not self.history.valid[k] for k in slots):
            return  # warming up (the first second), or after a reset or a keyframe without S
        tick = time.perf_counter()
        h = self.history
        t_from_global = geometry.invert(frame.global_from_ego)
        for slot, k in enumerate(slots):
            part = KeyframePart(1.0, h.P[k], h.V[k], t_from_global @ h.pose[k], h.S[k])
            self.inputs[slot], _ = frame_input([part], self.cfg.grid, self.lss_cfg.bev_grid, self.grid)
        stored = torch.from_numpy(self.inputs.astype(np.float16).astype(np.float32))
        self._stored[0].copy_(stored)
        res.timings_ms["assembly"] = _ms(tick)
        tick = time.perf_counter()
        with torch.no_grad():
            out = self.model({"inputs": self._stored})
        outputs = {k: out[k][0].float().cpu().numpy() for k in OUTPUT_KEYS if k in out}
        res.timings_ms["predictor"] = _ms(tick)
        res.timings_ms["forecast"] = (
            res.timings_ms["lss"] + res.timings_ms["assembly"] + res.timings_ms["predictor"]
        )
        res.forecast = Forecast(
            res.timestamp_us, frame.token, np.array(frame.global_from_ego), self.inputs.copy(), outputs
        )

    @staticmethod
    def _warn(res: StepResult, message: str) -> None:
        log.warning("online: %s", message)
        res.events.append(message)


def _ms(since: float) -> float:
    return (time.perf_counter() - since) * 1e3

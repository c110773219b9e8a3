"""A scene's windows of keyframes -> its training samples in ego(t)'s frame (the shards stage's labels).

A sample at keyframe t takes the past frames t-1.0, t-0.5, t and the futures t+0.5 ... t+2.5 s
of the same scene, at exact 0.5 s steps (:func:`windows`): a keyframe at the offset (within
``exact_s``), else the two keyframes around it, at most ``max_gap_s`` apart, interpolated (5 Hz
logs such as Woven Planet's: every other offset lies halfway between two keyframes), else the
nearest keyframe within ``tolerance_s`` (sparse 2 Hz logs with jitter). An interpolated frame's
boxes are interpolated per instance (centre and velocity linearly, rotation by slerp); its grids
are the two keyframes' grids, each brought into ego(t)'s frame, mixed with the same weight
(velocities weighted by occupied mass). A 5 Hz log of N keyframes gives N - 18 windows (t from
keyframe 5 to keyframe N - 14: t + 2.5 s needs the keyframe at t + 2.6 s).

A window never spans a reset of the DOGM filter (a pose or time jump: ``resets_us`` in the
frames scene.json): its inputs would mix two filter histories and its frames two localisations.
Such windows are skipped and counted (scene attribute ``windows_skipped_at_resets``).

Every grid is brought into ego(t)'s frame and the 60 m crop (:mod:`pipeline.labels.allocentric`);
ground truth is rasterised in that frame directly (:mod:`pipeline.labels.ground_truth`).

The S channel (vehicle probability) of each past frame is the LSS output (``dogmflow infer-lss``:
``lss_<k>.npz`` on its own BEV grid, resampled here into ego(t)'s sample grid) when the frames
scene has it complete; otherwise, or when asked (``s_source="gt"``), the ground-truth vehicle
raster. ``s_source`` in the store's config says which (:func:`datasets.frames_store.describe_s_source`).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, replace

import numpy as np
from pyquaternion import Quaternion

from dogmflow.datasets import geometry
from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.frames_store import (
    SCENE_JSON,
    load_frames_scene,
    load_keyframe_grids,
    load_lss_s,
    lss_scene_status,
    scene_dir,
)
from dogmflow.datasets.grid import SAMPLE_GRID, GridSpec
from dogmflow.datasets.half import to_float32
from dogmflow.datasets.records import Box
from dogmflow.datasets.shards import FUTURE_S, N_PAST, PAST_S, array_specs
from dogmflow.dogm_filter.config import DogmConfig

from .ground_truth import (
    AgentRasters,
    backward_flow,
    correct_dogm,
    ego_footprint,
    flow_defined,
    rasterise_agents,
)
from .network_input import KeyframePart, crop_probabilities, frame_input, mix

log = logging.getLogger(__name__)
S_SOURCES = ("auto", "lss", "gt")


@dataclass(frozen=True)
class FrameRef:
    """Where one frame of a window comes from: keyframe ``a`` (``w = 0``), or ``(1 - w) * a + w * b``
    between keyframes ``a`` and ``b = a + 1``."""

    a: int
    b: int
    w: float = 0.0

    @property
    def keyframes(self) -> tuple[int, ...]:
        return (self.a,) if self.w == 0 else (self.a, self.b)


def _frame_at(ts: np.ndarray, target: float, exact_s: float, max_gap_s: float, tolerance_s: float):
    """The :class:`FrameRef` of time ``target`` (us) among the keyframe times ``ts``, or None."""
    j = int(np.argmin(np.abs(ts - target)))
    if abs(ts[j] - target) <= exact_s * 1e6:
        return FrameRef(j, j)
    a = int(np.searchsorted(ts, target, side="right")) - 1
    if 0 <= a < len(ts) - 1 and ts[a + 1] - ts[a] <= max_gap_s * 1e6:
        return FrameRef(a, a + 1, float((target - ts[a]) / (ts[a + 1] - ts[a])))
    # a sparse log (2 Hz with jitter): the nearest keyframe will do; a dense one (5 Hz) must interpolate
    spacing = np.diff(ts[max(j - 1, 0) : j + 2]).min() if len(ts) > 1 else np.inf
    if abs(ts[j] - target) <= tolerance_s * 1e6 and spacing > max_gap_s * 1e6:
        return FrameRef(j, j)
    return None


def plan_windows(
    timestamps_us: list[int],
    resets_us: list[int] = (),
    exact_s: float = 0.025,
    max_gap_s: float = 0.3,
    tolerance_s: float = 0.1,
) -> tuple[list[list[FrameRef]], int]:
    """The frames [t-1.0, t-0.5, t, t+0.5, ..., t+2.5] of every complete window at a keyframe t,
    and how many complete windows were left out because a filter reset lies inside them.

    :param timestamps_us: keyframe times, increasing (us).
    :param resets_us: times of the sweeps at which the DOGM filter restarted (us); a window whose
        first keyframe is before a reset and whose last keyframe is at or after it is skipped.
    """
    ts = np.asarray(timestamps_us, dtype=np.int64)
    resets = np.asarray(sorted(resets_us), dtype=np.int64)
    out, skipped = [], 0
    for t in ts:
        refs = [
            _frame_at(ts, t + offset * 1e6, exact_s, max_gap_s, tolerance_s) for offset in PAST_S + FUTURE_S
        ]
        if any(r is None for r in refs):
            continue
        first, last = ts[min(r.a for r in refs)], ts[max(r.b for r in refs)]
        if np.any((resets > first) & (resets <= last)):
            skipped += 1
            continue
        out.append(refs)
    return out, skipped


def windows(timestamps_us: list[int], resets_us: list[int] = (), **kw) -> list[list[FrameRef]]:
    """The frames of every complete window that spans no filter reset (see :func:`plan_windows`)."""
    return plan_windows(timestamps_us, resets_us, **kw)[0]


def scene_resets(doc: dict) -> list[int]:
    """Reset times (us) of a frames ``scene.json``: ``resets_us`` (every sweep), or in a frames
    store written before it was recorded, the keyframes flagged ``reset``."""
    if "resets_us" in doc:
        return [int(r) for r in doc["resets_us"]]
    return [int(kf["timestamp_us"]) for kf in doc["keyframes"] if kf.get("reset")]


def expected_samples(frames_dir: str, scene: str) -> int:
    """How many samples :func:`build_scene_samples` makes of a complete frames scene (the manifest)."""
    with open(os.path.join(scene_dir(frames_dir, scene), SCENE_JSON)) as f:
        doc = json.load(f)
    return len(windows([kf["timestamp_us"] for kf in doc["keyframes"]], scene_resets(doc)))


def s_source_config(described: str | dict, s_source: str) -> str | dict:
    """The ``s_source`` a store records, for the S source asked for (``dogmflow shards --s-source``).

    :param described: what the frames store offers (:func:`datasets.frames_store.describe_s_source`),
        which is what ``"auto"`` takes.
    :raises DatasetError: ``"lss"`` when some scene has no complete LSS output (named).
    """
    if s_source not in S_SOURCES:
        raise ValueError(f"s_source must be one of {', '.join(S_SOURCES)}, got {s_source!r}")
    if s_source == "gt":
        return "ground-truth vehicle raster (--s-source gt)"
    if s_source == "lss" and not (isinstance(described, dict) and described.get("source") == "lss"):
        lacking = described.get("ground_truth_scenes", []) if isinstance(described, dict) else ["every scene"]
        raise DatasetError(
            "--s-source lss, but these scenes have no complete LSS output (run dogmflow infer-lss): "
            + ", ".join(lacking[:5])
            + (" ..." if len(lacking) > 5 else "")
        )
    return described


def _lerp_pose(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """<np.float64: 4, 4> planar pose between ``a`` and ``b`` (translation linear, yaw on the short arc)."""
    ya, yb = geometry.yaw_from_transform(a), geometry.yaw_from_transform(b)
    yaw = ya + w * float(np.angle(np.exp(1j * (yb - ya))))
    out = geometry.transform_from_yaw(yaw, (1 - w) * a[:3, 3] + w * b[:3, 3])
    return out


def interpolate_boxes(before: list[Box], after: list[Box], w: float) -> list[Box]:
    """Boxes at ``(1 - w)`` of the way from ``before`` to ``after``: an instance in both gets its
    centre and velocity interpolated linearly and its rotation by slerp; one in only one of them
    is taken as it is (it enters or leaves the log between the two keyframes)."""
    later = {b.instance_token: b for b in after}
    out = []
    for box in before:
        nxt = later.pop(box.instance_token, None)
        if nxt is None:
            out.append(box)
            continue
        q = Quaternion.slerp(Quaternion(box.rotation), Quaternion(nxt.rotation), amount=w)
        out.append(
            replace(
                box,
                center=(1 - w) * box.center + w * nxt.center,
                rotation=np.asarray(q.elements),
                velocity=(1 - w) * box.velocity + w * nxt.velocity,
            )
        )
    return out + list(later.values())


def build_scene_samples(
    frames_dir: str,
    scene: str,
    flow_mode: str = "centroid",
    grid: GridSpec = SAMPLE_GRID,
    s_source: str = "auto",
    report: dict | None = None,
) -> dict[str, np.ndarray]:
    """All samples of one frames scene, as the arrays of :func:`datasets.shards.array_specs`.

    :param s_source: where the S channel comes from: ``"auto"`` (the LSS output when the scene
        has it complete, else the ground-truth vehicle raster), ``"lss"`` (the LSS output; an
        error without it) or ``"gt"`` (the raster).
    :param report: if given, gets ``windows_skipped_at_resets`` (windows left out at filter resets).
    """
    s_grid = _lss_grid(frames_dir, scene, s_source)
    doc = load_frames_scene(frames_dir, scene)
    frames = _SceneFrames.of(
        doc, _KeyframeGrids(frames_dir, scene, s_grid is not None), grid, s_grid, flow_mode
    )
    picks, skipped = plan_windows([kf["timestamp_us"] for kf in doc["keyframes"]], scene_resets(doc))
    if skipped:
        log.warning("scene %s: %d windows span a DOGM filter reset and are skipped", scene, skipped)
    if report is not None:
        report["windows_skipped_at_resets"] = skipped
    out = {name: np.zeros((len(picks),) + shape, dtype) for name, (shape, dtype) in array_specs(grid).items()}
    for n, refs in enumerate(picks):
        _fill_sample(out, n, refs, frames)
    # Flow lives on vehicle cells only (the schema's invariant): the ego's cleared footprint too.
    out["fut_flow"][np.broadcast_to((out["fut_veh"] == 0)[:, :, None], out["fut_flow"].shape)] = 0
    out["fut_flow_valid"] &= out["fut_veh"]
    return out


def _lss_grid(frames_dir: str, scene: str, s_source: str) -> GridSpec | None:
    """The BEV grid of the scene's LSS output when S is to come from it, else None (the raster).

    :raises FileNotFoundError: ``s_source="lss"`` and the scene has no complete LSS output.
    """
    if s_source not in S_SOURCES:
        raise ValueError(f"s_source must be 'auto', 'lss' or 'gt', got {s_source!r}")
    lss = lss_scene_status(frames_dir, scene) if s_source != "gt" else None
    if s_source == "lss" and lss is None:
        raise FileNotFoundError(f"{frames_dir}/{scene} has no complete LSS output (run dogmflow infer-lss)")
    return GridSpec.from_dict(lss["grid"]) if lss else None


class _KeyframeGrids:
    """P, V (and the LSS S) of a scene's keyframes as float32, each read and converted once: the
    windows move forward, so a keyframe before the current window's first is never read again."""

    def __init__(self, frames_dir: str, scene: str, with_s: bool) -> None:
        self.frames_dir, self.scene, self.with_s = frames_dir, scene, with_s
        self._cache: dict[int, dict[str, np.ndarray | None]] = {}

    def __getitem__(self, k: int) -> dict[str, np.ndarray | None]:
        """``P`` <4, h, w>, ``V`` <2, h, w> (DOGM grid) and ``S`` <h', w'> (LSS grid, or None)."""
        if k not in self._cache:
            raw = load_keyframe_grids(self.frames_dir, self.scene, k, names=("P", "V"))
            grids = {"P": to_float32(raw["P"]), "V": to_float32(raw["V"])}
            grids["S"] = load_lss_s(self.frames_dir, self.scene, k) if self.with_s else None
            self._cache[k] = grids
        return self._cache[k]

    def forget_before(self, first: int) -> None:
        """Drop the keyframes before ``first`` (the window's first keyframe)."""
        for old in [k for k in self._cache if k < first]:
            del self._cache[old]

    def parts(self, ref: FrameRef, t_from: dict[int, np.ndarray]) -> list[KeyframePart]:
        """The keyframes of ``ref`` with their weights, each with its ego(t)_from_k (``t_from``)."""
        shares = [(1.0, ref.a)] if ref.w == 0 else [(1.0 - ref.w, ref.a), (ref.w, ref.b)]
        return [KeyframePart(w, self[k]["P"], self[k]["V"], t_from[k], self[k]["S"]) for w, k in shares]


@dataclass(frozen=True)
class _SceneFrames:
    """What every sample of one frames scene is made from.

    :param ego_body: <np.float64: 3, 4> the ego's footprint corners (ego frame, m; z = 0).
    :param s_grid: the LSS output's grid when S comes from it; None: S is the vehicle raster.
    """

    keyframes: list[dict]
    grids: _KeyframeGrids
    dogm_grid: GridSpec
    ego_body: np.ndarray
    dynamic_speed_mps: float
    grid: GridSpec
    s_grid: GridSpec | None
    flow_mode: str

    @classmethod
    def of(
        cls, doc: dict, grids: _KeyframeGrids, grid: GridSpec, s_grid: GridSpec | None, flow_mode: str
    ) -> _SceneFrames:
        """From a frames ``scene.json`` (``doc``)."""
        dogm_cfg = DogmConfig.from_dict(doc["dogm_config"])
        ego_body = np.vstack([ego_footprint(dogm_cfg), np.zeros((1, 4))])
        return cls(
            doc["keyframes"],
            grids,
            dogm_cfg.grid,
            ego_body,
            doc["dynamic_speed_mps"],
            grid,
            s_grid,
            flow_mode,
        )


def _fill_sample(out: dict[str, np.ndarray], n: int, refs: list[FrameRef], frames: _SceneFrames) -> None:
    """Sample ``n`` of ``out`` from the window ``refs`` (past frames, then futures): every grid
    and raster in ego(t)'s frame, t being the last past frame (always a keyframe)."""
    keyframes, grid = frames.keyframes, frames.grid
    frames.grids.forget_before(min(r.a for r in refs))
    t = keyframes[refs[N_PAST - 1].a]
    t_from_global = geometry.invert(t["global_from_ego"])
    t_from = {k: t_from_global @ keyframes[k]["global_from_ego"] for r in refs for k in r.keyframes}
    previous_boxes = None
    for slot, ref in enumerate(refs):
        ka, kb = keyframes[ref.a], keyframes[ref.b]
        boxes = ka["boxes"] if ref.w == 0 else interpolate_boxes(ka["boxes"], kb["boxes"], ref.w)
        t_from_tau = t_from[ref.a] if ref.w == 0 else _lerp_pose(t_from[ref.a], t_from[ref.b], ref.w)
        ego_here = geometry.transform_points(t_from_tau, frames.ego_body)[:2]
        gt = rasterise_agents(boxes, t_from_global, grid, frames.dynamic_speed_mps, ego_footprints=[ego_here])
        parts = frames.grids.parts(ref, t_from)
        if slot < N_PAST:
            _fill_past(out, n, slot, gt, parts, frames)
        else:
            _fill_future(out, n, slot - N_PAST, gt, parts, frames, boxes, previous_boxes, t_from_global)
        previous_boxes = boxes
    out["meta"][n] = (refs[N_PAST - 1].a, t["timestamp_us"], n)


def _fill_past(
    out: dict[str, np.ndarray],
    n: int,
    slot: int,
    gt: AgentRasters,
    parts: list[KeyframePart],
    frames: _SceneFrames,
) -> None:
    """Past frame ``slot`` of sample ``n``: the network input, and at t the detections."""
    S = None if frames.s_grid is not None else gt.vehicle.astype(np.float32)
    out["inputs"][n, slot], _ = frame_input(parts, frames.dogm_grid, frames.s_grid, frames.grid, S=S)
    if slot == N_PAST - 1:  # D^dyn is agent-agnostic: every moving agent, not only vehicles
        out["det"][n] = np.stack(
            [gt.vehicle, gt.vehicle_dynamic | gt.pedestrian_dynamic | gt.cyclist_dynamic]
        )
        out["det_dyn_class"][n] = np.stack([gt.vehicle_dynamic, gt.pedestrian_dynamic, gt.cyclist_dynamic])


def _fill_future(
    out: dict[str, np.ndarray],
    n: int,
    f: int,
    gt: AgentRasters,
    parts: list[KeyframePart],
    frames: _SceneFrames,
    boxes: list[Box],
    previous_boxes: list[Box],
    t_from_global: np.ndarray,
) -> None:
    """Future step ``f`` of sample ``n``: the agent rasters, the backward flow from the boxes of the
    frame before (``previous_boxes``) and the DOGM target, its occupied mass made dynamic inside
    moving boxes and static inside still ones. ``t_from_global``: <4, 4> ego(t)_from_global."""
    grid = frames.grid
    out["fut_veh"][n, f] = gt.vehicle
    out["fut_veh_dyn"][n, f] = gt.vehicle_dynamic
    out["fut_flow"][n, f] = backward_flow(boxes, previous_boxes, t_from_global, grid, mode=frames.flow_mode)
    out["fut_flow_valid"][n, f] = flow_defined(boxes, previous_boxes, t_from_global, grid)
    moving = (gt.vehicle_dynamic | gt.pedestrian_dynamic | gt.cyclist_dynamic).astype(bool)
    still = ((gt.vehicle | gt.pedestrian | gt.cyclist).astype(bool)) & ~moving
    corrected = correct_dogm(mix(parts, crop_probabilities(parts, frames.dogm_grid, grid)), moving, still)
    out["fut_ogm"][n, f] = np.stack([corrected[3], corrected[1], corrected[2]])
    out["fut_ped"][n, f] = np.stack([gt.pedestrian, gt.pedestrian_dynamic])
    out["fut_cyc"][n, f] = np.stack([gt.cyclist, gt.cyclist_dynamic])

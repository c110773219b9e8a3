"""The sequences stage (``dogmflow shards``): windows of keyframes -> training samples in ego(t)'s frame.

A sample at keyframe t takes the past keyframes t-1.0, t-0.5, t and the futures t+0.5 ... t+2.5 s
of the same scene (the nearest keyframe within ``tolerance_s`` of each offset: nuScenes' 2 Hz
keyframes hit them exactly, Woven Planet's 5 Hz ones to 0.1 s). Every grid is brought into
ego(t)'s frame and the 60 m crop (:mod:`pipeline.allocentric`); ground truth is rasterised in
that frame directly (:mod:`pipeline.ground_truth`).

The S channel (vehicle probability) of each past frame is the LSS output (``dogmflow infer-lss``:
``lss_<k>.npz`` on its own BEV grid, resampled here into ego(t)'s sample grid) when the frames
scene has it complete; otherwise, or when asked (``s_source="gt"``), the ground-truth vehicle
raster. ``s_source`` in the store's config says which (:func:`datasets.frames_store.describe_s_source`).
"""

from __future__ import annotations

import numpy as np

from dogmflow.datasets import geometry
from dogmflow.datasets.frames_store import (
    load_frames_scene,
    load_keyframe_grids,
    load_lss_s,
    lss_scene_status,
)
from dogmflow.datasets.grid import SAMPLE_GRID, GridSpec
from dogmflow.datasets.shards import N_FUTURE, N_PAST, array_specs
from dogmflow.dogm_filter.config import DogmConfig

from .allocentric import resample_probabilities, resample_vectors
from .frames import ego_footprint
from .ground_truth import backward_flow, correct_dogm, rasterise_agents

assert N_FUTURE == 5 and N_PAST == 3  # the windows below are the schema's

PAST_S = (-1.0, -0.5, 0.0)
FUTURE_S = (0.5, 1.0, 1.5, 2.0, 2.5)
UNKNOWN_FILL = (0.0, 0.0, 0.0, 1.0)  # [free, stat, dyn, unk] outside the DOGM grid: unknown


def windows(timestamps_us: list[int], tolerance_s: float = 0.1) -> list[list[int]]:
    """Keyframe indices [t-1.0, t-0.5, t, t+0.5, ..., t+2.5] of every complete window."""
    ts = np.asarray(timestamps_us, dtype=np.int64)
    out = []
    for t in ts:
        picks = []
        for offset in PAST_S + FUTURE_S:
            j = int(np.argmin(np.abs(ts - (t + offset * 1e6))))
            if abs(ts[j] - (t + offset * 1e6)) > tolerance_s * 1e6:
                break
            picks.append(j)
        if len(picks) == len(PAST_S) + len(FUTURE_S):
            out.append(picks)
    return out


def build_scene_samples(
    frames_dir: str,
    scene: str,
    flow_mode: str = "centroid",
    grid: GridSpec = SAMPLE_GRID,
    s_source: str = "auto",
) -> dict[str, np.ndarray]:
    """All samples of one frames scene, as the arrays of :func:`datasets.shards.array_specs`.

    :param s_source: where the S channel comes from: ``"auto"`` (the LSS output when the scene
        has it complete, else the ground-truth vehicle raster), ``"lss"`` (the LSS output; an
        error without it) or ``"gt"`` (the raster).
    """
    if s_source not in ("auto", "lss", "gt"):
        raise ValueError(f"s_source must be 'auto', 'lss' or 'gt', got {s_source!r}")
    lss = lss_scene_status(frames_dir, scene) if s_source != "gt" else None
    if s_source == "lss" and lss is None:
        raise FileNotFoundError(f"{frames_dir}/{scene} has no complete LSS output (run dogmflow infer-lss)")
    s_grid = GridSpec.from_dict(lss["grid"]) if lss else None
    doc = load_frames_scene(frames_dir, scene)
    keyframes = doc["keyframes"]
    dogm_cfg = DogmConfig.from_dict(doc["dogm_config"])
    dogm_grid, ego_body = dogm_cfg.grid, np.vstack([ego_footprint(dogm_cfg), np.zeros((1, 4))])
    dyn_speed = doc["dynamic_speed_mps"]
    specs = array_specs(grid)
    picks = windows([kf["timestamp_us"] for kf in keyframes])
    out = {name: np.zeros((len(picks),) + shape, dtype) for name, (shape, dtype) in specs.items()}
    cache: dict[int, dict[str, np.ndarray]] = {}

    def grids(k: int) -> dict[str, np.ndarray]:
        """P and V of keyframe k as float32, read and converted once per scene."""
        if k not in cache:
            raw = load_keyframe_grids(frames_dir, scene, k, names=("P", "V"))
            cache[k] = {"P": raw["P"].astype(np.float32), "V": raw["V"].astype(np.float32)}
        return cache[k]

    for n, idx in enumerate(picks):
        for old in [k for k in cache if k < idx[0]]:  # windows move forward: older ones are done
            del cache[old]
        t = keyframes[idx[N_PAST - 1]]
        t_from_global = geometry.invert(t["global_from_ego"])
        for slot, k in enumerate(idx):
            kf = keyframes[k]
            t_from_tau = t_from_global @ kf["global_from_ego"]
            ego_here = geometry.transform_points(t_from_tau, ego_body)[:2]
            gt = rasterise_agents(kf["boxes"], t_from_global, grid, dyn_speed, ego_footprints=[ego_here])
            P = resample_probabilities(grids(k)["P"], t_from_tau, dogm_grid, grid, fill=UNKNOWN_FILL)
            if slot < N_PAST:
                V = resample_vectors(grids(k)["V"], t_from_tau, dogm_grid, grid)
                if s_grid is not None:  # the LSS S of keyframe k, from its own grid into ego(t)'s crop
                    S = resample_probabilities(
                        load_lss_s(frames_dir, scene, k)[None], t_from_tau, s_grid, grid, fill=(0.0,)
                    )[0]
                else:
                    S = gt.vehicle.astype(np.float32)
                out["inputs"][n, slot] = np.stack([P[3], P[1], P[2], V[0], V[1], S])
                if slot == N_PAST - 1:  # D^dyn is agent-agnostic: every moving agent, not only vehicles
                    out["det"][n] = np.stack(
                        [gt.vehicle, gt.vehicle_dynamic | gt.pedestrian_dynamic | gt.cyclist_dynamic]
                    )
                continue
            f = slot - N_PAST
            before = keyframes[idx[slot - 1]]
            out["fut_veh"][n, f] = gt.vehicle
            out["fut_flow"][n, f] = backward_flow(
                kf["boxes"], before["boxes"], t_from_global, grid, mode=flow_mode
            )
            moving = (gt.vehicle_dynamic | gt.pedestrian_dynamic | gt.cyclist_dynamic).astype(bool)
            still = ((gt.vehicle | gt.pedestrian | gt.cyclist).astype(bool)) & ~moving
            corrected = correct_dogm(P, moving, still)
            out["fut_ogm"][n, f] = np.stack([corrected[3], corrected[1], corrected[2]])
            out["fut_ped"][n, f] = np.stack([gt.pedestrian, gt.pedestrian_dynamic])
            out["fut_cyc"][n, f] = np.stack([gt.cyclist, gt.cyclist_dynamic])
        out["meta"][n] = (idx[N_PAST - 1], t["timestamp_us"], n)
    # Flow lives on vehicle cells only (the schema's invariant): the ego's cleared footprint too.
    out["fut_flow"][np.broadcast_to((out["fut_veh"] == 0)[:, :, None], out["fut_flow"].shape)] = 0
    return out

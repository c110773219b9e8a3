"""Sample windows: exact 0.5 s steps on 2 Hz and 5 Hz logs, never across a DOGM filter reset, and the
dynamic-vehicle ground truth at t and at every future step (``det_dyn_class``, ``fut_veh_dyn``)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from dogmflow.datasets import geometry
from dogmflow.datasets.categories import AgentClass
from dogmflow.datasets.frames_store import write_npz
from dogmflow.datasets.records import Box
from dogmflow.datasets.shards import FUTURE_S, PAST_S
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.pipeline.labels.windows import (
    build_scene_samples,
    expected_samples,
    interpolate_boxes,
    plan_windows,
    windows,
)

OFFSETS = PAST_S + FUTURE_S


def _time(ref, ts):
    return ts[ref.a] + ref.w * (ts[ref.b] - ts[ref.a])


def test_5hz_keyframes_give_windows_at_exact_half_second_steps():
    """Woven Planet logs: keyframes every 0.2 s. The nearest keyframe within 0.1 s gave offsets
    -1.0, -0.6, 0, 0.4, 1.0, 1.4, 2.0, 2.4 s; now every frame is at t + k * 0.5 s."""
    n = 30
    ts = [1_000_000 + 200_000 * k for k in range(n)]
    picked = windows(ts)
    assert len(picked) == n - 18  # t from keyframe 5 to n - 14: t + 2.5 s needs the one at t + 2.6 s
    for refs in picked:
        t = ts[refs[2].a]
        assert refs[2].w == 0
        for ref, offset in zip(refs, OFFSETS):
            assert _time(ref, ts) == pytest.approx(t + offset * 1e6, abs=1)
        assert [r.w for r in refs] == [0, 0.5, 0, 0.5, 0, 0.5, 0, 0.5]  # halfway between two keyframes
    assert [refs[2].a for refs in picked] == list(range(5, n - 13))


def test_2hz_keyframes_are_taken_as_they_are():
    ts = [500_000 * k + (7_000 if k % 3 == 0 else 0) for k in range(13)]  # a few ms of jitter
    picked = windows(ts)
    assert len(picked) == 6  # 13 keyframes of a 6 s scene: t from keyframe 2 to 7
    assert all(r.w == 0 for refs in picked for r in refs)
    assert [[r.a for r in refs] for refs in picked][0] == list(range(8))


def test_a_gap_in_the_log_ends_the_windows_around_it():
    ts = [500_000 * k for k in range(13) if k != 6]  # keyframe at 3.0 s missing
    assert all(3_000_000 not in [ts[r.a] for r in refs] for refs in windows(ts))
    assert len(windows(ts)) < 6


def test_no_window_spans_a_filter_reset_and_the_skipped_are_counted():
    ts = [500_000 * k for k in range(40)]  # a 20 s nuScenes scene
    reset = ts[20] + 100_000  # a pose jump between keyframes 20 and 21
    picked, skipped = plan_windows(ts, resets_us=[0, reset])  # the first sweep always resets
    assert skipped == 7  # t = 16 .. 22: their first keyframe is before it, their last after
    assert len(picked) + skipped == len(windows(ts)) == 33
    for refs in picked:
        assert not ts[refs[0].a] < reset <= ts[refs[-1].b]


def test_interpolated_boxes_are_halfway():
    def box(x, yaw, token="car"):
        return Box(
            token=token,
            instance_token=token,
            category="vehicle.car",
            agent_class=AgentClass.VEHICLE,
            center=np.array([x, 0.0, 1.0]),
            size_wlh=np.array([2.0, 4.0, 1.5]),
            rotation=np.asarray(geometry.quaternion_from_yaw(yaw)),
            velocity=np.array([10.0, 0.0]),
        )

    mid = interpolate_boxes([box(0.0, 0.0), box(5.0, 0.0, "parked")], [box(2.0, 0.4)], 0.5)
    by_token = {b.instance_token: b for b in mid}
    assert by_token["car"].center[0] == pytest.approx(1.0) and by_token["car"].yaw == pytest.approx(0.2)
    assert by_token["parked"].center[0] == 5.0  # only at one keyframe: as it is


# --- a hand-made frames scene: known boxes, an unknown DOGM -------------------------------------------


def _car_json(token, x, y, speed):
    return {
        "token": f"{token}-{x:.1f}",
        "instance_token": token,
        "category": "vehicle.car",
        "agent_class": AgentClass.VEHICLE.value,
        "center": [x, y, 0.8],
        "size_wlh": [2.0, 4.4, 1.6],
        "rotation": geometry.quaternion_from_yaw(0.0),
        "velocity": [speed, 0.0],
        "num_lidar_pts": 10,
        "attributes": [],
    }


def write_frames_scene(root, name="scene-x", hz=2.0, n=13, appear_at=9, resets_us=None, mover_x0=-15.0):
    """A frames scene: the ego drives +x at 5 m/s; a car at 10 m/s in the next lane (global x
    ``mover_x0`` at 0 s) shows up first at keyframe ``appear_at``; a parked car is there throughout."""
    cfg = DogmConfig(rows=300, cols=300, resolution=0.2)
    folder = os.path.join(root, name)
    os.makedirs(folder)
    P = np.zeros((4, 300, 300), np.float16)
    P[3] = 1.0
    keyframes = []
    for k in range(n):
        t = k / hz
        write_npz(os.path.join(folder, f"kf_{k:03d}.npz"), P=P, V=np.zeros((2, 300, 300), np.float16))
        boxes = [_car_json("parked", 20.0, -6.0, 0.0)]
        if k >= appear_at:
            boxes.append(_car_json("mover", mover_x0 + 10.0 * t, 3.5, 10.0))
        keyframes.append(
            {
                "index": k,
                "timestamp_us": int(round(t * 1e6)),
                "token": f"kf{k}",
                "global_from_ego": geometry.transform_from_yaw(0.0, (5.0 * t, 0.0)).tolist(),
                "reset": k == 0,
                "boxes": boxes,
            }
        )
    doc = {
        "scene": name,
        "dataset": "synthetic",
        "split": "train",
        "dogm_config": cfg.to_dict(),
        "rate_hz": 10.0,
        "dynamic_speed_mps": 0.5,
        "resets_us": [0] if resets_us is None else resets_us,
        "keyframes": keyframes,
    }
    with open(os.path.join(folder, "scene.json"), "w") as f:
        json.dump(doc, f)
    open(os.path.join(folder, "COMPLETE"), "w").close()
    return name


def test_a_vehicle_that_appears_at_tau_is_dynamic_in_fut_veh_dyn(tmp_path):
    """It has no box at tau - 1, so no flow: the old |fut_flow| > 0.25 m mask took it for static."""
    scene = write_frames_scene(str(tmp_path), appear_at=9)
    out = build_scene_samples(str(tmp_path), scene, s_source="gt")
    assert len(out["meta"]) == expected_samples(str(tmp_path), scene) == 6
    n = int(np.flatnonzero(out["meta"][:, 0] == 6)[0])  # t = keyframe 6: the car appears at f = 2
    car = out["fut_veh_dyn"][n, 2].astype(bool)
    assert car.sum() > 50  # 4.4 x 2 m at 0.25 m: about 140 cells
    assert out["fut_veh_dyn"][n, :2].sum() == 0
    assert np.all(out["fut_flow"][n, 2][:, car] == 0)  # first seen: no flow, yet dynamic
    assert np.all(out["fut_veh"][n, 2][car] == 1)
    parked = out["fut_veh"][n, 0].astype(bool)
    assert parked.sum() > 50 and out["fut_veh_dyn"][n, 0][parked].sum() == 0  # parked: static
    # at t, per class: the mover (seen since keyframe 3) in the vehicle channel, the parked car nowhere
    early = build_scene_samples(
        str(tmp_path), write_frames_scene(str(tmp_path), "scene-y", appear_at=3), s_source="gt"
    )
    m = int(np.flatnonzero(early["meta"][:, 0] == 6)[0])
    assert early["det_dyn_class"][m, 0].sum() > 50 and early["det_dyn_class"][m, 1:].sum() == 0
    np.testing.assert_array_equal(early["det_dyn_class"][m, 0], early["det"][m, 1])
    assert early["det"][m, 0].sum() > early["det_dyn_class"][m, 0].sum()  # det_veh has the parked car too


def test_5hz_scene_samples_move_by_exact_half_second_steps(tmp_path):
    """On a 5 Hz log every future step's flow is the motion of 0.5 s (10 m/s: 5 m), not 0.4 / 0.6 s."""
    scene = write_frames_scene(str(tmp_path), hz=5.0, n=30, appear_at=0, mover_x0=-20.0)
    out = build_scene_samples(str(tmp_path), scene, s_source="gt")
    assert len(out["meta"]) == 30 - 18
    for f in range(1, 5):
        moving = out["fut_veh_dyn"][:, f].astype(bool)
        assert moving.any()
        np.testing.assert_allclose(out["fut_flow"][:, f, 0][moving], -5.0, atol=1e-2)
        np.testing.assert_allclose(out["fut_flow"][:, f, 1][moving], 0.0, atol=1e-2)


def test_windows_across_a_recorded_reset_are_left_out_of_the_samples(tmp_path):
    scene = write_frames_scene(str(tmp_path), resets_us=[0, 3_200_000])  # between keyframes 6 and 7
    report = {}
    out = build_scene_samples(str(tmp_path), scene, s_source="gt", report=report)
    assert report["windows_skipped_at_resets"] == 6  # every t of this 13-keyframe scene spans 3.2 s
    assert len(out["meta"]) == 0 == expected_samples(str(tmp_path), scene)


@pytest.mark.slow
def test_a_1km_pose_jump_resets_the_filter_and_no_window_spans_it(small_world, tmp_path):
    """The frames stage records the filter's reset at the jump; the shards skip the windows across."""
    from dataclasses import replace

    from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
    from dogmflow.pipeline.stages.frames import run_frames_scene

    scene = NuScenesAdapter(str(small_world), "v1.0-synthetic").load_scene("scene-0001")
    jump_at = scene.frames[0].timestamp_us + 3_000_000
    shift = geometry.transform_from_yaw(0.0, (1000.0, 0.0))
    frames = tuple(
        replace(fr, global_from_ego=shift @ fr.global_from_ego) if fr.timestamp_us >= jump_at else fr
        for fr in scene.frames
    )
    frames_dir = str(tmp_path / "frames")
    os.makedirs(frames_dir)
    cfg = DogmConfig(rows=200, cols=200, resolution=0.2, n_particles=40000, n_births=4000)
    run_frames_scene(replace(scene, frames=frames), frames_dir, cfg, "synthetic", "train")
    with open(os.path.join(frames_dir, "scene-0001", "scene.json")) as f:
        doc = json.load(f)
    resets = doc["resets_us"]
    assert resets[0] == frames[0].timestamp_us and len(resets) == 2
    assert jump_at <= resets[1] < jump_at + 200_000  # the first sweep at or after the jump
    report = {}
    out = build_scene_samples(frames_dir, "scene-0001", s_source="gt", report=report)
    ts = [kf["timestamp_us"] for kf in doc["keyframes"]]
    assert report["windows_skipped_at_resets"] == 6 - len(out["meta"]) > 0
    for t in out["meta"][:, 1]:  # every window lies wholly on one side of the jump
        assert t + 2_500_000 < resets[1] or t - 1_000_000 >= resets[1]
    assert len(out["meta"]) == expected_samples(frames_dir, "scene-0001") and len(ts) == 13


def test_the_s_source_is_what_was_asked_for(tmp_path):
    """``dogmflow shards --s-source``: gt is recorded as gt; lss refuses scenes without LSS output."""
    from dogmflow.datasets.errors import DatasetError
    from dogmflow.pipeline.cli import build_parser
    from dogmflow.pipeline.labels.windows import s_source_config

    mixed = {"source": "mixed", "lss_scenes": ["a"], "ground_truth_scenes": ["b"], "checkpoints": ["c"]}
    lss = {"source": "lss", "checkpoints": ["c"], "grid": {}}
    assert s_source_config(mixed, "gt").startswith("ground-truth vehicle raster")
    assert s_source_config(mixed, "auto") == mixed and s_source_config(lss, "lss") == lss
    with pytest.raises(DatasetError, match="--s-source lss.*no complete LSS output.*: b"):
        s_source_config(mixed, "lss")
    scene = write_frames_scene(str(tmp_path))  # no LSS output at all
    with pytest.raises(FileNotFoundError, match="no complete LSS output"):
        build_scene_samples(str(tmp_path), scene, s_source="lss")
    args = build_parser().parse_args(["shards", "--frames", "F", "--out", "S", "--s-source", "gt"])
    assert args.s_source == "gt"

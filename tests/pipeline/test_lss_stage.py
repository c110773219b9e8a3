"""The LSS stage end to end on a small frames store built around the real nuScenes keyframe:
train-lss (checkpoint, exact resume), infer-lss (S files, skips what is done), and the sequences
stage taking S from the LSS output (with the right orientation) or from the raster when asked."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from dogmflow.datasets.frames_store import (
    describe_s_source,
    lss_path,
    lss_scene_status,
    write_keyframe,
    write_lss_s,
)
from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.pipeline.cli import main
from dogmflow.pipeline.labels.windows import build_scene_samples

SCENE = "scene-0061"
N_KF = 9  # 0.5 s apart: two complete windows (3 past + 5 future)
DOGM = DogmConfig(rows=200, cols=200, resolution=0.1)  # 20 m: small files
TINY = {
    "encoder": "tiny",
    "image_h": 32,
    "image_w": 64,
    "depth_min_m": 2.0,
    "depth_max_m": 18.0,
    "depth_step_m": 4.0,
    "context_channels": 8,
    "bev_rows": 24,
    "bev_cols": 24,
    "bev_resolution_m": 1.0,
    "bev_channels": 8,
    "test_resize": 0.04,
    "aug_resize": [0.038, 0.042],
    "cache_scale": 0.1,
    "val_every": 2,
    "bev_image_every": 2,
}


@pytest.fixture(scope="module")
def frames(realdata_dir: Path, tmp_path_factory) -> str:
    """A frames store of one scene: the real keyframe repeated at 0.5 s steps, standing still."""
    root = realdata_dir / "nuscenes-scene0061-kf0"
    frame = NuScenesAdapter(root, "v1.0-derived").load_scene(SCENE).frames[0]
    out = tmp_path_factory.mktemp("lss") / "frames"
    (out / SCENE).mkdir(parents=True)
    json.dump(
        {"dataset": "nuscenes", "dataroot": str(root), "version": "v1.0-derived"},
        open(out / "frames_config.json", "w"),
    )
    kfs = [
        {
            "index": k,
            "timestamp_us": frame.timestamp_us + 500_000 * k,
            "token": frame.token,
            "global_from_ego": frame.global_from_ego.tolist(),
            "reset": False,
            "boxes": [],
        }
        for k in range(N_KF)
    ]
    json.dump(
        {
            "scene": SCENE,
            "dataset": "nuscenes",
            "split": "train",
            "dogm_config": DOGM.to_dict(),
            "rate_hz": 10.0,
            "dynamic_speed_mps": 0.5,
            "keyframes": kfs,
        },
        open(out / SCENE / "scene.json", "w"),
    )
    P = np.zeros((4,) + DOGM.grid.shape, np.float16)
    P[3] = 1.0
    vehicle = np.zeros(DOGM.grid.shape, np.uint8)
    vehicle[40:80, 90:110] = 1  # a 4 x 2 m "car" 2-6 m ahead of the ego
    P[1][40:80, 90:110], P[3][40:80, 90:110] = 1.0, 0.0
    for k in range(N_KF):
        write_keyframe(
            str(out / SCENE / f"kf_{k:03d}.npz"),
            {
                "P": P,
                "V": np.zeros((2,) + DOGM.grid.shape, np.float16),
                "vehicle": vehicle,
                "vehicle_dynamic": vehicle * 0,
                "pedestrian": vehicle * 0,
                "pedestrian_dynamic": vehicle * 0,
                "cyclist": vehicle * 0,
                "cyclist_dynamic": vehicle * 0,
                "instance": np.zeros(DOGM.grid.shape, np.int32),
            },
        )
    (out / SCENE / "COMPLETE").write_text("")
    return str(out)


def _train(frames: str, out: Path, steps: int, resume: bool = False, threads: int = 1) -> int:
    cfg = out.parent / "tiny.json"
    cfg.write_text(json.dumps({**TINY, "threads": threads}))
    argv = [
        "train-lss",
        "--frames",
        frames,
        "--out",
        str(out),
        "--config",
        str(cfg),
        "--steps",
        str(steps),
        "--val-split",
        "train",
        "--no-progress",
        "--val-stride",
        "4",
    ]
    return main(argv + (["--resume"] if resume else []))


@pytest.mark.slow
def test_train_resume_infer_and_sequences_take_the_lss_s(frames: str, tmp_path: Path, capsys) -> None:
    # Training: 4 steps straight, or 2 + resume to 4: the same weights (batches and augmentation
    # follow the step).
    assert _train(frames, tmp_path / "straight", 4) == 0
    assert _train(frames, tmp_path / "resumed", 2) == 0
    assert _train(frames, tmp_path / "resumed", 4, resume=True) == 0
    a = load_file(str(tmp_path / "straight/checkpoints/step_0000004/model.safetensors"))
    b = load_file(str(tmp_path / "resumed/checkpoints/step_0000004/model.safetensors"))
    assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)
    state = json.load(open(tmp_path / "resumed/checkpoints/step_0000004/trainer_state.json"))
    assert state["step"] == 4 and [h["step"] for h in state["val_history"]] == [2, 4]
    assert (tmp_path / "resumed/checkpoints/latest").read_text() == "step_0000004"
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(tmp_path / "straight/tb"))

    # Inference writes S for every keyframe; a second run skips the scene.
    assert describe_s_source(frames, [SCENE]).startswith("ground-truth")
    assert main(["infer-lss", str(tmp_path / "straight"), "--frames", frames, "--no-progress"]) == 0
    assert f"{N_KF} keyframes written" in capsys.readouterr().out
    status = lss_scene_status(frames, SCENE)
    assert status["complete"] and GridSpec.from_dict(status["grid"]) == GridSpec(24, 24, 1.0)
    with np.load(lss_path(frames, SCENE, 0)) as z:
        s = z["S"]
    assert (
        s.shape == (24, 24)
        and s.dtype == np.float16
        and np.isfinite(s).all()
        and 0 <= s.min() <= s.max() <= 1
    )
    assert main(["infer-lss", str(tmp_path / "straight"), "--frames", frames, "--no-progress"]) == 0
    assert "0 scenes done, 1 already complete" in capsys.readouterr().out
    assert describe_s_source(frames, [SCENE])["source"] == "lss"

    # Sequences: a known S (one 1 m cell at x = 5.5 m, y = 3.5 m) lands at those metres of the sample grid.
    known = np.zeros((24, 24), np.float16)
    known[6, 8] = 1.0  # cell centre x = (12 - 6 - 0.5) * 1 = 5.5, y = (12 - 8 - 0.5) * 1 = 3.5
    for k in range(N_KF):
        write_lss_s(lss_path(frames, SCENE, k), known)
    lss = build_scene_samples(frames, SCENE, s_source="auto")["inputs"][:, :, 5]
    assert lss.shape == (2, 3, 240, 240)
    sample = GridSpec(240, 240, 0.25)
    # Upsampling 1 m -> 0.25 m is bilinear: the peak sits inside the cell's 4 x 4 block and the
    # mass stays 1 m^2.
    peak = np.unravel_index(np.argmax(lss[0, 0]), (240, 240))
    x, y = sample.metres_from_cell(*peak)
    assert 5.0 < x < 6.0 and 3.0 < y < 4.0, (x, y)
    assert np.allclose(lss.astype(np.float32).sum(axis=(2, 3)) * 0.25**2, 1.0, atol=0.02)
    gt = build_scene_samples(frames, SCENE, s_source="gt")["inputs"][:, :, 5]
    assert gt.max() == 0  # the raster comes from the boxes, and this scene has none

    # Both stages ran on their own thread count and gave the caller's back.
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert _train(frames, tmp_path / "threads", 1, threads=2) == 0
        assert (
            main(
                [
                    "infer-lss",
                    str(tmp_path / "threads"),
                    "--frames",
                    frames,
                    "--rebuild",
                    "--threads",
                    "2",
                    "--no-progress",
                ]
            )
            == 0
        )
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_bad_inputs_fail_clearly(frames: str, tmp_path: Path, realdata_dir: Path, capsys) -> None:
    from dataclasses import replace

    from dogmflow.datasets.errors import DatasetError
    from dogmflow.lss_seg.config import LssConfig
    from dogmflow.lss_seg.data import ImageCache, camera_inputs
    from dogmflow.pipeline.stages.lss import frame_records

    assert main(["infer-lss", str(tmp_path / "nothing"), "--frames", frames]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: no LSS checkpoint at ") and str(tmp_path / "nothing") in err
    assert len(err.strip().splitlines()) == 1
    with pytest.raises(ValueError, match="s_source"):
        build_scene_samples(frames, SCENE, s_source="lidar")
    rec = frame_records(frames)[0][SCENE][0]
    cfg = LssConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in TINY.items()})
    broken = replace(
        rec,
        cameras={
            **rec.cameras,
            "CAM_BACK": replace(rec.cameras["CAM_BACK"], image_path=str(tmp_path / "gone.jpg")),
        },
    )
    with pytest.raises(DatasetError, match=f"{SCENE}.*gone.jpg.*missing"):
        camera_inputs(broken, cfg, ImageCache(0.1), rng=None)
    with pytest.raises(DatasetError, match="no camera"):
        camera_inputs(replace(rec, cameras={}), cfg, ImageCache(0.1), rng=None)


def test_the_best_validation_checkpoint_is_named_and_remembered_across_a_resume(
    frames: str, tmp_path: Path, monkeypatch
) -> None:
    """An LSS that overfits: val IoU 0.5 at step 2, 0.2 at step 4. The summary keeps the last
    checkpoint and names the step-2 one as the best (the one `dogmflow run` infers S with)."""
    import dogmflow.lss_seg.train as lss_train
    from dogmflow.lss_seg.config import LssConfig
    from dogmflow.pipeline.stages.lss import run_lss_train

    ious = iter([0.5, 0.2])
    monkeypatch.setattr(lss_train, "evaluate", lambda model, ds, cfg: {"iou": next(ious), "loss": 1.0})
    cfg = LssConfig.from_dict({**TINY, "steps": 4, "val_every": 2})
    summary = run_lss_train(frames, str(tmp_path / "lss"), cfg, val_split="train", progress=False).summary
    assert summary["checkpoint"].endswith("step_0000004")
    assert summary["best_checkpoint"].endswith("step_0000002") and summary["best_iou"] == 0.5
    assert os.path.isdir(summary["best_checkpoint"])
    # a resumed run remembers which checkpoint was the best
    more = LssConfig.from_dict({**TINY, "steps": 6, "val_every": 2})
    ious = iter([0.1])
    again = run_lss_train(frames, str(tmp_path / "lss"), more, resume=True, val_split="train", progress=False)
    assert again.summary["best_checkpoint"] == summary["best_checkpoint"]

"""Online mode (pipeline.online): the online inputs and forecast equal the offline pipeline's,
memory stays flat, and bad input (a sweep out of order, a 1 s gap, a missing camera, no cameras at
all) is a warning and a skip or reset, never a crash.

The offline reference is built on one synthetic 12 s scene with the tiny configs and a few
training steps (the point is equality, not quality). Its frames store and S files hold the
filter's and the LSS's float32 arrays (the stages' own float16 casts are bypassed by wrapping
their writers), so that the shards stage's float32 inputs, taken before the store's float16
rounding (``array_specs`` widened), can be compared with the online ones to 1e-5. The forecast
is compared with ``dogmflow predict`` on the float16 store: the online loop rounds its input to
float16 as the store does, so the two are compared on samples whose rounded inputs are the same
bits (elsewhere an element may round to the neighbouring float16).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path

import numpy as np
import pytest

WINDOW_KEYS = ("P", "V")
SCENE_S = 12.0  # 121 sweeps at 10 Hz, 25 keyframes at 2 Hz: 18 samples of 3 past and 5 future


def _float32_frames(monkeypatch) -> None:
    """The frames stage writes the filter's float32 P and V instead of its float16 copies."""
    from dogmflow.pipeline.stages import frames as frames_mod

    last = {}

    class Remembering(frames_mod.DogmFilter):
        def process(self, frame, sweep=None):
            last["dogm"] = super().process(frame, sweep)
            return last["dogm"]

    real_save = frames_mod.write_keyframe

    def save(path, arrays):  # P and V in float32, as the filter made them
        real_save(path, {**arrays, "P": last["dogm"].P, "V": last["dogm"].V})

    monkeypatch.setattr(frames_mod, "DogmFilter", Remembering)
    monkeypatch.setattr(frames_mod, "write_keyframe", save)


def _float32_lss(monkeypatch) -> None:
    """infer-lss writes the network's float32 S instead of its float16 copy."""
    import dogmflow.datasets.frames_store as frames_store
    import dogmflow.lss_seg.infer as infer_mod

    last = {}
    real_predict, real_save = infer_mod.predict_keyframe, frames_store.write_lss_s

    def predict(model, record, cache):
        last["S"] = real_predict(model, record, cache)
        return last["S"]

    def save(path, s):
        real_save(path, last["S"])

    monkeypatch.setattr(infer_mod, "predict_keyframe", predict)
    monkeypatch.setattr(frames_store, "write_lss_s", save)


def build_offline(world: str, version: str, out: Path, monkeypatch) -> dict:
    """The offline pipeline on ``world`` (train split only) with the tiny configs, into ``out``."""
    import torch

    from dogmflow.pipeline.run_config import RunConfig
    from dogmflow.pipeline.stages.frames import run_frames
    from dogmflow.pipeline.stages.lss import run_lss_infer, run_lss_train
    from dogmflow.pipeline.stages.shards import run_shards
    from dogmflow.pipeline.stages.train import run_train

    torch.manual_seed(0)
    cfg = RunConfig.load("tiny")
    frames, store = str(out / "frames"), str(out / "store.zarr")
    with monkeypatch.context() as m:
        _float32_frames(m)
        _float32_lss(m)
        assert run_frames("nuscenes", world, version, frames, cfg.dogm, workers=1).ok
        run_lss_train(frames, str(out / "lss"), cfg.lss, val_split="train", progress=False)
        assert run_lss_infer(str(out / "lss"), frames, threads=2, progress=False).ok
    assert run_shards(frames, store, workers=1, s_source="lss").ok
    net = cfg.networks["dogmflow"]
    net = dataclasses.replace(net, train=dataclasses.replace(net.train, val_every_epoch=False))
    trained = run_train(net, store, str(out / "model"), progress=False)
    return {
        "world": world,
        "version": version,
        "frames": frames,
        "store": store,
        "lss": str(out / "lss"),
        "model": str(out / "model"),
        "checkpoint": trained.summary["checkpoint"],
        "dogm": cfg.dogm,
    }


@pytest.fixture(scope="module")
def offline(tmp_path_factory):
    from dogmflow.datasets.synthetic import SynthConfig, generate_world

    base = tmp_path_factory.mktemp("online")
    synth = SynthConfig.small(scene_duration_s=SCENE_S)
    generate_world(str(base / "world"), n_scenes=1, seed=3, cfg=synth, workers=1)
    with pytest.MonkeyPatch.context() as mp:
        return build_offline(str(base / "world"), synth.version, base, mp)


def _scene(offline):
    from dogmflow.datasets.open import open_adapter

    adapter = open_adapter("nuscenes", offline["world"], offline["version"])
    return adapter.load_scene(adapter.scene_names("train")[0])


def _forecaster(offline):
    from dogmflow.pipeline.online import OnlineForecaster

    return OnlineForecaster(offline["dogm"], offline["lss"], offline["model"], device="cpu")


@pytest.mark.slow
def test_online_inputs_and_forecast_equal_the_offline_pipeline(offline, tmp_path, monkeypatch) -> None:
    import dogmflow.pipeline.labels.windows as seq
    from dogmflow.datasets.shards import ShardDataset, array_specs
    from dogmflow.pipeline.stages.evaluate import run_predict

    scene = _scene(offline)
    online = {}
    fc = _forecaster(offline)
    for frame in scene.at_rate(10.0).frames:
        res = fc.step(frame)
        assert not res.events, res.events
        if res.forecast is not None:
            online[res.timestamp_us] = res.forecast
    # the shards stage's float32 inputs, before the store's float16 rounding
    wide = {**array_specs(), "inputs": (array_specs()["inputs"][0], "float32")}
    monkeypatch.setattr(seq, "array_specs", lambda grid=None: wide)
    offline_samples = seq.build_scene_samples(offline["frames"], scene.name, s_source="lss")
    times = offline_samples["meta"][:, 1]
    assert len(times) >= 15 and set(times) <= set(online)  # every offline sample has its online twin
    worst = max(float(np.abs(online[t].inputs - x).max()) for t, x in zip(times, offline_samples["inputs"]))
    assert worst <= 1e-5, f"online inputs differ from the shards stage's by {worst}"
    assert np.abs(offline_samples["inputs"][:, :, 5]).max() > 0  # S is there (from the LSS)
    # The online loop rounds its input to float16 as the store does. An input within 1e-5 of the
    # offline one can round to the neighbouring float16 (seen: 1 element of 259 200 in some samples),
    # so the stored input equals the online one bit for bit or differs there by one float16 step.
    # Which elements do depends on torch: the LSS's S differs in its last float32 bits between the
    # online batch of one and the stages' batches, more so with one thread (as under xdist).
    stored = ShardDataset(offline["store"], "train")
    n_off = []
    for i, t in enumerate(times):
        want = stored[i]["inputs"].numpy()
        got16 = online[t].inputs.astype(np.float16).astype(np.float32)
        off = want != got16
        step = np.abs(np.spacing(want.astype(np.float16))).astype(np.float32)
        assert off.sum() <= 10 and np.all(np.abs(want - got16)[off] <= step[off]), f"sample {i}"
        n_off.append(int(off.sum()))
    # The forecast against dogmflow predict on the stored sample, at the three samples whose
    # inputs differ least: where they are bit-identical the forecast is too (to 1e-5; measured:
    # exactly); where a few elements differ by one float16 step, to 1e-3 (measured: 3.2e-4).
    for i in sorted(range(len(times)), key=lambda i: (n_off[i], i))[:3]:
        out = tmp_path / f"predict{i}"
        written = run_predict(
            offline["model"], offline["store"], str(out), split="train", scene=scene.name, index=i
        )
        with np.load(written[0]) as z:
            pred = {k: z[k] for k in z.files}
        got = online[times[i]].outputs
        assert set(pred) <= set(got)
        for key, want in pred.items():
            diff = float(np.abs(got[key] - want).max())
            bound = 1e-5 if n_off[i] == 0 else 1e-3
            assert diff <= bound, f"sample {i} ({n_off[i]} inputs off): online {key} differs by {diff}"


@pytest.mark.slow
def test_bad_input_is_a_warning_and_a_skip_or_reset(offline, caplog) -> None:
    from dogmflow.datasets.records import Camera

    frames = list(_scene(offline).at_rate(10.0).frames)
    fc = _forecaster(offline)
    keyframes = [i for i, f in enumerate(frames) if f.is_keyframe]
    broken_kf = keyframes[4]  # 2.0 s: a camera image that is not on disk
    name = next(iter(frames[broken_kf].cameras))
    cam = frames[broken_kf].cameras[name]
    bad_cam = dataclasses.replace(cam, image_path=cam.image_path + ".missing")
    assert isinstance(bad_cam, Camera)
    frames[broken_kf] = dataclasses.replace(
        frames[broken_kf], cameras={**frames[broken_kf].cameras, name: bad_cam}
    )
    no_cam_kf = keyframes[9]  # 4.5 s: a keyframe without one camera's record
    frames[no_cam_kf] = dataclasses.replace(
        frames[no_cam_kf], cameras={k: v for k, v in frames[no_cam_kf].cameras.items() if k != name}
    )
    out_of_order = 55  # sweep 55 comes again after sweep 56
    gap = range(70, 80)  # 1 s of sweeps missing (7.0-7.9 s)
    order = [i for i in range(len(frames)) if i not in gap]
    order.insert(order.index(out_of_order + 1) + 1, out_of_order)
    results = []
    with caplog.at_level(logging.WARNING, logger="dogmflow.pipeline.online.forecaster"):
        for i in order:
            results.append((i, fc.step(frames[i])))
    by_index = {}
    for i, res in results:
        by_index.setdefault(i, []).append(res)
    forecast_times = [r.timestamp_us for _, r in results if r.forecast is not None]

    # the missing image: a warning, no S, so no forecast at that keyframe nor the next two
    assert any("camera image" in e for e in by_index[broken_kf][0].events)
    assert by_index[broken_kf][0].forecast is None
    assert by_index[keyframes[5]][0].forecast is None and by_index[keyframes[6]][0].forecast is None
    assert by_index[keyframes[7]][0].forecast is not None  # three good keyframes again
    # the missing camera record
    assert any(f"no camera {name}" in e for e in by_index[no_cam_kf][0].events)
    assert by_index[no_cam_kf][0].forecast is None
    # out of order: skipped, the filter state kept (no reset)
    second = by_index[out_of_order][1]
    assert second.skipped and "before the previous one" in second.events[0]
    assert not by_index[out_of_order + 2][0].reset
    # the gap: a reset, then the history warms up again (1 s) before the next forecast
    after = by_index[gap.stop][0]
    assert after.reset and any("no sweep for 1.1" in e for e in after.events)
    first_after = min(t for t in forecast_times if t > frames[gap.stop].timestamp_us)
    assert (first_after - frames[gap.stop].timestamp_us) * 1e-6 >= 1.0 - 0.05
    assert forecast_times[-1] >= frames[-1].timestamp_us - 600_000  # the loop ran to the end
    assert len(caplog.records) >= 4


@pytest.mark.slow
def test_online_command_writes_panels_gif_and_latency_and_its_memory_stays_flat(offline, tmp_path) -> None:
    """``dogmflow online`` in a fresh process over the 12 s scene. Its peak RSS after 5 s of the log
    equals that at the end within 5 % (this test process's peak is the fixture's training): the
    buffers are allocated once and latency is kept in fixed histograms; by 5 s the loop has made
    its first forecasts, so every allocation has happened once. A forecast's copy of the input kept
    per step would add 4 MB each (> 5 %)."""
    import subprocess
    import sys

    from PIL import Image

    out = tmp_path / "online"
    argv = ["online", "--dataroot", offline["world"], "--version", offline["version"]]
    argv += ["--scene", _scene(offline).name, "--lss", offline["lss"], "--model", offline["model"]]
    argv += ["--out", str(out), "--config", "tiny"]
    done = subprocess.run(
        [sys.executable, "-m", "dogmflow.pipeline.cli", *argv], capture_output=True, text=True, check=True
    )
    assert "GIF" in done.stdout
    doc = json.loads((out / "latency.json").read_text())
    stages = doc["stages_ms"]
    assert doc["sweeps"] == stages["total"]["n"] == stages["dogm"]["n"] >= 120
    assert doc["forecasts"] == stages["predictor"]["n"] == stages["forecast"]["n"] >= 20
    assert stages["lss"]["n"] == 25  # every keyframe, 2 Hz over 12 s
    for name in ("dogm", "lss", "assembly", "predictor", "forecast", "total"):
        s = stages[name]
        assert 0 < s["p50_ms"] <= s["p90_ms"] <= s["max_ms"] and 0 <= s["misses_10hz"] <= s["n"], name
    panels = sorted((out / "panels").glob("*.png"))
    assert len(panels) == doc["forecasts"] == doc["panels"]
    with Image.open(doc["gif"]) as gif:
        assert gif.n_frames == len(panels)
    peaks = doc["peak_rss_mb_by_log_s"]
    assert {"5", "10", "end"} <= set(peaks)  # the whole 12 s scene was replayed
    assert peaks["end"] <= 1.05 * peaks["5"], (
        f"peak RSS grew from {peaks['5']:.0f} MB to {peaks['end']:.0f} MB"
    )


@pytest.mark.slow
def test_a_log_without_cameras_stops_at_once_with_one_line(tmp_path, capsys) -> None:
    """``dogmflow online`` on a log without cameras: one ``error:`` line, exit 2, no output folder."""
    from dogmflow.datasets.synthetic import SynthConfig, generate_world
    from dogmflow.pipeline.cli import main

    synth = SynthConfig.small(scene_duration_s=1.0, cameras=False, n_azimuth=90)
    generate_world(str(tmp_path / "world"), n_scenes=1, seed=1, cfg=synth, workers=1)
    capsys.readouterr()  # the generator's progress bar
    out = tmp_path / "out"
    lss = model = str(tmp_path / "no-such-run")  # the check comes first: no run is even opened
    code = main(
        [
            "online",
            "--dataroot",
            str(tmp_path / "world"),
            "--version",
            synth.version,
            "--scene",
            "scene-0001",
            "--lss",
            lss,
            "--model",
            model,
            "--out",
            str(out),
            "--config",
            "tiny",
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and "no camera images" in err[0] and "scene-0001" in err[0], err
    assert not out.exists()


def test_latency_histogram_percentiles_and_fixed_size() -> None:
    """p50 / p90 within the 0.5 % bin width of the exact nearest-rank percentiles; max exact;
    misses counted over 100 ms; the counts never grow."""
    from dogmflow.pipeline.online.latency import LatencyLog, StageClock

    x = np.random.default_rng(0).lognormal(3.0, 1.0, 2001)
    clock = StageClock()
    size = clock.counts.nbytes
    for v in x:
        clock.add(float(v))
    for q in (50, 90):
        exact = float(np.percentile(x, q, method="inverted_cdf"))
        assert exact <= clock.percentile(q) <= exact * 1.005 + 0.05
    assert clock.max_ms == float(x.max()) and clock.summary()["misses_10hz"] == int((x > 100).sum())
    assert clock.counts.nbytes == size
    log = LatencyLog()
    log.add({"dogm": 5.0, "total": 250.0})
    report = log.report()
    assert set(report) == {"dogm", "total"} and report["total"]["misses_10hz"] == 1
    assert report["dogm"]["p50_ms"] == 5.0


def test_realtime_paces_the_sweeps_and_counts_the_late_ones(monkeypatch) -> None:
    """``--realtime`` on a fake clock (no wall-clock assertion): sweeps every 100 ms, each step
    taking 20 ms but the third 150 ms. The replay sleeps until each sweep is due, and exactly the
    third sweep is not done before the next one arrives (50 ms late)."""
    from types import SimpleNamespace

    from dogmflow.pipeline.online import replay as replay_module
    from dogmflow.pipeline.online.forecaster import StepResult

    clock = {"now": 0.0, "slept": 0.0}

    def sleep(seconds: float) -> None:
        clock["now"] += seconds
        clock["slept"] += seconds

    monkeypatch.setattr(replay_module.time, "perf_counter", lambda: clock["now"])
    monkeypatch.setattr(replay_module.time, "sleep", sleep)
    durations_s = [0.02, 0.02, 0.15, 0.02, 0.02, 0.02]
    frames = [SimpleNamespace(timestamp_us=100_000 * i, is_keyframe=False) for i in range(len(durations_s))]

    class FakeForecaster:
        latency = SimpleNamespace(report=lambda: {})

        def step(self, frame, sweep=None):
            clock["now"] += durations_s[frames.index(frame)]
            return StepResult(timestamp_us=frame.timestamp_us, is_keyframe=False)

    report = replay_module.replay(FakeForecaster(), frames, realtime=True)
    assert report.sweeps == 6 and report.deadline_misses == 1
    assert report.max_lag_ms == pytest.approx(50.0, abs=1e-6)
    # paced: sweeps 1, 2 and 5 waited 80 ms each and sweep 4 waited 30 ms (sweep 3 started late)
    assert clock["slept"] == pytest.approx(0.08 * 3 + 0.03, abs=1e-9)
    assert replay_module.replay(FakeForecaster(), frames, realtime=False).deadline_misses is None


@pytest.mark.slow
def test_online_warns_when_its_dogm_settings_are_not_the_networks(offline, caplog) -> None:
    import dataclasses

    from dogmflow.pipeline.cli.online import warn_if_other_dogm

    with caplog.at_level("WARNING"):
        assert warn_if_other_dogm(offline["model"], offline["dogm"]) == []
        assert "differ" not in caplog.text
        other = dataclasses.replace(offline["dogm"], n_particles=offline["dogm"].n_particles + 1)
        assert warn_if_other_dogm(offline["model"], other) == ["n_particles"]
    assert "the DOGM settings differ from those the network was trained on" in caplog.text


@pytest.mark.slow
def test_a_sweep_out_of_order_is_left_out_of_an_online_replay_with_a_warning(
    offline, tmp_path, caplog
) -> None:
    """The stages refuse such a scene (their windows need time order); online replay, as a live
    stream would, leaves the sweep out and goes on."""
    import shutil

    from dogmflow.datasets.errors import DatasetError
    from dogmflow.datasets.open import open_adapter

    world = tmp_path / "world"
    shutil.copytree(os.path.join(offline["world"], offline["version"]), world / offline["version"])
    for name in ("samples", "sweeps", "maps"):
        os.symlink(os.path.join(offline["world"], name), world / name)
    path = world / offline["version"] / "sample_data.json"
    records = json.loads(path.read_text())
    lidar = sorted((r for r in records if "LIDAR_TOP" in r["filename"]), key=lambda r: r["timestamp"])
    lidar[7]["timestamp"] = lidar[6]["timestamp"]  # a repeated timestamp
    path.write_text(json.dumps(records))
    adapter = open_adapter("nuscenes", str(world), offline["version"])
    name = adapter.scene_names("train")[0]
    with pytest.raises(DatasetError, match="LiDAR sweeps not strictly increasing in time"):
        adapter.load_scene(name)
    with caplog.at_level("WARNING"):
        scene = adapter.load_scene(name, out_of_order="skip")
    assert len(scene.frames) == len(_scene(offline).frames) - 1
    assert f"{lidar[7]['token']} is left out" in caplog.text

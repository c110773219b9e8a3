"""``dogmflow demo``: the whole pipeline on the built-in synthetic world, end to end.

The demo writes the synthetic world (a nuScenes-format dataroot with exact truth), loads it back
with the official nuscenes-devkit, summarises it and draws overviews through dogmflow's adapter,
and then runs exactly what a user runs on their own data: :func:`pipeline.orchestrate.run_pipeline`
(``dogmflow run``) with ``configs/demo.json`` (``--small``: ``configs/tiny.json``), plus a DOGM GIF
of one scene's keyframes. Every step reuses what a previous run completed (the world if its seed
and config match, complete frames/shard scenes, finished trainings), so a second run only redoes
what is missing.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import time

from dogmflow.datasets.publish import write_json

from .run_config import RunConfig

#: The demo's streets: a small draw of the procedural world, scene i on the (i mod 4)-th; with 4
#: scenes the val scene (the last) is the T-junction, a layout the train scenes never show.
DEMO_TOPOLOGIES = ("four_way", "roundabout", "arterial", "t_junction")


def write_world(world: str, scenes: int, seed: int, small: bool, workers: int, say=print):
    """The synthetic world in ``world`` (reused when its seed and config match); its SynthConfig."""
    from dogmflow.datasets.synthetic import SynthConfig, generate_world

    cfg = SynthConfig.small(topologies=DEMO_TOPOLOGIES) if small else SynthConfig(topologies=DEMO_TOPOLOGIES)
    wanted = {"seed": seed, "scenes": scenes, "config": json.loads(json.dumps(cfg.to_dict()))}
    config_path = os.path.join(world, "synth_config.json")
    if os.path.exists(config_path):
        with open(config_path) as f:
            if json.load(f) == wanted:
                say(f"[world] reusing the synthetic world in {world} (same seed and config)")
                return cfg
    say(f"[world] generating {scenes} synthetic scenes (seed {seed}) into {world}")
    summary = generate_world(world, n_scenes=scenes, seed=seed, cfg=cfg, workers=workers)
    size = summary.bytes_on_disk / 1e6
    say(f"        {summary.seconds:.1f} s, {size:.1f} MB on disk; splits {summary.splits}")
    return cfg


def keyframe_gif(frames_dir: str, scene: str, path: str) -> str:
    """A GIF of a frames scene's keyframe DOGMs (2 Hz), drawn as everywhere in dogmflow."""
    import numpy as np

    from dogmflow.datasets.frames_store import load_frames_scene, load_keyframe_grids
    from dogmflow.dogm_filter.config import DogmConfig
    from dogmflow.dogm_filter.render import draw_dogm, write_gif

    doc = load_frames_scene(frames_dir, scene)
    grid = DogmConfig.from_dict(doc["dogm_config"]).grid
    pictures = []
    t0_us = doc["keyframes"][0]["timestamp_us"]
    for k, kf in enumerate(doc["keyframes"]):
        g = load_keyframe_grids(frames_dir, scene, k, names=("P", "V"))
        pictures.append(
            draw_dogm(
                g["P"].astype(np.float32),
                g["V"].astype(np.float32),
                grid,
                title=f"{scene} keyframe {k}  t={(kf['timestamp_us'] - t0_us) / 1e6:.1f} s",
            )
        )
    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_gif(path, pictures, fps=2.0)
    return path


#: Sweeps of the demo's recording: 10 s at 10 Hz, with forecasts from 1 s on.
VIEW_FRAMES = 100


def demo_recording(out: str, world: str, version: str, scene: str, progress: bool) -> str:
    """``dogmflow view`` of ``scene`` over the run's frames store, sample store and network."""
    from .orchestrate import run_paths
    from .view.record import ViewSources, record_scene

    paths = run_paths(out)
    rrd = os.path.join(out, "view", f"{scene}.rrd")
    os.makedirs(os.path.dirname(rrd), exist_ok=True)
    src = ViewSources(
        scene=scene,
        dataroot=world,
        version=version,
        frames=paths["frames"],
        store=paths["store"],
        checkpoint=os.path.join(paths["runs"], "dogmflow"),
    )
    return record_scene(src, rrd, max_frames=VIEW_FRAMES, progress=progress).path


def demo_config(
    small: bool,
    workers: int | None = None,
    lss_steps: int | None = None,
    steps: int | None = None,
    baseline_steps: int | None = None,
    baselines: bool = True,
    overrides: dict | None = None,
) -> RunConfig:
    """``configs/demo.json`` (``small``: ``configs/tiny.json``) with the demo's flags, then ``overrides``
    (``--set``), applied."""
    name = "tiny" if small else "demo"
    doc = RunConfig.load(name).to_dict()
    flags: dict = {}
    if workers is not None:
        flags.update({"frames.workers": workers, "shards.workers": workers})
    if lss_steps is not None:
        flags.update({"lss.steps": lss_steps, "lss.val_every": lss_steps})
    nets = [n for n in doc["networks"] if baselines or n == "dogmflow"]
    for net in nets:
        if net == "dogmflow" and steps is not None:
            flags[f"networks.{net}.train.max_steps"] = steps
        if net != "dogmflow" and baseline_steps is not None:
            flags[f"networks.{net}.train.max_steps"] = baseline_steps
    cfg = RunConfig.load(name, {**flags, **(overrides or {})})
    return dataclasses.replace(cfg, networks={n: cfg.networks[n] for n in nets})


def run_demo(
    out: str,
    scenes: int = 4,
    seed: int = 0,
    cfg: RunConfig | None = None,
    small: bool = False,
    progress: bool = True,
    say=print,
) -> int:
    """The demo into ``out``; returns the exit code (0: every stage and scene succeeded)."""
    from nuscenes.nuscenes import NuScenes

    from dogmflow.datasets.open import open_adapter
    from dogmflow.dogm_filter.warmup import compile_kernels

    from .orchestrate import run_pipeline
    from .overview import inspect_split

    cfg = cfg or demo_config(small)
    start = time.perf_counter()
    seconds: dict[str, float] = {}
    world = os.path.join(out, "world")
    # On a fresh install the frames stage's workers would each compile the DOGM kernels first;
    # compiled here, beside the world's writers, they are cached before the frames stage starts.
    compiling = multiprocessing.get_context("spawn").Process(target=compile_kernels, daemon=True)
    compiling.start()
    synth = write_world(world, scenes, seed, small, cfg.frames.workers, say)
    seconds["world"] = round(time.perf_counter() - start, 1)
    say(f"[devkit] loading it back with the official nuscenes-devkit: NuScenes({synth.version!r}, ...)")
    nusc = NuScenes(version=synth.version, dataroot=world, verbose=False)
    say(
        "        "
        + ", ".join(
            f"{len(getattr(nusc, t))} {t}"
            for t in ("scene", "sample", "sample_data", "sample_annotation", "instance", "ego_pose")
        )
    )
    say("[inspect] reading every scene through dogmflow's nuScenes adapter")
    adapter = open_adapter("nuscenes", world, synth.version)
    rows, failures = [], []
    for split in adapter.splits():
        r, f = inspect_split(adapter, split, os.path.join(out, "pictures"))
        rows, failures = rows + r, failures + f
    for r in rows:
        say(f"overview picture: {r['overview']}")
    seconds["inspect"] = round(time.perf_counter() - start - sum(seconds.values()), 1)
    first = adapter.scene_names(adapter.splits()[0])[0]

    def after(stage: str, report) -> None:
        if stage == "frames" and first not in report.failed:
            gif = keyframe_gif(report.out, first, os.path.join(out, "dogm", f"{first}.gif"))
            say(
                f"[gif] DOGM GIF of {first}'s keyframes: {gif}  (R = unknown, G = dynamic, B = static, "
                "black = free; arrows: 0.5 s of velocity; `dogmflow dogm` draws every sweep)"
            )

    compiling.join()  # a failure only means the frames stage compiles them itself
    result = run_pipeline(
        world, synth.version, out, cfg, "nuscenes", progress=progress, say=say, on_stage=after
    )
    seconds.update(result.seconds)
    if result.ok:
        view_start = time.perf_counter()
        rrd = demo_recording(
            out, world, synth.version, adapter.scene_names(adapter.splits()[-1])[0], progress
        )
        say(f"[view] a Rerun recording of the first {VIEW_FRAMES} sweeps of the validation scene: {rrd}")
        say(f"        open it with: .venv/bin/rerun {rrd}")
        seconds["view"] = round(time.perf_counter() - view_start, 1)
    total = time.perf_counter() - start
    write_json(
        os.path.join(out, "demo_timing.json"),
        {
            "seconds": seconds,
            "total_s": round(total, 1),
            "args": {"scenes": scenes, "seed": seed, "small": small},
        },
    )
    evaluation = os.path.join(out, "evaluation")
    say("step times (s): " + ", ".join(f"{k} {v}" for k, v in seconds.items()))
    say(f"tables: {os.path.join(evaluation, 'tables.md')}; figures: {os.path.join(evaluation, 'figures')}")
    say(f"demo done in {total:.1f} s")
    for name, why in result.failed.items():
        say(f"FAILED {name}: {why}")
    return 1 if failures or not result.ok else 0

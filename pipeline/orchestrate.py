"""``dogmflow run``: every stage in order on a dataset, from raw tables to ``metrics.json``.

    frames -> LSS train -> LSS infer -> shards -> train (each network) -> evaluate

Output folder (the demo's layout too)::

    OUT/run_config.json     the resolved config (every section, every key)
    OUT/frames/             the frames store (+ the LSS S files)      OUT/lss/    the LSS run
    OUT/store.zarr          the sample store                          OUT/runs/<network>/
    OUT/evaluation/         metrics.json, tables.md, table_*.csv, figures/
    OUT/run_report.json     per stage: seconds, scenes done / skipped / failed

Resumable: a rerun skips complete scenes (frames, infer, shards), continues the trainings from their
checkpoints (a finished one is not retrained) and evaluates again only when a checkpoint, the store
or the settings changed. A failing scene is reported and the others go on; the run then ends
non-zero. The demo (:mod:`pipeline.demo`) is this function on the synthetic world.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

from dogmflow.datasets.publish import write_json

from .run_config import RunConfig

STAGES = ("frames", "lss_train", "lss_infer", "shards", "train", "evaluate")


@dataclass
class RunResult:
    out: str
    seconds: dict[str, float] = field(default_factory=dict)  # per stage
    stages: dict[str, Any] = field(default_factory=dict)  # per stage: its report or summary
    failed: dict[str, str] = field(default_factory=dict)  # "stage/scene" -> why
    metrics: str | None = None  # OUT/evaluation/metrics.json

    @property
    def ok(self) -> bool:
        return not self.failed and self.metrics is not None


def run_paths(out: str) -> dict[str, str]:
    return {
        "frames": os.path.join(out, "frames"),
        "lss": os.path.join(out, "lss"),
        "store": os.path.join(out, "store.zarr"),
        "runs": os.path.join(out, "runs"),
        "evaluation": os.path.join(out, "evaluation"),
    }


def _evaluation_key(checkpoints: list[str], store: str, cfg: RunConfig) -> dict:
    """What an evaluation depends on: if it is unchanged, the evaluation is not redone. The store
    counts by its attributes and the publish time of each scene (a rerun that skips every scene
    rewrites the manifest, with the same content)."""
    import zarr

    from dogmflow.model.checkpoint import resolve_checkpoint

    root = zarr.open_group(store, mode="r")
    scenes = {
        f"{split}/{scene}": os.path.getmtime(os.path.join(store, split, scene))
        for split in sorted(root.group_keys())
        for scene in sorted(root[split].group_keys())
        if not scene.startswith(".")
    }
    return {
        "checkpoints": [os.path.abspath(resolve_checkpoint(c)) for c in checkpoints],
        "store": os.path.abspath(store),
        "store_attrs": json.loads(json.dumps(dict(root.attrs))),
        "scenes": scenes,
        "settings": asdict(cfg.evaluate),
    }


def run_pipeline(
    dataroot: str,
    version: str,
    out: str,
    cfg: RunConfig,
    dataset: str = "nuscenes",
    progress: bool = True,
    say: Callable[[str], None] = print,
    on_stage: Callable[[str, Any], None] | None = None,
) -> RunResult:
    """Run every stage on ``dataroot`` into ``out`` with ``cfg``; see the module doc.

    :param say: where the one-line progress reports go.
    :param on_stage: called with (stage, its report) after each stage (the demo draws its GIF there).
    """
    from .stages.frames import run_frames
    from .stages.lss import run_lss_infer, run_lss_train
    from .stages.shards import run_shards, shards_need_rebuild

    paths = run_paths(out)
    os.makedirs(out, exist_ok=True)
    write_json(os.path.join(out, "run_config.json"), cfg.to_dict())
    result = RunResult(out)
    clock = time.perf_counter()

    def done(stage: str, report: Any) -> None:
        nonlocal clock
        now = time.perf_counter()
        result.seconds[stage] = round(now - clock, 1)
        clock = now
        result.stages[stage] = report
        for scene, why in getattr(report, "failed", {}).items():
            result.failed[f"{stage}/{scene}"] = why
        write_json(os.path.join(out, "run_report.json"), _report_doc(result))
        if on_stage is not None:
            on_stage(stage, report)

    w = cfg.frames
    say(
        f"[frames] the DOGM filter over every sweep of every scene ({cfg.dogm.rows} x {cfg.dogm.cols} "
        f"cells at {cfg.dogm.resolution} m, {cfg.dogm.n_particles} particles) -> {paths['frames']}"
    )
    report = run_frames(
        dataset, dataroot, version, paths["frames"], cfg.dogm, w.workers, backend=w.backend, address=w.address
    )
    say(_counts(report))
    done("frames", report)

    say(f"[lss] train the camera -> BEV vehicle segmentation ({cfg.lss.steps} steps) -> {paths['lss']}")
    lss = run_lss_train(paths["frames"], paths["lss"], cfg.lss, resume=True, progress=progress)
    summary = lss.summary
    say(
        f"         val IoU {summary['final_iou']} (best {summary['best_iou']}) after {summary['steps']} steps"
    )
    done("lss_train", lss)

    best = summary.get("best_checkpoint") or paths["lss"]  # the run's latest without validation
    say(f"[lss] S for every keyframe, from {os.path.basename(best)} -> {paths['frames']}")
    infer = run_lss_infer(best, paths["frames"], threads=cfg.lss_infer.threads, progress=progress)
    say(_counts(infer))
    done("lss_infer", infer)

    s = cfg.shards
    say(f"[shards] windows of keyframes -> samples (S from the LSS output) -> {paths['store']}")
    rebuild = shards_need_rebuild(paths["frames"], paths["store"], s.flow, s.grid)
    shards = run_shards(
        paths["frames"],
        paths["store"],
        s.flow,
        s.workers,
        rebuild=rebuild,
        backend=s.backend,
        address=s.address,
        grid=s.grid,
    )
    verified = "OK" if not shards.problems else "FAILED"
    say(f"{_counts(shards)}; {shards.summary['samples']} samples; verify {verified}")
    for problem in shards.problems:
        result.failed[f"shards/{problem}"] = "verify"
    done("shards", shards)

    runs = _train_networks(cfg, paths, progress, say)
    done("train", runs)
    done("evaluate", _evaluate(cfg, paths, [r["run_dir"] for r in runs.values()], progress, say))
    result.metrics = os.path.join(paths["evaluation"], "metrics.json")
    write_json(os.path.join(out, "run_report.json"), _report_doc(result))
    return result


def _train_networks(
    cfg: RunConfig, paths: dict[str, str], progress: bool, say: Callable[[str], None]
) -> dict[str, dict]:
    """Train (or resume) every network of ``cfg`` on the store; {name: steps, checkpoint, run_dir}."""
    from .stages.train import run_train

    runs = {}
    for name, net in cfg.networks.items():
        run_dir = os.path.join(paths["runs"], name)
        length = f"{net.train.max_steps} steps" if net.train.max_steps else f"{net.train.epochs} epochs"
        if net.train.max_minutes:
            length += f" or {net.train.max_minutes:g} min"
        say(f"[train] {name} ({net.arch}, up to {length}) -> {run_dir}")
        # verify=None: the shards stage has just verified the store (its problems fail the run)
        trained = run_train(net, paths["store"], run_dir, resume=True, progress=progress, verify=None).summary
        say(f"         {trained['steps']} steps; checkpoint {trained['checkpoint']}")
        runs[name] = {"steps": trained["steps"], "checkpoint": trained["checkpoint"], "run_dir": run_dir}
    return runs


def _evaluate(
    cfg: RunConfig, paths: dict[str, str], checkpoints: list[str], progress: bool, say: Callable[[str], None]
) -> dict:
    """Score ``checkpoints`` on the store into ``OUT/evaluation``, unless the checkpoints, the store
    and the settings are those of the last evaluation there; returns the stage's run-report entry
    (``skipped``, ``metrics``: the metrics.json path, and ``figures`` when it scored)."""
    from .stages.evaluate import run_evaluate

    e = cfg.evaluate
    key = _evaluation_key(checkpoints, paths["store"], cfg)
    key_path = os.path.join(paths["evaluation"], "evaluated.json")
    metrics = os.path.join(paths["evaluation"], "metrics.json")
    previous = None
    if os.path.isfile(key_path) and os.path.isfile(metrics):
        with open(key_path) as f:
            previous = json.load(f)
    if previous == key:
        say(f"[evaluate] unchanged checkpoints, store and settings: keeping {metrics}")
        return {"skipped": True, "metrics": metrics}
    say(f"[evaluate] the paper's tables and figures on the validation split -> {paths['evaluation']}")
    report = run_evaluate(
        checkpoints,
        paths["store"],
        paths["evaluation"],
        batch_size=e.batch_size,
        samples=e.samples,
        max_batches=e.max_batches,
        figures=e.figures,
        threads=e.threads,
        progress=progress,
        verify=None,
    ).summary
    write_json(key_path, key)
    return {"skipped": False, "metrics": report["files"]["metrics"], "figures": report["figures"]}


def _counts(report) -> str:
    return (
        f"         {len(report.done)} scenes done, {len(report.skipped)} already complete, "
        f"{len(report.failed)} failed"
    )


def _report_doc(result: RunResult) -> dict:
    def plain(report: Any) -> Any:
        if hasattr(report, "__dataclass_fields__"):
            return asdict(report)
        return report

    return {
        "seconds": result.seconds,
        "failed": result.failed,
        "stages": {k: plain(v) for k, v in result.stages.items()},
        "metrics": result.metrics,
    }

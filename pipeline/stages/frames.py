"""The frames stage (``dogmflow frames``): the DOGM filter over every sweep, kept at keyframes.

:func:`run_frames` lists the scenes of every split, skips the complete ones (resumption), runs the
rest as independent units (:func:`pipeline.executor.run_units`: a failing scene is reported and the
others go on), records its config and its failures, and returns a :class:`StageReport`.

:func:`run_frames_scene` is the frames store's writer; its layout and readers are
:mod:`datasets.frames_store`. Per scene it writes ``FRAMES/<scene>/`` with ``kf_<k>.npz`` per
keyframe, ``scene.json`` and, last, ``COMPLETE``; the folder is built under a temporary name and
renamed when complete. The per-scene job is a top-level function: it goes to worker processes.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Callable

from dogmflow.datasets import frames_store
from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.frames_store import (
    COMPLETE,
    SCENE_JSON,
    box_to_json,
    keyframe_name,
    scene_dir,
    write_keyframe,
)
from dogmflow.datasets.half import to_float16
from dogmflow.datasets.locks import exclusive_writer
from dogmflow.datasets.names import plain_name
from dogmflow.datasets.open import cached_adapter
from dogmflow.datasets.publish import publish_folder, start_folder, write_json
from dogmflow.datasets.records import Scene
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.filter import DogmFilter

from ..executor import UnitResult, run_units
from ..labels.ground_truth import ego_footprint, rasterise_agents
from .report import StageReport

log = logging.getLogger(__name__)


def run_frames(
    dataset: str,
    dataroot: str,
    version: str,
    out: str,
    cfg: DogmConfig,
    workers: int = 2,
    rebuild: bool = False,
    backend: str = "local",
    address: str | None = None,
    on_result: Callable[[UnitResult], None] | None = None,
) -> StageReport:
    """The DOGM filter over every scene of every split of ``dataroot`` -> the frames store ``out``.

    Complete scenes are skipped unless ``rebuild``; ``out/frames_config.json`` records the dataset
    and ``cfg``; ``out/failures.json`` this run's failed scenes.
    """
    adapter = cached_adapter(dataset, dataroot, version)  # a missing dataroot fails here, clearly
    os.makedirs(out, exist_ok=True)
    with exclusive_writer(os.path.join(out, frames_store.LOCK), "this frames store"):
        head = {"dataset": dataset, "version": version, "dogm_config": cfg.to_dict()}
        changed = frames_store.settings_changes(out, head)
        if changed and not rebuild:
            raise DatasetError(
                f"this frames store was built with other settings ({', '.join(changed)}); run with "
                "those, or --rebuild to rebuild every scene, or give another --out",
                path=out,
            )
        write_json(
            os.path.join(out, frames_store.FRAMES_CONFIG), {**head, "dataroot": os.path.abspath(dataroot)}
        )
        report = StageReport("frames", out)
        units = _frames_units(adapter, dataset, dataroot, version, out, cfg, rebuild, report)
        results = run_units(
            frames_job,
            units,
            workers=workers,
            desc="frames",
            backend=backend,
            address=address,
            on_result=on_result,
        )
        report.done = [r.name for r in results if r.ok]
        report.failed.update({r.name: r.detail for r in results if not r.ok})
        _record_failures(os.path.join(out, frames_store.FAILURES), report)
    return report


def _frames_units(adapter, dataset, dataroot, version, out, cfg, rebuild, report) -> list[tuple[str, tuple]]:
    """The scenes to filter: every scene not complete (all with ``rebuild``); complete ones are
    reported skipped, and a scene whose name is a path fails alone."""
    units = []
    scene_table = os.path.join(getattr(adapter, "table_root", dataroot), "scene.json")
    for split in adapter.splits():
        for scene in adapter.scene_names(split):
            try:  # a scene name becomes a folder: one that is a path fails that scene alone
                plain_name(scene, "a scene record", path=scene_table)
            except DatasetError as exc:
                log.error("%s", exc)
                report.failed[scene] = str(exc)
                continue
            if frames_store.is_complete(out, scene) and not rebuild:
                report.skipped.append(scene)
                continue
            units.append(
                (scene, (dataset, os.path.abspath(dataroot), version, scene, split, out, cfg.to_dict()))
            )
    return units


def frames_job(
    dataset: str, dataroot: str, version: str, scene: str, split: str, frames_dir: str, cfg: dict
) -> str:
    adapter = cached_adapter(dataset, dataroot, version)
    return run_frames_scene(
        adapter.load_scene(scene, check_files=True), frames_dir, DogmConfig.from_dict(cfg), dataset, split
    )


def _record_failures(path: str, report: StageReport) -> None:
    """This run's per-scene report; a failed write (a full disk) becomes a problem of the stage,
    so that what was written stays and the stage still says what happened."""
    try:
        write_json(path, report.failed)
    except OSError as exc:
        report.problems.append(f"cannot write {path}: {exc.strerror or exc}")


def run_frames_scene(
    scene: Scene,
    frames_dir: str,
    cfg: DogmConfig,
    dataset: str,
    split: str,
    rate_hz: float = 10.0,
    dynamic_speed_mps: float = 0.5,
    progress: bool = False,
) -> str:
    """Filter ``scene`` and write its keyframes; returns the scene folder."""
    from tqdm import tqdm

    from dogmflow.datasets import geometry

    final = scene_dir(frames_dir, scene.name)
    tmp = start_folder(final)
    try:
        flt = DogmFilter(cfg)
        keyframes, resets_us = [], []  # resets_us: sweeps the filter restarted at (no window spans one)
        frames = scene.at_rate(rate_hz).frames
        for frame in tqdm(frames, desc=f"frames {scene.name}", unit="sweep", disable=not progress):
            dogm = flt.process(frame)
            if dogm.reset:
                resets_us.append(int(frame.timestamp_us))
            if not frame.is_keyframe:
                continue
            k = len(keyframes)
            ego_from_global = geometry.invert(frame.global_from_ego)
            gt = rasterise_agents(
                frame.boxes, ego_from_global, cfg.grid, dynamic_speed_mps, ego_footprints=[ego_footprint(cfg)]
            )
            write_keyframe(
                os.path.join(tmp, keyframe_name(k)),
                {
                    "P": to_float16(dogm.P),
                    "V": to_float16(dogm.V),
                    "vehicle": gt.vehicle,
                    "vehicle_dynamic": gt.vehicle_dynamic,
                    "pedestrian": gt.pedestrian,
                    "pedestrian_dynamic": gt.pedestrian_dynamic,
                    "cyclist": gt.cyclist,
                    "cyclist_dynamic": gt.cyclist_dynamic,
                    "instance": gt.instance,
                },
            )
            keyframes.append(
                {
                    "index": k,
                    "timestamp_us": frame.timestamp_us,
                    "token": frame.token,
                    "global_from_ego": frame.global_from_ego.tolist(),
                    "reset": bool(dogm.reset),
                    "boxes": [box_to_json(b) for b in frame.boxes],
                }
            )
        with open(os.path.join(tmp, SCENE_JSON), "w") as f:
            json.dump(
                {
                    "scene": scene.name,
                    "dataset": dataset,
                    "split": split,
                    "dogm_config": cfg.to_dict(),
                    "rate_hz": rate_hz,
                    "dynamic_speed_mps": dynamic_speed_mps,
                    "resets_us": resets_us,
                    "keyframes": keyframes,
                },
                f,
            )
        open(os.path.join(tmp, COMPLETE), "w").close()
    except BaseException:  # a failed scene (a bad sweep, a full disk) leaves no temporary folder
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return publish_folder(tmp, final, marker=COMPLETE)

"""The LSS stage: train the camera -> BEV segmentation on a frames store, and write its S channel
into that store (``dogmflow train-lss``, ``dogmflow infer-lss``: :mod:`pipeline.cli.lss`).

Per frames scene, inference adds ``lss_<k>.npz`` and ``lss.json`` (layout and readers:
:mod:`datasets.frames_store`; the existing files stay untouched). Each S file is published
atomically, so an interrupted run keeps every keyframe it finished and the next run skips them;
``lss.json`` says ``complete`` once every keyframe is written.
"""

from __future__ import annotations

import json
import logging
import os

import numpy as np

from dogmflow.datasets import frames_store
from dogmflow.datasets.adapter import require_cameras
from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.frames_store import LSS_JSON, complete_scenes, lss_path, lss_scene_status
from dogmflow.datasets.locks import exclusive_writer
from dogmflow.datasets.open import cached_adapter
from dogmflow.datasets.publish import check_output_folder, publish_file, write_json
from dogmflow.datasets.threads import torch_threads

from .report import StageReport

log = logging.getLogger(__name__)


def frame_records(
    frames_dir: str,
    split: str | None = None,
    scenes: list[str] | None = None,
    cameras: tuple[str, ...] | None = None,
) -> tuple[dict, dict]:
    """KeyframeRecords of the complete frames scenes (of ``split`` / named ``scenes``).

    Camera records come from the dataset adapter named in ``frames_config.json``, matched to
    the keyframes by token. A scene that cannot be read is reported and skipped. With
    ``cameras``, a dataset without them (LiDAR only) is refused whole, and a scene missing one
    of their images is skipped naming the file (``datasets.adapter.require_cameras``).

    :return: ({scene: [KeyframeRecord]}, {scene: error message} of the skipped ones).
    """
    from dogmflow.dogm_filter.config import DogmConfig
    from dogmflow.lss_seg.data import KeyframeRecord

    fc = frames_store.read_frames_config(frames_dir)
    adapter = cached_adapter(fc["dataset"], fc["dataroot"], fc["version"])
    if cameras:
        require_cameras(adapter, cameras)
    out, failed = {}, {}
    for scene, head in complete_scenes(frames_dir).items():
        if (split and head["split"] != split) or (scenes and scene not in scenes):
            continue
        try:
            doc = frames_store.load_frames_scene(frames_dir, scene)
            dogm_grid = DogmConfig.from_dict(doc["dogm_config"]).grid
            loaded = adapter.load_scene(scene)
            if cameras:
                require_cameras(loaded, cameras, check_files=True)
            frames = {fr.token: fr for fr in loaded.keyframes}
            recs = []
            for kf in doc["keyframes"]:
                fr = frames.get(kf["token"])
                if fr is None:
                    raise DatasetError(
                        f"scene {scene}: keyframe {kf['index']} token "
                        f"{kf['token']} is not in {fc['dataroot']}"
                    )
                recs.append(
                    KeyframeRecord(
                        scene=scene,
                        index=kf["index"],
                        token=kf["token"],
                        global_from_ego=kf["global_from_ego"],
                        cameras=dict(fr.cameras),
                        grids_path=frames_store.keyframe_path(frames_dir, scene, kf["index"]),
                        dogm_grid=dogm_grid,
                    )
                )
            out[scene] = recs
        except (DatasetError, OSError, KeyError, ValueError) as exc:
            failed[scene] = str(exc)
            log.error("skipping scene %s: %s", scene, exc)
    return out, failed


def resumed_lss_config(out: str, cfg, resume: bool):
    """The config a (resumed) LSS run trains with: a resumed run keeps its saved config; only
    ``steps`` may grow."""
    from dogmflow.lss_seg.config import LssConfig

    saved = os.path.join(out, "config.json")
    if not (resume and os.path.isfile(saved)):
        return cfg
    with open(saved) as f:
        return LssConfig.from_dict(json.load(f), f"the saved LSS config {saved}").updated(steps=cfg.steps)


def run_lss_train(
    frames_dir: str,
    out: str,
    cfg,
    resume: bool = False,
    train_split: str = "train",
    val_split: str = "val",
    val_stride: int = 1,
    progress: bool = True,
) -> StageReport:
    """Train the LSS network on the keyframes of ``frames_dir`` (cameras from its dataroot) into
    the run folder ``out``; the report's ``summary`` is the training summary (plus ``skipped``:
    scenes not readable).

    :param cfg: the :class:`~lss_seg.config.LssConfig`; with ``resume``, the run's saved one wins.
    """
    from dogmflow.lss_seg.data import KeyframeDataset
    from dogmflow.lss_seg.train import train

    check_output_folder(out)  # a file there fails now, not after the training
    cfg = resumed_lss_config(out, cfg, resume)
    train_recs, failed = frame_records(frames_dir, split=train_split, cameras=cfg.cameras)
    val_recs, failed_val = frame_records(frames_dir, split=val_split, cameras=cfg.cameras)
    train_list = [r for recs in train_recs.values() for r in recs]
    val_list = [r for recs in val_recs.values() for r in recs][:: max(1, val_stride)]
    if not train_list:
        why = f" ({len(failed)} scenes skipped, e.g. {next(iter(failed.values()))})" if failed else ""
        raise DatasetError(f"no training keyframes in split {train_split!r}{why}", path=frames_dir)
    log.info(
        "train-lss: %d train keyframes (%d scenes), %d val; %s; %d steps -> %s",
        len(train_list),
        len(train_recs),
        len(val_list),
        "fused with DOGM" if cfg.use_dogm else "cameras only",
        cfg.steps,
        out,
    )
    summary = train(
        cfg,
        KeyframeDataset(train_list, cfg, train=True, seed=cfg.seed),
        KeyframeDataset(val_list, cfg, train=False),
        out,
        resume=resume,
        progress=progress,
    )
    made = {
        **summary,
        "skipped": {**failed, **failed_val},
        "n_train": len(train_list),
        "n_val": len(val_list),
        "use_dogm": cfg.use_dogm,
    }
    return StageReport("train-lss", out, summary=made)


def infer_scene(
    model,
    records: list,
    frames_dir: str,
    scene: str,
    checkpoint: str,
    rebuild: bool = False,
    progress: bool = False,
) -> int:
    """Write S for every keyframe of one scene; returns how many were computed (not skipped)."""
    from tqdm import tqdm

    from dogmflow.lss_seg.data import ImageCache
    from dogmflow.lss_seg.infer import predict_keyframe

    cfg = model.cfg
    head = {
        "grid": cfg.bev_grid.to_dict(),
        "checkpoint": checkpoint,
        "config": cfg.to_dict(),
        "s": "vehicle probability <float16: H, W>, ego frame of the keyframe",
        "n_keyframes": len(records),
    }
    path = os.path.join(frames_store.scene_dir(frames_dir, scene), LSS_JSON)
    old = None
    if os.path.isfile(path):
        with open(path) as f:
            old = json.load(f)
    redo = rebuild or old is None or old.get("checkpoint") != checkpoint
    write_json(path, {**head, "complete": False})
    cache, done = ImageCache(cfg.cache_scale), 0
    for rec in tqdm(records, desc=f"infer-lss {scene}", unit="kf", disable=not progress):
        out = lss_path(frames_dir, scene, rec.index)
        if not redo and os.path.isfile(out):
            continue
        s = predict_keyframe(model, rec, cache).astype(np.float16)
        publish_file(out, lambda tmp, s=s: frames_store.write_lss_s(tmp, s), suffix=".npz")
        done += 1
    write_json(path, {**head, "complete": True})
    return done


def run_lss_infer(
    checkpoint: str,
    frames_dir: str,
    scenes: list[str] | None = None,
    rebuild: bool = False,
    threads: int = 1,
    progress: bool = True,
) -> StageReport:
    """S for every keyframe of the complete frames scenes (or ``scenes``), from an LSS checkpoint
    (a ``step_*`` folder or a run folder: its latest). A scene already complete with this
    checkpoint is skipped unless ``rebuild``.

    :return: the report; its ``summary``: ``written`` ({scene: keyframes computed now}) and
        ``grid`` (the S grid).
    """
    from dogmflow.lss_seg.train import load_checkpoint

    model, cfg, state = load_checkpoint(checkpoint)
    records, failed = frame_records(frames_dir, scenes=scenes, cameras=cfg.cameras)
    written: dict[str, int] = {}
    report = StageReport(
        "infer-lss",
        frames_dir,
        failed=dict(failed),
        summary={"written": written, "grid": cfg.bev_grid.to_dict()},
    )
    lock = os.path.join(frames_dir, frames_store.LOCK)
    with exclusive_writer(lock, "this frames store"), torch_threads(threads):
        for scene, recs in records.items():
            status = lss_scene_status(frames_dir, scene)
            if status and status["checkpoint"] == state["path"] and not rebuild:
                report.skipped.append(scene)
                continue
            try:
                written[scene] = infer_scene(
                    model, recs, frames_dir, scene, state["path"], rebuild=rebuild, progress=progress
                )
                report.done.append(scene)
            except (DatasetError, OSError, FloatingPointError) as exc:
                report.failed[scene] = str(exc)
    return report

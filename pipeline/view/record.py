"""``dogmflow view``: one scene as a Rerun recording, from the dataroot and what the stages wrote.

The sweeps, poses, boxes and cameras come from the dataroot. The DOGM comes from a frames store
(its keyframes, with their ground-truth rasters and, after ``infer-lss``, S) or, without one, from
the filter run here over every sweep. A sample store adds each keyframe's true future vehicle grids
and backward flow, and a checkpoint the network's forecast of them. Entity paths and timelines:
:mod:`pipeline.view.layout`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
import uuid
from dataclasses import dataclass

import numpy as np

from dogmflow.datasets import geometry
from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.records import Frame
from dogmflow.dogm_filter.config import DogmConfig

from . import layout
from . import log as vlog

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ViewSources:
    """Where a recording's data comes from.

    :param dataroot: the dataset's root (taken from the frames store's config when None).
    :param frames: a frames store: DOGM, ground-truth rasters and S at keyframes; None runs the filter.
    :param store: a sample store: true futures; :param checkpoint: a forecaster run or checkpoint.
    """

    scene: str
    dataset: str | None = None
    dataroot: str | None = None
    version: str | None = None
    frames: str | None = None
    store: str | None = None
    checkpoint: str | None = None


@dataclass(frozen=True)
class ViewReport:
    """What a recording holds: ``n_frames`` time steps, of which ``n_keyframes`` carry boxes.

    :param sources: the sources as resolved (the dataroot a frames store named, the dataset).
    :param dogm_config: the DOGM settings of the grids and the return classes (the frames store's).
    """

    path: str | None
    sources: ViewSources
    dogm_config: DogmConfig
    n_frames: int
    n_keyframes: int
    n_forecasts: int
    cameras: tuple[str, ...]
    missing_images: int
    seconds: float


@dataclass
class _Scene:
    """The frames to log and, per keyframe index, what the stages wrote for it."""

    frames: tuple[Frame, ...]
    cfg: DogmConfig
    dynamic_speed_mps: float
    stored_keyframes: list[dict] | None  # the frames store's scene.json keyframes, or None
    lss: bool  # the frames store has S for this scene
    samples: _Samples | None  # the sample store's samples of the scene


def open_scene(
    src: ViewSources, cfg: DogmConfig | None, max_frames: int | None
) -> tuple[_Scene, ViewSources]:
    """The scene's frames (at the filter's rate, the first ``max_frames``) and what the stages wrote."""
    from dogmflow.datasets import frames_store as fs
    from dogmflow.datasets.open import open_adapter

    stored, dynamic_speed_mps, rate_hz, lss = None, 0.5, 10.0, False
    if src.frames:
        head = fs.read_frames_config(src.frames)
        src = dataclasses.replace(
            src,
            dataset=src.dataset or head.get("dataset"),
            dataroot=src.dataroot or head.get("dataroot"),
            version=src.version or head.get("version"),
        )
        if not fs.is_complete(src.frames, src.scene):
            raise DatasetError(
                f"scene {src.scene!r} is not a complete scene of this frames store", path=src.frames
            )
        doc = fs.load_frames_scene(src.frames, src.scene)
        stored, cfg = (
            doc["keyframes"],
            DogmConfig.from_dict(doc["dogm_config"], "the frames store's scene.json"),
        )
        dynamic_speed_mps, rate_hz = float(doc["dynamic_speed_mps"]), float(doc["rate_hz"])
        lss = fs.lss_scene_status(src.frames, src.scene) is not None
    if not (src.dataroot and src.version):
        raise ValueError("give --dataroot and --version (or --frames, whose config names them)")
    if not os.path.isdir(src.dataroot):
        raise DatasetError("the dataroot does not exist (give --dataroot)", path=src.dataroot)
    if src.dataset is None:
        src = dataclasses.replace(src, dataset="nuscenes")
    scene = open_adapter(src.dataset, src.dataroot, src.version).load_scene(src.scene)
    frames = scene.at_rate(rate_hz).frames[: max_frames or None]
    if stored is not None:
        _check_keyframes(frames, stored, src)
    samples = _Samples(src) if src.store else None
    return _Scene(frames, cfg or DogmConfig(), dynamic_speed_mps, stored, lss, samples), src


def _check_keyframes(frames: tuple[Frame, ...], stored: list[dict], src: ViewSources) -> None:
    keyframes = [f for f in frames if f.is_keyframe]
    for k, frame in enumerate(keyframes[: len(stored)]):
        if int(stored[k]["timestamp_us"]) != frame.timestamp_us:
            raise DatasetError(
                f"keyframe {k} of the frames store is at {stored[k]['timestamp_us']} us, the dataroot's "
                f"at {frame.timestamp_us} us: the frames store was not made from this dataroot",
                path=src.frames,
                scene=src.scene,
            )


class _Samples:
    """The sample store's samples of one scene, read (and forecast) when their keyframe comes.

    :param src: ``store`` and, optionally, ``checkpoint``.
    """

    def __init__(self, src: ViewSources) -> None:
        import zarr

        from dogmflow.datasets.shards import N_FUTURE, ShardDataset, open_store, store_grid

        manifest = open_store(src.store).attrs.get("manifest") or {}
        splits = [key.split("/", 1)[0] for key in manifest if key.split("/", 1)[1] == src.scene]
        if not splits:
            raise DatasetError(f"scene {src.scene!r} is not in the sample store", path=src.store)
        self.data = ShardDataset(src.store, splits[0])
        first = next((k for k, entry in enumerate(self.data._index) if entry.scene == src.scene), None)
        #: keyframe index of t -> the sample's index in the split
        self.at: dict[int, int] = {}
        if first is None:  # failed in shards, or too short for one window: nothing to forecast
            log.warning("scene %r has no samples in the store %s: no forecasts", src.scene, src.store)
        else:
            meta = np.asarray(zarr.open_group(src.store, mode="r")[splits[0]][src.scene]["meta"][:])
            self.at = {int(m[0]): first + i for i, m in enumerate(meta)}
        self.horizons = N_FUTURE
        self.model = None
        if src.checkpoint:
            from dogmflow.model.checkpoint import check_trained_grid
            from dogmflow.model.predict import load_forecaster

            check_trained_grid(src.checkpoint, store_grid(src.store))
            self.model = load_forecaster(src.checkpoint)

    def sample(self, k: int) -> dict | None:
        """The arrays of the sample at keyframe ``k`` (numpy), with the forecast as ``pred``."""
        import torch

        if k not in self.at:
            return None
        item = self.data[self.at[k]]
        sample = {key: v.numpy() for key, v in item.items() if torch.is_tensor(v)}
        if self.model is not None:
            with torch.no_grad():
                pred = self.model({key: (v[None] if torch.is_tensor(v) else [v]) for key, v in item.items()})
            sample["pred"] = {key: pred[key][0].float().numpy() for key in ("veh", "flow") if key in pred}
        return sample


def record_scene(
    src: ViewSources,
    out: str | None,
    cfg: DogmConfig | None = None,
    max_frames: int | None = None,
    serve_port: int | None = None,
    progress: bool = True,
) -> ViewReport:
    """Write the recording of ``src.scene`` to ``out`` (an ``.rrd``, atomically), or serve it.

    :param cfg: the DOGM settings when the filter runs here (the frames store's own otherwise).
    :param serve_port: serve the web viewer on this local port instead of writing a file; the
        call then returns once everything is logged, and the server lives while the process does.
    """
    import rerun as rr

    from dogmflow.datasets.publish import temporary_path, write_json

    start = time.perf_counter()
    scene, src = open_scene(src, cfg, max_frames)
    cameras = tuple(sorted({c for f in scene.frames if f.is_keyframe for c in f.cameras}))
    horizons = scene.samples.horizons if scene.samples else 0
    bp = layout.blueprint(cameras, scene.lss, horizons)
    rec = rr.new_recording("dogmflow", recording_id=uuid.uuid4(), make_default=False)
    tmp = None
    if serve_port is not None:
        rr.serve_web(
            open_browser=False,
            web_port=serve_port,
            ws_port=serve_port + 1,
            default_blueprint=bp,
            recording=rec,
        )
    else:
        tmp = temporary_path(out, ".rrd")
        rec.save(tmp, default_blueprint=bp)
    try:
        counts = _log_frames(rec, scene, src, progress)
        rec.flush(blocking=True)
        if tmp is not None:
            rec.disconnect()
            os.replace(tmp, out)
    except BaseException:
        if tmp is not None:
            rec.disconnect()
            if os.path.exists(tmp):
                os.remove(tmp)
        raise
    report = ViewReport(
        path=out if tmp is not None else None,
        sources=src,
        dogm_config=scene.cfg,
        cameras=cameras,
        seconds=time.perf_counter() - start,
        **counts,
    )
    if report.path is not None:
        write_json(settings_path(report.path), settings_doc(report, max_frames))
    return report


def settings_path(rrd: str) -> str:
    """``FILE.json`` beside ``FILE.rrd``: what the recording was made from, and how."""
    return os.path.splitext(rrd)[0] + ".json"


def settings_doc(report: ViewReport, max_frames: int | None) -> dict:
    """The resolved sources and DOGM settings of a recording, and what it holds."""
    doc = {"command": "view", **dataclasses.asdict(report.sources), "max_frames": max_frames}
    doc["dogm_config"] = report.dogm_config.to_dict()
    held = {k: v for k, v in dataclasses.asdict(report).items() if k not in ("sources", "dogm_config")}
    return json.loads(json.dumps({**doc, "report": held}, default=list))


def _log_frames(rec, scene: _Scene, src: ViewSources, progress: bool) -> dict:
    from tqdm import tqdm

    from dogmflow.datasets import frames_store as fs
    from dogmflow.dogm_filter.filter import DogmFilter

    from ..labels.ground_truth import backward_flow, ego_footprint, rasterise_agents

    vlog.log_static(rec)
    flt = DogmFilter(scene.cfg) if scene.stored_keyframes is None else None
    grid = scene.cfg.grid
    k, previous_boxes, missing, forecasts = -1, None, 0, 0
    for i, frame in enumerate(
        tqdm(scene.frames, desc=f"view {src.scene}", unit="sweep", disable=not progress)
    ):
        rec.set_time_sequence(layout.FRAME, i)
        rec.set_time_nanos(layout.SENSOR_TIME, frame.timestamp_us * 1000)
        sweep = frame.load_lidar()
        vlog.log_pose(rec, frame.global_from_ego)
        vlog.log_sweep(rec, sweep, vlog.return_classes(sweep, scene.cfg))
        if flt is not None:
            dogm = flt.process(frame, sweep)
            vlog.log_dogm(rec, dogm.P, dogm.V, grid)
        if not frame.is_keyframe:
            continue
        k += 1
        vlog.log_boxes(rec, frame.boxes, scene.dynamic_speed_mps)
        missing += len(vlog.log_cameras(rec, frame.cameras))
        ego_from_global = geometry.invert(frame.global_from_ego)
        if scene.stored_keyframes is not None and k < len(scene.stored_keyframes):
            grids = fs.load_keyframe_grids(src.frames, src.scene, k)
            vlog.log_dogm(rec, grids["P"].astype(np.float32), grids["V"].astype(np.float32), grid)
            agents = vlog.agent_raster(grids)
            if scene.lss:
                vlog.log_probability(rec, layout.LSS_S, fs.load_lss_s(src.frames, src.scene, k))
        else:
            gt = rasterise_agents(
                frame.boxes,
                ego_from_global,
                grid,
                scene.dynamic_speed_mps,
                ego_footprints=[ego_footprint(scene.cfg)],
            )
            agents = vlog.agent_raster(vars(gt))
        flow = None
        if previous_boxes is not None:
            flow = backward_flow(frame.boxes, previous_boxes, ego_from_global, grid)
        vlog.log_agents(rec, agents, flow, grid)
        previous_boxes = frame.boxes
        sample = scene.samples.sample(k) if scene.samples else None
        if sample is not None:
            _log_sample(rec, sample, frame.timestamp_us, scene.samples.data.grid)
            forecasts += 1
    return {
        "n_frames": len(scene.frames),
        "n_keyframes": k + 1,
        "n_forecasts": forecasts,
        "missing_images": missing,
    }


def _log_sample(rec, sample: dict, t_us: int, grid) -> None:
    """Every horizon of the sample at t, on the sensor timeline at t and at the time it predicts."""
    from dogmflow.datasets.shards import STEP_S

    pred = sample.get("pred")
    for tau in range(1, sample["fut_veh"].shape[0] + 1):
        rec.set_time_nanos(layout.FORECAST_TIME, int(t_us + tau * STEP_S * 1e6) * 1000)
        truth = {"fut_veh": sample["fut_veh"][tau - 1], "fut_flow": sample["fut_flow"][tau - 1]}
        horizon = None if pred is None else {key: v[tau - 1] for key, v in pred.items()}
        vlog.log_forecast(rec, tau, truth, horizon, grid)
    rec.disable_timeline(layout.FORECAST_TIME)

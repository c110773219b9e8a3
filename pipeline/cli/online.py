"""``dogmflow online``: replay one scene sweep by sweep through the online forecaster.

Writes ``OUT/panels/<scene>_<k>.png`` per forecast, ``OUT/<scene>_online.gif`` and
``OUT/latency.json`` (per stage p50 / p90 / max and misses at 10 Hz; with ``--realtime`` the
deadline misses). The Python API is :class:`pipeline.online.OnlineForecaster`.
"""

from __future__ import annotations

import argparse
import json
import os

from .config_args import add_config_args, stage_config


def run_online(
    dataroot: str,
    version: str,
    scene_name: str,
    lss: str,
    model: str,
    out: str,
    dogm_cfg,
    dataset: str = "nuscenes",
    device: str = "cpu",
    realtime: bool = False,
    rate_hz: float = 10.0,
    threads: int | None = None,
) -> dict:
    """Replay ``scene_name`` of ``dataroot`` (at ``rate_hz``, as the frames stage does) into ``out``;
    returns the ``latency.json`` document."""
    import torch

    from dogmflow.datasets.open import open_adapter
    from dogmflow.datasets.publish import write_json

    from ..online import OnlineForecaster
    from ..online.replay import PanelWriter, replay, require_cameras

    if threads:
        torch.set_num_threads(threads)
    adapter = open_adapter(dataset, dataroot, version)
    scene = adapter.load_scene(scene_name, out_of_order="skip")  # a stream goes on past a bad sweep
    require_cameras(scene)  # at once: before any model is loaded or any output written
    warn_if_other_dogm(model, dogm_cfg)
    forecaster = OnlineForecaster(dogm_cfg, lss, model, device=device)
    os.makedirs(out, exist_ok=True)
    panels = PanelWriter(out, scene.name, forecaster.grid, dogm_cfg)
    rep = replay(forecaster, scene.at_rate(rate_hz).frames, realtime=realtime, panels=panels)
    doc = {
        "scene": scene.name,
        "dataroot": os.path.abspath(dataroot),
        "device": str(forecaster.device),
        "torch_threads": torch.get_num_threads(),
        "lss": os.path.abspath(lss),
        "model": os.path.abspath(model),
        "s_source": "LSS on the keyframe cameras",
        "sweeps": rep.sweeps,
        "forecasts": rep.forecasts,
        "skipped_sweeps": rep.skipped_sweeps,
        "resets": rep.resets,
        "realtime": realtime,
        "deadline_misses": rep.deadline_misses,
        "max_lag_ms": rep.max_lag_ms,
        "stages_ms": rep.latency,
        "stage_notes": {
            "read": "sweep file read",
            "dogm": "measurement grid + filter update, per sweep",
            "lss": "S from the cameras, per keyframe",
            "assembly": "crop into ego(t) + 6-channel input, per forecast",
            "predictor": "the network, per forecast",
            "forecast": "lss + assembly + predictor, per forecast",
            "total": "one step (sweep in -> result), per sweep",
        },
        "events": rep.events,
        "gif": rep.gif,
        "panels": len(rep.panels),
        "peak_rss_mb_by_log_s": rep.peak_rss_mb,
    }
    write_json(os.path.join(out, "latency.json"), doc)
    return doc


def warn_if_other_dogm(model_run: str, dogm_cfg) -> list[str]:
    """Warn when the DOGM settings given differ from those of the store the network was trained
    on (its inputs then come from another filter); returns the differing keys."""
    import logging

    from dogmflow.datasets.errors import DatasetError
    from dogmflow.datasets.shards import open_store
    from dogmflow.model.checkpoint import trained_store

    log = logging.getLogger(__name__)
    store = trained_store(model_run)
    try:
        trained = (open_store(store).attrs.get("config") or {}).get("dogm_config") if store else None
    except (DatasetError, ValueError, OSError):  # a store gone or broken: the check is only a warning
        trained = None
    if not trained:
        log.warning(
            "online: cannot tell the DOGM settings %s was trained with (no store %s)", model_run, store
        )
        return []
    now = dogm_cfg.to_dict()
    differ = sorted(
        k for k in set(trained) | set(now) if json.dumps(trained.get(k)) != json.dumps(now.get(k))
    )
    if differ:
        log.warning(
            "online: the DOGM settings differ from those the network was trained on (%s: %s); give "
            "them with --config (the run config of the frames stage)",
            store,
            ", ".join(differ),
        )
    return differ


def cmd_online(args: argparse.Namespace) -> int:
    from dogmflow.dogm_filter.config import DogmConfig

    doc = run_online(
        args.dataroot,
        args.version,
        args.scene,
        args.lss,
        args.model,
        args.out,
        stage_config(args, "dogm", DogmConfig),
        dataset=args.dataset,
        device=args.device,
        realtime=args.realtime,
        threads=args.threads,
    )
    stages = doc["stages_ms"]
    line = ", ".join(
        f"{k} p50 {v['p50_ms']} ms" for k, v in stages.items() if k in ("dogm", "forecast", "total")
    )
    print(
        f"online {doc['scene']}: {doc['sweeps']} sweeps, {doc['forecasts']} forecasts on {doc['device']}; "
        f"{line}; {stages.get('total', {}).get('misses_10hz', 0)} steps over 100 ms"
        + (f"; {doc['deadline_misses']} deadline misses" if args.realtime else "")
    )
    print(f"GIF {doc['gif']}; latency {os.path.join(args.out, 'latency.json')}")
    for event in doc["events"][:5]:
        print(f"warning: {event}")
    return 0


def add_commands(sub) -> None:
    from .argtypes import positive_int

    p = sub.add_parser(
        "online",
        help="replay a scene through the online forecaster: a DOGM per sweep, a forecast per keyframe",
        description="Replay one scene sweep by sweep through the online forecaster: a DOGM per sweep, "
        "S and a forecast per keyframe; panels, a GIF and latency.json in --out. Give the DOGM settings "
        "the frames stage ran with (--config, e.g. the run config): the network was trained on them.",
    )
    p.add_argument("--dataroot", required=True)
    p.add_argument("--version", required=True)
    p.add_argument("--dataset", default="nuscenes", choices=("nuscenes", "lyft"))
    p.add_argument("--scene", required=True, help="scene name")
    p.add_argument("--lss", required=True, help="LSS run or checkpoint folder (train-lss)")
    p.add_argument("--model", required=True, help="forecaster run or checkpoint folder (train)")
    p.add_argument("--out", required=True)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--realtime", action="store_true", help="pace sweeps at their timestamps, count misses")
    p.add_argument("--threads", type=positive_int, help="torch threads")
    add_config_args(p, "dogm", "DOGM filter")
    p.set_defaults(func=cmd_online)

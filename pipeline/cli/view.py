"""``dogmflow view``: one scene as a Rerun recording (``.rrd``), or served to the web viewer.

The recording itself is :func:`pipeline.view.record.record_scene`; this module only parses.
"""

from __future__ import annotations

import argparse
import os

from .argtypes import positive_int
from .config_args import add_config_args, stage_config

DESCRIPTION = """\
Write one scene as a Rerun recording: the LiDAR sweeps (coloured by the filter's class of each
return: ground, obstacle, beyond range, other), the ego pose, the annotated boxes (category and
track), each camera as a pinhole with its image (points and boxes project into it), the DOGM on
the ground plane (R unknown, G dynamic, B static) with velocity arrows, and the ground-truth
agent grid with its backward flow. With --frames the DOGM, the rasters and the LSS S are the
frames stage's; without, the filter runs here (--config/--set set it). --store adds each
keyframe's true future vehicle grids and flow, --checkpoint the forecast of every horizon beside
them. Timelines: sensor_time, frame (the sweep index) and predicted_time (the moment a forecast is
for). Open the file with `rerun FILE.rrd` (the viewer comes with the install)."""


def cmd_view(args: argparse.Namespace) -> int:
    from dogmflow.dogm_filter.config import DogmConfig

    from ..view.record import ViewSources, record_scene

    if args.checkpoint and not args.store:
        raise ValueError("--checkpoint needs --store: the forecast is made from the store's samples")
    if args.serve is None and not args.out.endswith(".rrd"):
        raise ValueError(f"--out must name a .rrd file, got {args.out!r}")
    if not args.frames and not (args.dataroot and args.version):
        raise ValueError("give --dataroot and --version, or --frames")
    src = ViewSources(
        scene=args.scene,
        dataset=args.dataset,
        dataroot=args.dataroot,
        version=args.version,
        frames=args.frames,
        store=args.store,
        checkpoint=args.checkpoint,
    )
    cfg = None if args.frames else stage_config(args, "dogm", DogmConfig)
    if args.serve is None:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    report = record_scene(src, args.out, cfg, max_frames=args.max_frames, serve_port=args.serve)
    what = (
        f"{report.n_frames} sweeps, {report.n_keyframes} keyframes, {len(report.cameras)} cameras, "
        f"{report.n_forecasts} forecast samples in {report.seconds:.1f} s"
    )
    if report.missing_images:
        print(f"warning: {report.missing_images} camera images were missing and left out")
    if report.path is None:
        url = f"http://localhost:{args.serve}?url=ws://localhost:{args.serve + 1}"
        print(f"serving {args.scene} ({what}) at {url}; Ctrl-C ends it", flush=True)
        _wait_for_interrupt()
        return 0
    print(f"wrote {report.path}: {what}; open it with: rerun {report.path}")
    return 0


def _wait_for_interrupt() -> None:
    """Sleep until Ctrl-C (SIGINT). Python leaves SIGINT ignored when the parent ignored it (a
    background job of a script, a pytest-xdist worker), and then nothing would end the server:
    the handler is installed here whatever was inherited."""
    import signal
    import time

    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass


def add_commands(sub) -> None:
    p = sub.add_parser(
        "view",
        help="write a scene as a Rerun recording (.rrd): points, boxes, cameras, DOGM, truth, forecasts",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--scene", required=True, help="scene name")
    p.add_argument("--dataroot", help="dataset root (default: the one the frames store was made from)")
    p.add_argument("--version", help="dataset version, e.g. v1.0-mini (default: the frames store's)")
    p.add_argument(
        "--dataset", choices=("nuscenes", "lyft"), help="default: the frames store's, else nuscenes"
    )
    p.add_argument("--frames", help="a frames store (dogmflow frames): its DOGM, rasters and S at keyframes")
    p.add_argument("--store", help="a sample store (dogmflow shards): the true futures of each keyframe")
    p.add_argument("--checkpoint", help="a forecaster run or checkpoint (dogmflow train): its forecasts")
    p.add_argument("--out", default="view.rrd", help="the recording to write (default: view.rrd)")
    p.add_argument("--max-frames", type=positive_int, help="log only the first N sweeps")
    p.add_argument(
        "--serve",
        type=positive_int,
        metavar="PORT",
        help="serve the web viewer at http://localhost:PORT (and its data on PORT+1) instead of writing "
        "a file; open the address in a browser",
    )
    add_config_args(p, "dogm", "DOGM filter (when the filter runs here)")
    p.set_defaults(func=cmd_view)

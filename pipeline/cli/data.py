"""Commands of the data stages: ``synth``, ``inspect``, ``dogm``, ``frames``, ``shards``, ``verify``.

Each command parses its arguments, calls its stage function and prints what it returned; the
stages themselves live in :mod:`pipeline.stages.frames`, :mod:`pipeline.stages.shards`,
:mod:`pipeline.verify`, :mod:`pipeline.overview`, :mod:`dogm_filter.filter_scene`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

from dogmflow.datasets.settings import parse_sets
from dogmflow.datasets.shards import store_grid
from dogmflow.datasets.synthetic.config import TOPOLOGIES

from .argtypes import nonnegative_int, positive_float, positive_int
from .config_args import add_config_args, config_doc, stage_config


def dogm_config(args: argparse.Namespace):
    """The DOGM config: defaults < ``--config`` < the flags < ``--set``."""
    from dogmflow.dogm_filter.config import DogmConfig

    def flags(base: DogmConfig) -> dict:
        out = {
            k: v
            for k, v in (("n_particles", args.particles), ("n_births", args.births), ("seed", args.seed))
            if v is not None
        }
        if args.extent is not None or args.resolution is not None:
            resolution = args.resolution if args.resolution is not None else base.resolution
            extent = args.extent if args.extent is not None else base.rows * base.resolution
            cells = int(round(extent / resolution))
            if cells < 1:
                raise SystemExit(f"error: --extent {extent} at --resolution {resolution} gives no cell")
            out.update(rows=cells, cols=cells, resolution=resolution)
        return out

    return stage_config(args, "dogm", DogmConfig, flags)


def cmd_synth(args: argparse.Namespace) -> int:
    from dogmflow.datasets.synthetic import SynthConfig, generate_world

    cfg = SynthConfig.small() if args.small else SynthConfig()
    if args.topologies:
        names = [t for name in args.topologies for t in (TOPOLOGIES if name == "all" else (name,))]
        cfg = dataclasses.replace(cfg, topologies=tuple(names))
    summary = generate_world(args.out, n_scenes=args.scenes, seed=args.seed, cfg=cfg, workers=args.workers)
    print(
        f"wrote {len(summary.scenes)} scenes to {summary.dataroot} (version "
        f"{summary.version}) in {summary.seconds:.1f} s, "
        f"{summary.bytes_on_disk / 1e6:.1f} MB; splits {summary.splits}"
    )
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from dogmflow.datasets.open import open_adapter

    from ..overview import inspect_split

    adapter = open_adapter(args.dataset, args.dataroot, args.version)
    failures = []
    for split in [args.split] if args.split else adapter.splits():
        if not adapter.scene_names(split):
            print(f"split {split}: no scene")
            continue
        failures += inspect_split(adapter, split, args.out)[1]
    return 1 if failures and not args.allow_failures else 0


def cmd_dogm(args: argparse.Namespace) -> int:
    from dogmflow.datasets.open import open_adapter
    from dogmflow.dogm_filter.filter_scene import run_scene

    cfg = dogm_config(args)
    scene = open_adapter(args.dataset, args.dataroot, args.version).load_scene(args.scene)
    run = run_scene(scene, args.out, cfg, keyframes_only=args.keyframes_only)
    print(
        f"DOGM of {scene.name}: {run.n_frames} sweeps in {run.seconds:.1f} s "
        f"({1e3 * run.seconds / max(run.n_frames, 1):.0f} ms/sweep incl. I/O and pictures); "
        f"{run.n_written} frames in {args.out}/frames, pictures in {args.out}/png, GIF {run.gif}"
    )
    return 0


def print_stage(report) -> None:
    for name, why in report.failed.items():
        print(f"FAILED {name}: {why}")
    for problem in report.problems:
        print(f"PROBLEM {problem}")


def cmd_frames(args: argparse.Namespace) -> int:
    from ..stages.frames import run_frames

    report = run_frames(
        args.dataset,
        args.dataroot,
        args.version,
        args.out,
        dogm_config(args),
        workers=args.workers,
        rebuild=args.rebuild,
        backend=args.backend,
        address=args.address,
    )
    print(
        f"frames: {len(report.done)} scenes done, {len(report.skipped)} "
        f"already complete, {len(report.failed)} failed -> {args.out}"
    )
    print_stage(report)
    return 0 if report.ok else 1


def shards_settings(args: argparse.Namespace):
    """(ShardsSettings, the sample grid): defaults < ``--config`` < the flags < ``--set``. Without
    a grid from any of them, the existing store's grid, else the paper's."""
    from ..run_config import ShardsSettings
    from ..sample_store import is_existing_store

    names = ("flow", "workers", "backend", "address", "cells", "cell_m")
    flags = {k: getattr(args, k) for k in names if getattr(args, k) is not None}
    cfg = stage_config(args, "shards", ShardsSettings, lambda _: flags)
    said = config_doc(args, "shards")[0]
    overrides = {k.removeprefix("shards."): v for k, v in parse_sets(args.set).items()}
    if not ({"cells", "cell_m"} & (set(flags) | set(said) | set(overrides))) and is_existing_store(args.out):
        return cfg, store_grid(args.out)
    return cfg, cfg.grid


def cmd_shards(args: argparse.Namespace) -> int:
    from ..stages.shards import run_shards

    cfg, grid = shards_settings(args)
    report = run_shards(
        args.frames,
        args.out,
        flow=cfg.flow,
        workers=cfg.workers,
        rebuild=args.rebuild,
        backend=cfg.backend,
        address=cfg.address,
        s_source=args.s_source,
        grid=grid,
    )
    print(
        f"shards: {len(report.done)} scenes written, {len(report.skipped)} already complete, "
        f"{len(report.failed)} failed; {report.summary['samples']} samples in {args.out}; "
        f"verify {'OK' if not report.problems else 'FAILED'}"
    )
    print_stage(report)
    return 0 if report.ok else 1


def cmd_verify(args: argparse.Namespace) -> int:
    import zarr

    from ..verify import open_sample_store, verify_store

    expected = None
    if args.expected:
        with open(args.expected) as f:
            expected = json.load(f)
    if os.path.isdir(args.store):
        open_sample_store(args.store)  # an empty or foreign folder: one error line naming it
        if expected is None:  # the manifest the shards stage left in the root attributes, if any
            expected = zarr.open_group(args.store, mode="r").attrs.get("manifest")
    report = verify_store(args.store, expected)
    for key, n in report.counts.items():
        print(f"{key:<32}{n:>6} samples")
    print(
        f"{sum(report.counts.values())} samples in {len(report.counts)} scenes; "
        + ", ".join(f"{split} {size / 1e6:.1f} MB" for split, size in report.bytes_per_split.items())
    )
    if report.balance:
        print(
            "class balance (share of cells): "
            + ", ".join(f"{k} {100 * v:.2f} %" for k, v in report.balance.items())
        )
    for problem in report.problems:
        print(f"PROBLEM {problem}")
    print("verify: OK" if report.ok else f"verify: FAILED ({len(report.problems)} problems)")
    return 0 if report.ok else 1


def dataset_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataroot", required=True, help="as nuscenes-devkit takes it")
    p.add_argument(
        "--version", required=True, help="table folder, e.g. v1.0-mini, v1.0-trainval, v1.01-train"
    )
    p.add_argument("--dataset", choices=("nuscenes", "lyft"), default="nuscenes")


def dogm_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--particles", type=positive_int, help="persistent particles (default 10^6)")
    p.add_argument("--births", type=positive_int, help="newborn particles per sweep (default 10^5)")
    p.add_argument("--extent", type=positive_float, help="grid side, m (default 100)")
    p.add_argument("--resolution", type=positive_float, help="cell size, m (default 0.1)")
    p.add_argument("--seed", type=nonnegative_int, help="particle RNG seed (default 0)")
    add_config_args(p, "dogm", "DogmConfig")


def backend_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=positive_int, default=2, help="worker processes (one scene each)")
    p.add_argument(
        "--backend", choices=("local", "ray"), default="local", help="worker processes here, or Ray tasks"
    )
    p.add_argument("--address", help="Ray cluster: 'auto' or HOST:PORT (default: start a local instance)")


def add_commands(sub) -> None:
    p = sub.add_parser("synth", help="write a synthetic world as a nuScenes dataroot, with exact truth")
    p.add_argument("--out", required=True, help="output dataroot")
    p.add_argument("--scenes", type=positive_int, default=2, help="number of 20 s scenes")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="the same seed gives the same bytes")
    p.add_argument("--workers", type=positive_int, default=2, help="worker processes (one scene each)")
    p.add_argument("--small", action="store_true", help="6 s scenes, 360 rays per ring: for quick tests")
    p.add_argument(
        "--topologies",
        nargs="+",
        choices=("crossing", *TOPOLOGIES, "all"),
        help="street topologies, scene i takes the (i mod n)-th (default: crossing, the four-way "
        "intersection with the street cases); 'all' is every procedural one",
    )
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser(
        "inspect", help="load a dataset through dogmflow's adapters; print a summary and draw overviews"
    )
    dataset_args(p)
    p.add_argument("--split", help="split to read (default: every split)")
    p.add_argument("--out", help="folder for overview PNGs")
    p.add_argument("--allow-failures", action="store_true", help="exit 0 even if some scenes were skipped")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("dogm", help="run the DOGM filter over one scene; write frames, PNGs and a GIF")
    dataset_args(p)
    p.add_argument("--scene", required=True, help="scene name, e.g. scene-0061")
    p.add_argument("--out", required=True)
    dogm_args(p)
    p.add_argument(
        "--keyframes-only",
        action="store_true",
        help="write .npz frames at keyframes only (pictures: every sweep)",
    )
    p.set_defaults(func=cmd_dogm)

    p = sub.add_parser(
        "frames", help="DOGM filter over every scene; keyframe DOGMs, rasters, poses and boxes"
    )
    dataset_args(p)
    p.add_argument("--out", required=True, help="FRAMES folder")
    p.add_argument("--rebuild", action="store_true", help="redo complete scenes too")
    backend_args(p)
    dogm_args(p)
    p.set_defaults(func=cmd_frames)

    p = sub.add_parser("shards", help="windows of keyframes -> verified Zarr v3 training samples")
    p.add_argument("--frames", required=True)
    p.add_argument("--out", required=True, help="STORE.zarr")
    p.add_argument("--rebuild", action="store_true")
    p.add_argument(
        "--flow",
        choices=("centroid", "rigid"),
        help="backward flow of the boxes (default: the paper's centroid)",
    )
    p.add_argument(
        "--s-source",
        choices=("lss", "gt", "auto"),
        default="auto",
        help="the S channel: the LSS output (every scene must have it), the ground-truth vehicle "
        "raster (a trivial D^veh: for ablations only), or auto (LSS where a scene has it, else gt)",
    )
    p.add_argument("--cells", type=positive_int, help="sample grid side, cells (paper: 240)")
    p.add_argument(
        "--cell-m",
        type=positive_float,
        help="cell edge, m (paper: 0.25 = 60 m; the CPU preset is --cells 120 --cell-m 0.5); "
        "no grid given here or in --config / --set: the existing store's grid, else the paper's",
    )
    backend_args(p)
    add_config_args(p, "shards", "shards")
    p.set_defaults(func=cmd_shards, workers=None, backend=None)  # unset: from --config, else the defaults

    p = sub.add_parser(
        "verify", help="check a sample store: schema, shapes, ranges, sums, NaN, flow off agents, counts"
    )
    p.add_argument("store", help="STORE.zarr")
    p.add_argument(
        "--expected", help='manifest JSON {"split/scene": n_samples} (default: the manifest in the store)'
    )
    p.set_defaults(func=cmd_verify)

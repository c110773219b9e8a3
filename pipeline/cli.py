"""The ``dogmflow`` command line. Each stage adds its subcommand here; ``dogmflow --help`` lists them."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections import Counter

log = logging.getLogger("dogmflow")


def _open_adapter(dataset: str, dataroot: str, version: str):
    from dogmflow.pipeline.stages import open_adapter

    return open_adapter(dataset, dataroot, version)


def _scene_summary(scene) -> dict:
    classes = Counter(b.agent_class.value for f in scene.keyframes for b in f.boxes)
    first = scene.keyframes[0] if scene.keyframes else scene.frames[0]
    sweep = first.load_lidar()
    return {
        "scene": scene.name,
        "frames": len(scene.frames),
        "keyframes": len(scene.keyframes),
        "duration_s": round(scene.duration_s, 2),
        "sweep_hz": round((len(scene.frames) - 1) / scene.duration_s, 2) if scene.duration_s else None,
        "cameras": len(first.cameras),
        "points_first_keyframe": int(sweep.points.shape[1]),
        "annotations": dict(sorted(classes.items())),
    }


def _print_summaries(rows: list[dict]) -> None:
    print(
        f"{'scene':<14}{'frames':>7}{'keyfr':>7}{'dur s':>7}"
        f"{'Hz':>6}{'cams':>5}{'points':>8}  annotations (all keyframes)"
    )
    for r in rows:
        print(
            f"{r['scene']:<14}{r['frames']:>7}{r['keyframes']:>7}{r['duration_s']:>7}{r['sweep_hz'] or 0:>6}"
            f"{r['cameras']:>5}{r['points_first_keyframe']:>8}  {r['annotations']}"
        )


def _inspect(adapter, split: str, out: str | None) -> tuple[list[dict], list]:
    """Load every scene of ``split``, print a summary, and write overview pictures to ``out``."""
    import cv2

    from dogmflow.datasets.adapter import SceneFailure, iter_scenes
    from dogmflow.datasets.errors import DatasetError
    from dogmflow.pipeline.overview import scene_overview

    rows, failures = [], []
    names = adapter.scene_names(split)
    # check_files: a scene with a missing sweep or image is skipped whole, before any work on it.
    for scene in iter_scenes(adapter, names, failures=failures, check_files=True):
        try:
            row = _scene_summary(scene)
            if out:
                os.makedirs(out, exist_ok=True)
                row["overview"] = os.path.join(out, f"overview_{scene.name}.png")
                cv2.imwrite(row["overview"], scene_overview(scene))
        except DatasetError as exc:  # a file that exists but is corrupt
            failures.append(SceneFailure(scene.name, str(exc), exc))
            continue
        rows.append(row)
    _print_summaries(rows)
    for failure in failures:
        print(f"SKIPPED {failure.scene}: {failure.reason}")
    return rows, failures


def cmd_synth(args: argparse.Namespace) -> int:
    from dogmflow.datasets.synthetic import SynthConfig, generate_world

    cfg = SynthConfig.small() if args.small else SynthConfig()
    summary = generate_world(args.out, n_scenes=args.scenes, seed=args.seed, cfg=cfg, workers=args.workers)
    print(
        f"wrote {len(summary.scenes)} scenes to {summary.dataroot} (version "
        f"{summary.version}) in {summary.seconds:.1f} s, "
        f"{summary.bytes_on_disk / 1e6:.1f} MB; splits {summary.splits}"
    )
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    adapter = _open_adapter(args.dataset, args.dataroot, args.version)
    split = args.split or adapter.splits()[0]
    _, failures = _inspect(adapter, split, args.out)
    return 1 if failures and not args.allow_failures else 0


def _dogm_config(args: argparse.Namespace):
    from dogmflow.dogm_filter.config import DogmConfig

    overrides = {
        k: v
        for k, v in (("n_particles", args.particles), ("n_births", args.births), ("seed", args.seed))
        if v is not None
    }
    if args.extent is not None or args.resolution is not None:
        resolution = args.resolution or DogmConfig.resolution
        cells = int(round((args.extent or DogmConfig.rows * DogmConfig.resolution) / resolution))
        overrides.update(rows=cells, cols=cells, resolution=resolution)
    return DogmConfig(**overrides)


def cmd_dogm(args: argparse.Namespace) -> int:
    from dogmflow.dogm_filter.run import run_scene

    adapter = _open_adapter(args.dataset, args.dataroot, args.version)
    scene = adapter.load_scene(args.scene)
    run = run_scene(scene, args.out, _dogm_config(args), keyframes_only=args.keyframes_only)
    print(
        f"DOGM of {scene.name}: {run.n_frames} sweeps in {run.seconds:.1f} s "
        f"({1e3 * run.seconds / max(run.n_frames, 1):.0f} ms/sweep incl. I/O and pictures); "
        f"{run.n_written} frames in {args.out}/frames, pictures in {args.out}/png, GIF {run.gif}"
    )
    return 0


def cmd_frames(args: argparse.Namespace) -> int:
    from dogmflow.pipeline.frames import is_complete
    from dogmflow.pipeline.runner import run_units
    from dogmflow.pipeline.stages import frames_job

    adapter = _open_adapter(args.dataset, args.dataroot, args.version)
    cfg = _dogm_config(args)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "frames_config.json"), "w") as f:
        json.dump(
            {
                "dataset": args.dataset,
                "dataroot": os.path.abspath(args.dataroot),
                "version": args.version,
                "dogm_config": cfg.to_dict(),
            },
            f,
            indent=1,
        )
    units, skipped = [], 0
    for split in adapter.splits():
        for scene in adapter.scene_names(split):
            if is_complete(args.out, scene) and not args.rebuild:
                skipped += 1
                continue
            units.append(
                (scene, (args.dataset, args.dataroot, args.version, scene, split, args.out, cfg.to_dict()))
            )
    results = run_units(
        frames_job, units, workers=args.workers, desc="frames", backend=args.backend, address=args.address
    )
    failed = [r for r in results if not r.ok]
    with open(os.path.join(args.out, "failures.json"), "w") as f:  # this run's per-scene report
        json.dump({r.name: r.detail for r in failed}, f, indent=1)
    print(
        f"frames: {len(results) - len(failed)} scenes done, {skipped} "
        f"already complete, {len(failed)} failed -> {args.out}"
    )
    for r in failed:
        print(f"FAILED {r.name}: {r.detail}")
    return 1 if failed else 0


def cmd_shards(args: argparse.Namespace) -> int:
    import zarr

    from dogmflow.pipeline.runner import run_units
    from dogmflow.pipeline.sequences import windows
    from dogmflow.pipeline.shards import create_store, store_config_changes, verify_store
    from dogmflow.pipeline.stages import frames_scenes, shards_config, shards_job

    scenes = frames_scenes(args.frames)
    if not scenes:
        print(f"error: no complete scenes in {args.frames}", file=sys.stderr)
        return 2
    first = next(iter(scenes.values()))
    config = shards_config(args.frames, scenes, args.flow)
    changed = store_config_changes(args.out, config)
    if changed and not args.rebuild:  # e.g. the LSS output arrived after the store was built
        print(
            f"error: {args.out} was built with another {', '.join(sorted(changed))}; "
            "rerun with --rebuild (rewrites every scene) or give a new --out",
            file=sys.stderr,
        )
        return 2
    create_store(args.out, dataset=first["dataset"], config=config)
    if changed:
        zarr.open_group(args.out, mode="r+").attrs["config"] = config
    root = zarr.open_group(args.out, mode="r")
    units, skipped = [], 0
    for scene, head in scenes.items():
        if not args.rebuild and head["split"] in root and scene in root[head["split"]]:
            skipped += 1
            continue
        units.append((scene, (args.frames, args.out, scene, head["split"], args.flow)))
    results = run_units(
        shards_job, units, workers=args.workers, desc="shards", backend=args.backend, address=args.address
    )
    manifest = {f"{h['split']}/{s}": len(windows(h["timestamps"])) for s, h in scenes.items()}
    failed = [r for r in results if not r.ok]
    attrs = zarr.open_group(args.out, mode="r+").attrs  # written by this process alone
    attrs["manifest"] = manifest
    attrs["failures"] = {r.name: r.detail for r in failed}
    for r in failed:
        print(f"FAILED {r.name}: {r.detail}")
    report = verify_store(
        args.out, {k: v for k, v in manifest.items() if k.split("/")[1] not in {r.name for r in failed}}
    )
    print(
        f"shards: {len(results) - len(failed)} scenes written, "
        f"{skipped} already complete, {len(failed)} failed; "
        f"{sum(report.counts.values())} samples in {args.out}; verify {'OK' if report.ok else 'FAILED'}"
    )
    for problem in report.problems:
        print(f"PROBLEM {problem}")
    return 0 if report.ok and not failed else 1


def cmd_verify(args: argparse.Namespace) -> int:
    import zarr

    from dogmflow.pipeline.shards import verify_store

    if args.expected:
        with open(args.expected) as f:
            expected = json.load(f)
    else:  # the manifest the shards stage left in the root attributes, if any
        expected = (
            zarr.open_group(args.store, mode="r").attrs.get("manifest") if os.path.isdir(args.store) else None
        )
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


def _dataset_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataroot", required=True, help="as nuscenes-devkit takes it")
    p.add_argument(
        "--version", required=True, help="table folder, e.g. v1.0-mini, v1.0-trainval, v1.01-train"
    )
    p.add_argument("--dataset", choices=("nuscenes", "lyft"), default="nuscenes")


def _dogm_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--particles", type=int, help="persistent particles (default 10^6)")
    p.add_argument("--births", type=int, help="newborn particles per sweep (default 10^5)")
    p.add_argument("--extent", type=float, help="grid side, m (default 100)")
    p.add_argument("--resolution", type=float, help="cell size, m (default 0.1)")
    p.add_argument("--seed", type=int, help="particle RNG seed (default 0)")


def _backend_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--backend", choices=("local", "ray"), default="local", help="worker processes here, or Ray tasks"
    )
    p.add_argument("--address", help="Ray cluster: 'auto' or HOST:PORT (default: start a local instance)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dogmflow", description="DOGM scene forecasting: from raw driving logs to a trained predictor."
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("synth", help="write a synthetic world as a nuScenes dataroot, with exact truth")
    p.add_argument("--out", required=True, help="output dataroot")
    p.add_argument("--scenes", type=int, default=2, help="number of 20 s scenes")
    p.add_argument("--seed", type=int, default=0, help="the same seed gives the same bytes")
    p.add_argument("--workers", type=int, default=2, help="worker processes (one scene each)")
    p.add_argument("--small", action="store_true", help="6 s scenes, 360 rays per ring: for quick tests")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser(
        "inspect", help="load a dataset through dogmflow's adapters; print a summary and draw overviews"
    )
    _dataset_args(p)
    p.add_argument("--split", help="split to read (default: the adapter's first)")
    p.add_argument("--out", help="folder for overview PNGs")
    p.add_argument("--allow-failures", action="store_true", help="exit 0 even if some scenes were skipped")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("dogm", help="run the DOGM filter over one scene; write frames, PNGs and a GIF")
    _dataset_args(p)
    p.add_argument("--scene", required=True, help="scene name, e.g. scene-0061")
    p.add_argument("--out", required=True)
    _dogm_args(p)
    p.add_argument(
        "--keyframes-only",
        action="store_true",
        help="write .npz frames at keyframes only (pictures: every sweep)",
    )
    p.set_defaults(func=cmd_dogm)

    p = sub.add_parser(
        "frames", help="DOGM filter over every scene; keyframe DOGMs, rasters, poses and boxes"
    )
    _dataset_args(p)
    p.add_argument("--out", required=True, help="FRAMES folder")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--rebuild", action="store_true", help="redo complete scenes too")
    _backend_args(p)
    _dogm_args(p)
    p.set_defaults(func=cmd_frames)

    p = sub.add_parser("shards", help="windows of keyframes -> verified Zarr v3 training samples")
    p.add_argument("--frames", required=True)
    p.add_argument("--out", required=True, help="STORE.zarr")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--rebuild", action="store_true")
    p.add_argument(
        "--flow",
        choices=("centroid", "rigid"),
        default="centroid",
        help="backward flow of the boxes (paper: centroid)",
    )
    _backend_args(p)
    p.set_defaults(func=cmd_shards)

    p = sub.add_parser(
        "verify", help="check a sample store: schema, shapes, ranges, sums, NaN, flow off agents, counts"
    )
    p.add_argument("store", help="STORE.zarr")
    p.add_argument(
        "--expected", help='manifest JSON {"split/scene": n_samples} (default: the manifest in the store)'
    )
    p.set_defaults(func=cmd_verify)

    from dogmflow.pipeline.demo import add_demo_command
    from dogmflow.pipeline.eval_cli import add_eval_commands
    from dogmflow.pipeline.lss_stage import add_lss_commands
    from dogmflow.pipeline.model_cli import add_model_commands

    add_demo_command(sub)  # the whole pipeline on the synthetic world (demo.py)
    add_lss_commands(sub)  # train-lss, infer-lss (lss_stage.py)
    add_model_commands(sub)  # train, predict, model-summary (model_cli.py)
    add_eval_commands(sub)  # evaluate, ablate (eval_cli.py)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return int(args.func(args) or 0)
    except Exception as exc:  # a clean message for known input errors; tracebacks with -v
        from dogmflow.datasets.errors import DatasetError

        if isinstance(exc, DatasetError) and not args.verbose:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())

"""The shards stage (``dogmflow shards``): windows of the complete frames scenes -> the sample store.

:func:`run_shards` skips the scenes already in the store (resumption), builds each of the others
(:func:`pipeline.labels.windows.build_scene_samples`) and writes it (:mod:`pipeline.sample_store`)
as an independent unit (:func:`pipeline.executor.run_units`: a failing scene is reported and the
others go on), then verifies the store (:func:`pipeline.verify.verify_store`), and returns a
:class:`StageReport` (its ``summary``: ``samples`` in the verified store). The per-scene job is a
top-level function: it goes to worker processes.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Callable

from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.frames_store import complete_scenes, describe_s_source
from dogmflow.datasets.grid import SAMPLE_GRID, GridSpec
from dogmflow.datasets.locks import exclusive_writer

from ..executor import UnitResult, run_units
from .report import StageReport

log = logging.getLogger(__name__)


def shards_job(
    frames_dir: str,
    store: str,
    scene: str,
    split: str,
    flow_mode: str,
    s_source: str = "auto",
    grid: GridSpec = SAMPLE_GRID,
) -> int:
    from ..labels.windows import build_scene_samples
    from ..sample_store import write_scene

    skipped: dict = {}  # windows across a filter reset, kept in the scene's attributes
    samples = build_scene_samples(
        frames_dir, scene, flow_mode=flow_mode, grid=grid, s_source=s_source, report=skipped
    )
    write_scene(store, split, scene, samples, attrs=skipped)
    return len(samples["meta"])


def shards_config(frames_dir: str, scenes: dict, flow_mode: str, grid: GridSpec = SAMPLE_GRID) -> dict:
    """The config a sample store built from ``frames_dir`` records (root attribute ``config``)."""
    first = next(iter(scenes.values()))
    return {
        "flow_mode": flow_mode,
        "grid": grid.to_dict(),
        "s_source": describe_s_source(frames_dir, list(scenes)),
        "dogm_config": first["dogm_config"],
        "frames": os.path.abspath(frames_dir),
    }


def shards_need_rebuild(
    frames_dir: str, store: str, flow_mode: str = "centroid", grid: GridSpec = SAMPLE_GRID
) -> bool:
    """Whether ``store`` was built from another S source, flow or grid than ``frames_dir`` and the
    settings give now (e.g. the LSS output arrived after the store was built)."""
    from ..sample_store import store_config_changes

    scenes = complete_scenes(frames_dir)
    config = shards_config(frames_dir, scenes, flow_mode, grid) if scenes else {}
    return bool(scenes) and bool(store_config_changes(store, config))


def run_shards(
    frames_dir: str,
    out: str,
    flow: str = "centroid",
    workers: int = 2,
    rebuild: bool = False,
    backend: str = "local",
    address: str | None = None,
    on_result: Callable[[UnitResult], None] | None = None,
    s_source: str = "auto",
    grid: GridSpec = SAMPLE_GRID,
) -> StageReport:
    """Windows of the complete frames scenes -> the Zarr v3 sample store ``out``, then verify.

    ``grid``: the sample grid, by default the paper's 240 x 240 cells of 0.25 m (60 m). A store
    holds one grid (root attribute ``grid``); another grid than the store's needs ``rebuild``.

    ``s_source``: the S channel from the LSS output (``"lss"``: every scene must have it), the
    ground-truth vehicle raster (``"gt"``), or the LSS output where a scene has it (``"auto"``).

    Scenes already in the store are skipped unless ``rebuild``. A store built with another S
    source, flow or grid is refused (:class:`DatasetError`) unless ``rebuild``. The store's root
    attributes get the ``manifest`` (samples expected per ``split/scene``) and this run's ``failures``.
    A frames store whose scenes differ in their DOGM settings is refused; a second writer of the
    same store is refused while the first runs.
    """
    scenes = complete_scenes(frames_dir)
    if not scenes:
        raise DatasetError("no complete scenes in the frames store (run dogmflow frames)", path=frames_dir)
    _check_one_dogm_config(frames_dir, scenes)
    store = os.path.realpath(out)  # one lock for one store, however its path is spelled
    os.makedirs(os.path.dirname(store), exist_ok=True)
    with exclusive_writer(store + ".lock", "this sample store"):
        return _write_shards(
            frames_dir, out, scenes, flow, workers, rebuild, backend, address, on_result, s_source, grid
        )


def _check_one_dogm_config(frames_dir: str, scenes: dict[str, dict]) -> None:
    """Refuse a frames store whose scenes were filtered with different DOGM settings (a resumed
    ``frames`` run with other settings): one store of samples has one DOGM."""
    first_name, first = next(iter(scenes.items()))
    for name, other in scenes.items():
        ours, theirs = first["dogm_config"], other["dogm_config"]
        keys = [k for k in sorted(set(ours) | set(theirs)) if ours.get(k) != theirs.get(k)]
        if keys:
            raise DatasetError(
                f"the frames store mixes DOGM settings: {name} differs from {first_name} in "
                f"{', '.join(keys)}; rebuild it with one configuration (dogmflow frames --rebuild)",
                path=frames_dir,
            )


def _write_shards(
    frames_dir: str,
    out: str,
    scenes: dict[str, dict],
    flow: str,
    workers: int,
    rebuild: bool,
    backend: str,
    address: str | None,
    on_result: Callable[[UnitResult], None] | None,
    s_source: str,
    grid: GridSpec,
) -> StageReport:
    """:func:`run_shards` after its checks, while it holds the store's lock."""
    import zarr

    from ..labels.windows import expected_samples, s_source_config
    from ..sample_store import create_store, store_config_changes
    from ..verify import verify_store

    first = next(iter(scenes.values()))
    config = shards_config(frames_dir, scenes, flow, grid)
    config["s_source"] = s_source_config(config["s_source"], s_source)
    changed = store_config_changes(out, config)
    if changed and not rebuild:
        raise DatasetError(
            f"the store was built with another {', '.join(sorted(changed))}; "
            "rerun with --rebuild (rewrites every scene) or give a new --out",
            path=out,
        )
    # the manifest goes in before the first scene (a killed run's store is visibly incomplete), and
    # create_store removes the temporary folders of dead writers
    manifest = {f"{h['split']}/{s}": expected_samples(frames_dir, s) for s, h in scenes.items()}
    create_store(out, dataset=first["dataset"], config=config, grid=grid, manifest=manifest)
    if changed:
        zarr.open_group(out, mode="r+").attrs.update({"config": config, "grid": grid.to_dict()})
    root = zarr.open_group(out, mode="r")
    report = StageReport("shards", out)
    units = []
    for scene, head in scenes.items():
        if not rebuild and head["split"] in root and scene in root[head["split"]]:
            report.skipped.append(scene)
            continue
        units.append((scene, (frames_dir, out, scene, head["split"], flow, s_source, grid)))
    results = run_units(
        shards_job,
        units,
        workers=workers,
        desc="shards",
        backend=backend,
        address=address,
        on_result=on_result,
    )
    report.done = [r.name for r in results if r.ok]
    report.failed = {r.name: r.detail for r in results if not r.ok}
    expected = {k: v for k, v in manifest.items() if k.split("/")[1] not in report.failed}
    for scene in report.failed:
        group = os.path.join(out, scenes[scene]["split"], scene)
        if rebuild and changed:  # its old group holds another configuration's samples: it goes
            shutil.rmtree(group, ignore_errors=True)
        elif os.path.isdir(group):  # the same settings' samples from before: they stay, and count
            key = f"{scenes[scene]['split']}/{scene}"
            expected[key] = int(zarr.open_group(group, mode="r").attrs.get("n_samples", 0))
    attrs = zarr.open_group(out, mode="r+").attrs  # written by this process alone
    attrs["manifest"] = manifest
    attrs["failures"] = report.failed
    verified = verify_store(out, expected)
    report.summary["samples"] = sum(verified.counts.values())
    if verified.skipped_at_resets:
        log.info("shards: %d windows span a DOGM filter reset and were skipped", verified.skipped_at_resets)
    report.problems.extend(verified.problems)
    return report

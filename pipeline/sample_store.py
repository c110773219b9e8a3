"""Writing the Zarr v3 sample store (schema: :mod:`datasets.shards`; its checker: :mod:`pipeline.verify`).

A scene's samples are written by one worker into ``<split>/.<scene>.partial-<pid>`` and renamed
to ``<split>/<scene>`` only when every array is complete, so a killed run leaves nothing that a
reader would take for data, and a rerun simply writes the scene again. The run first records the
manifest (every scene it will write, :func:`begin_run`), so a store whose run died is visibly
incomplete, and removes the temporary folders of writers that are no longer running.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import socket

import numpy as np

from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.grid import SAMPLE_GRID, GridSpec
from dogmflow.datasets.names import plain_name
from dogmflow.datasets.provenance import code_version
from dogmflow.datasets.publish import publish_folder
from dogmflow.datasets.shards import (
    INPUT_CHANNELS,
    OGM_CHANNELS,
    SCHEMA_VERSION,
    UNITS,
    array_specs,
    open_store,
    store_grid,
)

log = logging.getLogger(__name__)
PARTIAL = ".partial-"
#: ``.<scene>.partial-<pid>@<host>``: the host, so that a run on one node of a cluster never takes
#: a live writer on another node (same shared folder, another PID space) for a dead one.
PARTIAL_NAME = re.compile(r"^\.(?P<scene>.+)\.partial-(?P<pid>\d+)(?:@(?P<host>[^/]+))?$")


def is_existing_store(path: str) -> bool:
    """Whether ``path`` holds a store (``zarr.json``); absent or empty, False. A folder of other
    files (a dataroot given as ``--out``) is a :class:`DatasetError`: no store is written into it."""
    if os.path.isfile(os.path.join(path, "zarr.json")):
        return True
    if os.path.isdir(path) and os.listdir(path):
        raise DatasetError(
            "is a folder with other files and no zarr.json, not a sample store: refusing to write a "
            "store into it (give a new --out)",
            path=path,
        )
    return False


def create_store(
    path: str,
    dataset: str,
    config: dict,
    grid: GridSpec = SAMPLE_GRID,
    splits=("train", "val"),
    manifest: dict[str, int] | None = None,
) -> None:
    """Create the root group with its attributes and the split groups (no-op if it exists).

    :param manifest: ``{"split/scene": n_samples}`` of every scene to be written, recorded now
        (see :func:`begin_run`); without it a reader takes the store for incomplete.
    """
    import zarr

    if is_existing_store(path):
        open_store(path)  # refuses a store of another schema
        if manifest is not None:
            begin_run(path, manifest)
        return
    root = zarr.open_group(path, mode="w", zarr_format=3)
    root.attrs.update(
        {
            "schema_version": SCHEMA_VERSION,
            "grid": grid.to_dict(),
            "input_channels": list(INPUT_CHANNELS),
            "ogm_channels": list(OGM_CHANNELS),
            "units": UNITS,
            "dataset": dataset,
            "config": config,
            "code_version": code_version(),
        }
    )
    for split in splits:
        root.create_group(split)
    if manifest is not None:
        root.attrs["manifest"] = {k: int(v) for k, v in manifest.items()}


def begin_run(path: str, manifest: dict[str, int]) -> list[str]:
    """Start a shards run on an existing store: remove the temporary folders of dead writers and
    record ``manifest`` (``{"split/scene": n_samples}``, every scene this run expects) before the
    first scene is written, so that a run killed midway leaves a store that says it is incomplete.

    :return: the temporary folders removed.
    """
    import zarr

    removed = clean_dead_partials(path)
    root = zarr.open_group(path, mode="r+")
    for split in sorted({key.split("/", 1)[0] for key in manifest}):
        if split not in root:
            root.create_group(split)
    root.attrs["manifest"] = {k: int(v) for k, v in manifest.items()}
    return removed


def _pid_running(pid: int) -> bool:
    """True if a process ``pid`` exists on this machine (ours, or another user's)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def is_dead_writer(match: re.Match) -> bool:
    """A temporary folder's writer is known to be gone: made on this host, and its PID not running."""
    host = match["host"]
    return (host is None or host == socket.gethostname()) and not _pid_running(int(match["pid"]))


def clean_dead_partials(path: str) -> list[str]:
    """Remove ``<split>/.<scene>.partial-<pid>`` folders whose writer ``pid`` is not running
    (a killed run's leftovers), each with a log line; a running PID's folder is left alone.

    :return: the folders removed.
    """
    removed = []
    if not os.path.isdir(path):
        return removed
    for split in sorted(os.listdir(path)):
        split_dir = os.path.join(path, split)
        if not os.path.isdir(split_dir):
            continue
        for name in sorted(os.listdir(split_dir)):
            match = PARTIAL_NAME.match(name)
            if match is None or not is_dead_writer(match):
                continue
            folder = os.path.join(split_dir, name)
            shutil.rmtree(folder, ignore_errors=True)
            log.info(
                "removed %s: scene %s left incomplete by writer PID %s, which is no longer running",
                folder,
                match["scene"],
                match["pid"],
            )
            removed.append(folder)
    return removed


def store_config_changes(
    path: str, config: dict, keys=("flow_mode", "s_source", "grid", "dogm_config")
) -> set[str]:
    """Settings among ``keys`` whose value in the existing store at ``path`` differs from ``config``
    (empty when the store does not exist yet): its scenes were made another way."""
    import json

    import zarr

    if not is_existing_store(path):
        return set()
    root = zarr.open_group(path, mode="r")
    # the store's grid is its root attribute; a config without one means the paper's grid
    old = {**root.attrs.get("config", {}), "grid": store_grid(root).to_dict()}
    config = {"grid": SAMPLE_GRID.to_dict(), **config}
    canonical = lambda v: json.dumps(v, sort_keys=True)  # noqa: E731 (attrs come back from JSON)
    return {k for k in keys if canonical(old.get(k)) != canonical(config.get(k))}


def write_scene(
    path: str, split: str, scene: str, samples: dict[str, np.ndarray], attrs: dict | None = None
) -> str:
    """Write one scene's samples atomically; returns the final group path.

    :param samples: every array of :func:`datasets.shards.array_specs`, each ``[N, ...]``.
    :param attrs: more attributes of the scene group (e.g. ``windows_skipped_at_resets``).
    """
    import zarr
    from zarr.codecs import Crc32cCodec, ZstdCodec

    specs = array_specs(store_grid(path))
    n = {name: len(samples[name]) for name in specs if name in samples}
    missing = sorted(set(specs) - set(n))
    if missing or len(set(n.values())) != 1:
        raise ValueError(f"scene {scene}: arrays missing {missing} or sample counts differ {n}")
    count = next(iter(n.values()))
    split_dir = os.path.join(path, plain_name(split, "split", path=path))
    plain_name(scene, "scene", path=path)
    tmp = os.path.join(split_dir, f".{scene}{PARTIAL}{os.getpid()}@{socket.gethostname()}")
    shutil.rmtree(tmp, ignore_errors=True)
    group = zarr.open_group(tmp, mode="w", zarr_format=3)
    for name, (shape, dtype) in specs.items():
        data = np.asarray(samples[name])
        if data.shape[1:] != shape:
            raise ValueError(
                f"scene {scene}: {name} has per-sample shape {data.shape[1:]}, schema says {shape}"
            )
        if count:
            array = group.create_array(
                name,
                shape=(count,) + shape,
                chunks=(1,) + shape,
                shards=(count,) + shape,
                dtype=dtype,
                # CRC32C over each compressed chunk: a flipped bit fails that chunk's read
                compressors=(ZstdCodec(level=3, checksum=True), Crc32cCodec()),
                # every chunk is stored, zeros too: a missing shard file is then always an error
                config={"write_empty_chunks": True},
            )
            array[:] = data.astype(dtype)
    group.attrs.update({"scene": scene, "n_samples": int(count), **(attrs or {})})
    # --rebuild, or a rerun of a scene that did complete, replaces the old group
    return publish_folder(tmp, os.path.join(split_dir, scene), marker="zarr.json")

"""Writing the Zarr v3 sample store (schema: :mod:`datasets.shards`), ``dogmflow verify``, and
opening a store for training and scoring (:func:`open_sample_store`: verified first).

A scene's samples are written by one worker into ``<split>/.<scene>.partial-<pid>`` and renamed
to ``<split>/<scene>`` only when every array is complete, so a killed run leaves nothing that a
reader would take for data, and a rerun simply writes the scene again. The run first records the
manifest (every scene it will write, :func:`begin_run`), so a store whose run died is visibly
incomplete, and removes the temporary folders of writers that are no longer running.

Nothing corrupt passes :func:`verify_store`: every chunk is read (each carries a CRC32C, so a
flipped bit fails its read, named by array and chunk), every shard file the array's grid implies
must exist (Zarr would read a missing one as zeros), and every chunk must be in its shard's index.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import socket
from dataclasses import dataclass, field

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
    store_completeness,
    store_grid,
)

log = logging.getLogger(__name__)
PARTIAL = ".partial-"
#: ``.<scene>.partial-<pid>@<host>``: the host, so that a run on one node of a cluster never takes
#: a live writer on another node (same shared folder, another PID space) for a dead one.
_PARTIAL_NAME = re.compile(r"^\.(?P<scene>.+)\.partial-(?P<pid>\d+)(?:@(?P<host>[^/]+))?$")
#: Sharding index of one shard: (offset, nbytes) uint64 per inner chunk, then its CRC32C (4 bytes);
#: both all-ones for a chunk that was never written (Zarr v3 sharding codec, index at the end).
_INDEX_ENTRY_BYTES, _INDEX_CRC_BYTES, _EMPTY = 16, 4, np.uint64(2**64 - 1)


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


def open_sample_store(path: str, verify: bool | None = None):
    """The root group of a sample store; an empty or foreign folder is one error naming it.

    :param verify: True: read every chunk first (:func:`verify_store`): a store that fails,
        incomplete or with a missing or corrupt chunk, is a :class:`DatasetError` naming its first
        problems, before anything is trained or scored on it. Under torchrun,
        rank 0 alone reads it (the others read the same files). False: the user said
        ``--no-verify``, which is logged. None: the caller verified it, or reads one sample.
    """
    root = open_store(path)
    if verify and os.environ.get("RANK", "0") == "0":
        problems = verify_store(path).problems
        if problems:
            more = f" (and {len(problems) - 2} more)" if len(problems) > 2 else ""
            raise DatasetError(
                f"the store fails verification: {'; '.join(problems[:2])}{more}. Rebuild it "
                "(dogmflow shards), see dogmflow verify, or pass --no-verify to use it as it is",
                path=path,
            )
    elif verify is False:
        log.warning("%s: the store is used unverified (--no-verify): a bad chunk fails its batch only", path)
    return root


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


def _is_dead_writer(match: re.Match) -> bool:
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
            match = _PARTIAL_NAME.match(name)
            if match is None or not _is_dead_writer(match):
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


@dataclass
class VerifyReport:
    counts: dict[str, int] = field(default_factory=dict)  # "split/scene" -> samples
    problems: list[str] = field(default_factory=list)
    balance: dict[str, float] = field(default_factory=dict)  # share of cells per class
    bytes_per_split: dict[str, int] = field(default_factory=dict)
    skipped_at_resets: int = 0  # windows the shards stage left out because they span a filter reset

    @property
    def ok(self) -> bool:
        return not self.problems


def verify_store(path: str, expected: dict[str, int] | None = None, tol: float = 2e-3) -> VerifyReport:
    """Check schema, files, chunk checksums, shapes, dtypes, ranges, probability sums, NaN/inf,
    flow off agents, and counts.

    :param expected: ``{"split/scene": n_samples}``; missing or extra scenes and wrong counts are
        problems. Default: the store's own manifest (and its ``failures``); a store without one
        is a problem, since nothing then says it is complete.
    """
    report = VerifyReport()
    try:
        root = open_store(path)
    except DatasetError as exc:
        report.problems.append(str(exc))
        return report
    specs = array_specs(store_grid(root))
    cells: dict[str, int] = {}
    for split in sorted(root.group_keys()):
        split_dir = os.path.join(path, split)
        report.bytes_per_split[split] = sum(
            os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(split_dir) for f in fs
        )
        for name in sorted(os.listdir(os.path.join(path, split))):
            match = _PARTIAL_NAME.match(name)
            if match is None:
                continue
            pid = int(match["pid"])
            report.problems.append(
                f"{split}/{name}: an incomplete scene "
                + (
                    f"left by writer PID {pid}, which is gone: the next dogmflow shards removes it"
                    if _is_dead_writer(match)
                    else f"being written by PID {pid} (still running, or on host {match['host']})"
                )
            )
        for scene in sorted(k for k in root[split].group_keys() if not k.startswith(".")):
            key = f"{split}/{scene}"
            group = root[split][scene]
            report.skipped_at_resets += int(group.attrs.get("windows_skipped_at_resets", 0))
            try:
                report.counts[key] = _verify_scene(
                    group, os.path.join(split_dir, scene), key, specs, tol, report.problems, cells
                )
            except Exception as exc:  # a corrupt shard: name it, go on with the others
                report.problems.append(f"{key}: cannot be read ({type(exc).__name__}: {exc})")
    report.balance = {
        k: cells[k] / cells[k + " cells"] for k in cells if not k.endswith(" cells") and cells[k + " cells"]
    }
    if expected is None:
        report.problems.extend(f"incomplete store: {p}" for p in store_completeness(root))
    else:
        for key in sorted(set(expected) | set(report.counts)):
            have, want = report.counts.get(key), expected.get(key)
            if have == want:
                continue
            if have is None:
                report.problems.append(f"{key}: missing from the store, the manifest says {want} samples")
            elif want is None:
                report.problems.append(f"{key}: {have} samples in the store, but not in the manifest")
            else:
                report.problems.append(f"{key}: {have} samples in the store, the manifest says {want}")
    return report


def _missing_files(array, array_dir: str) -> list[str]:
    """Shard files the array's grid implies that are not on disk, and chunks absent from the index
    of a shard that is there: Zarr reads both as zeros without complaint."""
    meta = array.metadata
    shard_shape = tuple(array.shards or array.chunks)
    inner = int(np.prod([s // c for s, c in zip(shard_shape, array.chunks)]))
    out = []
    for coords in meta.chunk_grid.all_chunk_coords(array.shape):
        key = meta.chunk_key_encoding.encode_chunk_key(coords)
        file = os.path.join(array_dir, *key.split("/"))
        if not os.path.isfile(file):
            out.append(f"shard file {key} is missing")
            continue
        if array.shards is None:
            continue
        size = inner * _INDEX_ENTRY_BYTES + _INDEX_CRC_BYTES
        with open(file, "rb") as f:
            if os.path.getsize(file) < size:
                out.append(f"shard file {key} is shorter than its index")
                continue
            f.seek(-size, os.SEEK_END)
            index = np.frombuffer(f.read(size - _INDEX_CRC_BYTES), "<u8").reshape(inner, 2)
        empty = np.flatnonzero((index == _EMPTY).all(axis=1))
        if len(empty):
            out.append(f"shard file {key} lacks chunks {', '.join(map(str, empty[:5]))}")
    return out


def _read_array(array, key: str, name: str, n: int, problems: list[str]) -> np.ndarray | None:
    """The whole array, or None after naming each chunk (= sample) whose read fails its checksum."""
    try:
        return np.asarray(array[:])
    except Exception:  # find which chunks: one sample per chunk
        for i in range(n):
            try:
                array[i]
            except Exception as exc:
                problems.append(
                    f"{key}/{name}: chunk {i} (sample {i}) is corrupt ({type(exc).__name__}: {exc})"
                )
        return None


def _samples(bad: np.ndarray) -> str:
    """'samples 3, 7' for a per-sample boolean array (the first few)."""
    idx = np.flatnonzero(bad)
    return "samples " + ", ".join(str(i) for i in idx[:5]) + (" ..." if len(idx) > 5 else "")


def _verify_scene(
    group, scene_dir: str, key: str, specs: dict, tol: float, problems: list[str], balance: dict
) -> int:
    n = int(group.attrs["n_samples"])
    if n == 0:
        return 0
    data = {}
    for name, (shape, dtype) in specs.items():
        if name not in group:
            problems.append(f"{key}: array {name} is missing")
            continue
        array = group[name]
        if tuple(array.shape) != (n,) + shape or str(array.dtype) != dtype:
            problems.append(
                f"{key}/{name}: shape {array.shape} {array.dtype}, schema says {(n,) + shape} {dtype}"
            )
        gaps = _missing_files(array, os.path.join(scene_dir, name))
        problems.extend(f"{key}/{name}: {gap} (it would read as zeros)" for gap in gaps)
        values = _read_array(array, key, name, n, problems)
        if values is not None and not gaps:
            data[name] = values
    per_sample = lambda x, reduce: reduce(x.reshape(n, -1), axis=1)  # noqa: E731
    for name in ("inputs", "fut_flow", "fut_ogm"):
        if name in data:
            bad = ~per_sample(np.isfinite(data[name].astype(np.float32)), np.all)
            if bad.any():
                problems.append(f"{key}/{name}: NaN or inf in {_samples(bad)}")
    if "inputs" in data:
        x = data["inputs"].astype(np.float32)
        probs = x[:, :, [0, 1, 2, 5]]
        bad = (per_sample(probs, np.min) < -tol) | (per_sample(probs, np.max) > 1 + tol)
        if bad.any():
            problems.append(f"{key}/inputs: probabilities outside [0, 1] in {_samples(bad)}")
        bad = per_sample(x[:, :, :3].sum(axis=2), np.max) > 1 + 3 * tol
        if bad.any():
            problems.append(f"{key}/inputs: O_unk + O_stat + O_dyn above 1 in {_samples(bad)}")
    if "fut_ogm" in data:
        ogm = data["fut_ogm"].astype(np.float32)
        bad = (
            (per_sample(ogm, np.min) < -tol)
            | (per_sample(ogm, np.max) > 1 + tol)
            | (per_sample(ogm.sum(axis=2), np.max) > 1 + 3 * tol)
        )
        if bad.any():
            problems.append(f"{key}/fut_ogm: not probabilities (range or sum) in {_samples(bad)}")
    for name in ("det", "det_dyn_class", "fut_veh", "fut_veh_dyn", "fut_flow_valid", "fut_ped", "fut_cyc"):
        if name in data:
            bad = per_sample(data[name], np.max) > 1
            if bad.any():
                problems.append(f"{key}/{name}: labels other than 0/1 in {_samples(bad)}")
    for name, what in (("fut_veh_dyn", "dynamic vehicle cells"), ("fut_flow_valid", "defined-flow cells")):
        if name in data and "fut_veh" in data:
            bad = per_sample(data[name] > data["fut_veh"], np.any)
            if bad.any():
                problems.append(f"{key}/{name}: {what} off vehicles in {_samples(bad)}")
    if "fut_flow" in data and "fut_veh" in data:
        off = np.broadcast_to((data["fut_veh"] == 0)[:, :, None], data["fut_flow"].shape)
        bad = per_sample(np.where(off, np.abs(data["fut_flow"].astype(np.float32)), 0), np.max) > 0
        if bad.any():
            problems.append(f"{key}/fut_flow: flow off agents in {_samples(bad)}")
    # class balance: cells per class, summed (shares are computed by the caller)
    for label, array, sl in (
        ("vehicle", "fut_veh", np.s_[:]),
        ("dynamic agent at t", "det", np.s_[:, 1]),
        ("pedestrian", "fut_ped", np.s_[:, :, 0]),
        ("cyclist", "fut_cyc", np.s_[:, :, 0]),
    ):
        if array in data:
            part = data[array][sl]
            balance[label] = balance.get(label, 0) + int(part.sum())
            balance[label + " cells"] = balance.get(label + " cells", 0) + int(part.size)
    return n

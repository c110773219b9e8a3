"""Checking a sample store (``dogmflow verify``), and opening one for training and scoring.

Nothing corrupt passes :func:`verify_store`: every chunk is read (each carries a CRC32C, so a
flipped bit fails its read, named by array and chunk), every shard file the array's grid implies
must exist (Zarr would read a missing one as zeros), and every chunk must be in its shard's index;
a scene left incomplete by a writer is named, with whether that writer still runs.
:func:`open_sample_store` runs it before anything is trained or scored on a store.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field

import numpy as np

from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.shards import array_specs, open_store, store_completeness, store_grid

from .sample_store import PARTIAL_NAME, is_dead_writer

log = logging.getLogger(__name__)
#: Sharding index of one shard: (offset, nbytes) uint64 per inner chunk, then its CRC32C (4 bytes);
#: both all-ones for a chunk that was never written (Zarr v3 sharding codec, index at the end).
_INDEX_ENTRY_BYTES, _INDEX_CRC_BYTES, _EMPTY = 16, 4, np.uint64(2**64 - 1)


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
            match = PARTIAL_NAME.match(name)
            if match is None:
                continue
            pid = int(match["pid"])
            report.problems.append(
                f"{split}/{name}: an incomplete scene "
                + (
                    f"left by writer PID {pid}, which is gone: the next dogmflow shards removes it"
                    if is_dead_writer(match)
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

"""Writing the Zarr v3 sample store (schema: :mod:`datasets.shards`), and ``dogmflow verify``.

A scene's samples are written by one worker into ``<split>/.<scene>.partial-<pid>`` and renamed
to ``<split>/<scene>`` only when every array is complete, so a killed run leaves nothing that a
reader would take for data, and a rerun simply writes the scene again.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass, field

import numpy as np

from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.grid import SAMPLE_GRID, GridSpec
from dogmflow.datasets.shards import (
    INPUT_CHANNELS,
    OGM_CHANNELS,
    SCHEMA_VERSION,
    UNITS,
    array_specs,
    open_store,
)

PARTIAL = ".partial-"


def code_version() -> str:
    """``git describe`` of the checkout if there is one, else the package version."""
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        return subprocess.run(
            ["git", "describe", "--always", "--dirty"],
            cwd=here,
            capture_output=True,
            text=True,
            check=True,
            timeout=5,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        from importlib.metadata import version

        return version("dogmflow")


def create_store(
    path: str, dataset: str, config: dict, grid: GridSpec = SAMPLE_GRID, splits=("train", "val")
) -> None:
    """Create the root group with its attributes and the split groups (no-op if it exists)."""
    import zarr

    if os.path.isdir(path):
        open_store(path)  # refuses a store of another schema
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


def store_config_changes(path: str, config: dict, keys=("flow_mode", "s_source")) -> set[str]:
    """Settings among ``keys`` whose value in the existing store at ``path`` differs from ``config``
    (empty when the store does not exist yet): its scenes were made another way."""
    import json

    import zarr

    if not os.path.isdir(path):
        return set()
    old = zarr.open_group(path, mode="r").attrs.get("config", {})
    canonical = lambda v: json.dumps(v, sort_keys=True)  # noqa: E731 (attrs come back from JSON)
    return {k for k in keys if canonical(old.get(k)) != canonical(config.get(k))}


def write_scene(path: str, split: str, scene: str, samples: dict[str, np.ndarray]) -> str:
    """Write one scene's samples atomically; returns the final group path.

    :param samples: every array of :func:`datasets.shards.array_specs`, each ``[N, ...]``.
    """
    import zarr
    from zarr.codecs import ZstdCodec

    specs = array_specs()
    n = {name: len(samples[name]) for name in specs if name in samples}
    missing = sorted(set(specs) - set(n))
    if missing or len(set(n.values())) != 1:
        raise ValueError(f"scene {scene}: arrays missing {missing} or sample counts differ {n}")
    count = next(iter(n.values()))
    split_dir = os.path.join(path, split)
    tmp = os.path.join(split_dir, f".{scene}{PARTIAL}{os.getpid()}")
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
                compressors=ZstdCodec(level=3),
            )
            array[:] = data.astype(dtype)
    group.attrs.update({"scene": scene, "n_samples": int(count)})
    final = os.path.join(split_dir, scene)
    if os.path.isdir(final):
        shutil.rmtree(final)  # --rebuild, or a rerun of a scene that did complete
    os.replace(tmp, final)
    return final


@dataclass
class VerifyReport:
    counts: dict[str, int] = field(default_factory=dict)  # "split/scene" -> samples
    problems: list[str] = field(default_factory=list)
    balance: dict[str, float] = field(default_factory=dict)  # share of cells per class
    bytes_per_split: dict[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems


def verify_store(path: str, expected: dict[str, int] | None = None, tol: float = 2e-3) -> VerifyReport:
    """Check schema, shapes, dtypes, ranges, probability sums, NaN/inf, flow off agents, counts.

    :param expected: ``{"split/scene": n_samples}`` from the manifest; missing or extra scenes
        and wrong counts are problems.
    """
    report = VerifyReport()
    try:
        root = open_store(path)
    except DatasetError as exc:
        report.problems.append(str(exc))
        return report
    specs = array_specs()
    cells: dict[str, int] = {}
    for split in sorted(root.group_keys()):
        split_dir = os.path.join(path, split)
        report.bytes_per_split[split] = sum(
            os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(split_dir) for f in fs
        )
        for name in sorted(os.listdir(os.path.join(path, split))):
            if PARTIAL in name:
                report.problems.append(f"{split}/{name}: an incomplete scene left by an interrupted run")
        for scene in sorted(k for k in root[split].group_keys() if not k.startswith(".")):
            key = f"{split}/{scene}"
            try:
                report.counts[key] = _verify_scene(
                    root[split][scene], key, specs, tol, report.problems, cells
                )
            except Exception as exc:  # a corrupt shard: name it, go on with the others
                report.problems.append(f"{key}: cannot be read ({type(exc).__name__}: {exc})")
    report.balance = {
        k: cells[k] / cells[k + " cells"] for k in cells if not k.endswith(" cells") and cells[k + " cells"]
    }
    if expected is not None:
        for key in sorted(set(expected) | set(report.counts)):
            if expected.get(key) != report.counts.get(key):
                report.problems.append(
                    f"{key}: {report.counts.get(key)} samples in the store, manifest says {expected.get(key)}"
                )
    return report


def _samples(bad: np.ndarray) -> str:
    """'samples 3, 7' for a per-sample boolean array (the first few)."""
    idx = np.flatnonzero(bad)
    return "samples " + ", ".join(str(i) for i in idx[:5]) + (" ..." if len(idx) > 5 else "")


def _verify_scene(group, key: str, specs: dict, tol: float, problems: list[str], balance: dict) -> int:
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
        data[name] = np.asarray(array[:])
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
    for name in ("det", "fut_veh", "fut_ped", "fut_cyc"):
        if name in data:
            bad = per_sample(data[name], np.max) > 1
            if bad.any():
                problems.append(f"{key}/{name}: labels other than 0/1 in {_samples(bad)}")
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

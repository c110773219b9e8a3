"""The training-sample store: Zarr v3 schema and its reader (the data contract; docs/design.md "Shards").

Layout (``SCHEMA_VERSION`` 3)::

    STORE.zarr/                      root group; attrs: schema_version, grid, channels, units, ...,
                                     manifest {"split/scene": n_samples} (every scene the run
                                     will write, set before the first one), failures {scene: why}
      <split>/                       one group per split (train, val)
        <scene>/                     one group per scene, written whole by one worker under a
                                     temporary name and renamed when complete (attrs: n_samples,
                                     windows_skipped_at_resets)
          inputs   [N, 3, 6, H, W]   float16  X = [O_unk, O_stat, O_dyn, vx, vy, S] at t-1, t-0.5, t
          det      [N, 2, H, W]      uint8    det_veh, det_dyn at t (det_dyn: every dynamic agent, any class)
          det_dyn_class [N, 3, H, W] uint8    dynamic vehicle, pedestrian, cyclist at t (per class)
          fut_veh  [N, 5, H, W]      uint8    vehicle grids at t+0.5 .. t+2.5
          fut_veh_dyn [N, 5, H, W]   uint8    dynamic vehicles (annotated speed > dynamic_speed_mps)
          fut_flow [N, 5, 2, H, W]   float16  backward flow (x, y), metres
          fut_flow_valid [N, 5, H, W] uint8   vehicle cells whose flow is defined (the vehicle has
                                     a box at tau - 1 too; one that first appears at tau has none)
          fut_ogm  [N, 5, 3, H, W]   float16  annotation-corrected [O_unk, O_stat, O_dyn]
          fut_ped  [N, 5, 2, H, W]   uint8    pedestrian, dynamic pedestrian
          fut_cyc  [N, 5, 2, H, W]   uint8    cyclist, dynamic cyclist
          meta     [N, 3]            int64    keyframe index of t, timestamp of t (us), sample index

One chunk is one sample; one shard is a scene's whole array, so no two workers ever write into
the same shard file (partial concurrent writes into one Zarr shard lose data). Every chunk carries
a CRC32C of its compressed bytes (and zstd's content checksum), so a flipped bit fails the read of
that chunk instead of returning wrong values. Grids are drawn in ego(t)'s frame on
:data:`~datasets.grid.SAMPLE_GRID`. float16 keeps probabilities to 1e-3 and metres/velocities to
1 cm/s at these magnitudes, at half the bytes.

Schema history: 1 had no ``det_dyn_class``/``fut_veh_dyn`` and no chunk checksums, and wrote no
file for an all-zero shard (so a deleted file could not be told from an empty one); 2 had no
``fut_flow_valid`` (a vehicle first seen at tau had flow 0 there, scored as if it stood still).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .bounded_zstd import use_bounded_zstd
from .errors import DatasetError
from .grid import SAMPLE_GRID, GridSpec, sample_grid_from

# Every process that reads a store (the trainer's DataLoader workers too) imports this module:
# here zstd becomes the codec that inflates no chunk past its shape.
use_bounded_zstd()

SCHEMA_VERSION = 3
#: What changed since each older schema: said when a reader refuses an old store.
SCHEMA_CHANGES = {
    1: "no det_dyn_class / fut_veh_dyn arrays and no chunk checksums",
    2: "no fut_flow_valid array (where the backward flow is defined)",
}
#: The one definition of a sample's time axis and channels; every other module imports these
#: (tests/integration/test_contracts.py fails on a second definition).
N_PAST = 3  # input frames t - 1.0, t - 0.5, t
N_FUTURE = 5  # future frames t + 0.5 ... t + 2.5
STEP_S = 0.5  # seconds between two frames of a sample
#: Offsets of the past and future frames from t, seconds.
PAST_S = tuple(STEP_S * (k - N_PAST + 1) for k in range(N_PAST))
FUTURE_S = tuple(STEP_S * (k + 1) for k in range(N_FUTURE))
INPUT_CHANNELS = ("O_unk", "O_stat", "O_dyn", "vx", "vy", "S")
OGM_CHANNELS = ("O_unk", "O_stat", "O_dyn")
UNITS = {
    "O_*": "probability",
    "vx, vy": "m/s (ego(t) frame), the velocity of the dynamic mass (0 where there is none)",
    "S": "probability",
    "fut_flow": "m (ego(t) frame)",
}


def array_specs(grid: GridSpec = SAMPLE_GRID) -> dict[str, tuple[tuple[int, ...], str]]:
    """Per-sample shape (without N) and dtype of every array of the schema."""
    H, W = grid.shape
    return {
        "inputs": ((N_PAST, len(INPUT_CHANNELS), H, W), "float16"),
        "det": ((2, H, W), "uint8"),
        "det_dyn_class": ((3, H, W), "uint8"),
        "fut_veh": ((N_FUTURE, H, W), "uint8"),
        "fut_veh_dyn": ((N_FUTURE, H, W), "uint8"),
        "fut_flow": ((N_FUTURE, 2, H, W), "float16"),
        "fut_flow_valid": ((N_FUTURE, H, W), "uint8"),
        "fut_ogm": ((N_FUTURE, len(OGM_CHANNELS), H, W), "float16"),
        "fut_ped": ((N_FUTURE, 2, H, W), "uint8"),
        "fut_cyc": ((N_FUTURE, 2, H, W), "uint8"),
        "meta": ((3,), "int64"),
    }


def open_store(path: str):
    """The root group, after checking that this reader knows its schema."""
    import zarr

    if not os.path.isdir(path):
        raise DatasetError("sample store does not exist", path=path)
    if not os.path.isfile(os.path.join(path, "zarr.json")):
        raise DatasetError("not a sample store (no zarr.json; build one with dogmflow shards)", path=path)
    root = zarr.open_group(path, mode="r")
    version = root.attrs.get("schema_version")
    if version in SCHEMA_CHANGES:
        raise DatasetError(
            f"the store has schema version {version} ({SCHEMA_CHANGES[version]}); this reader needs "
            f"{SCHEMA_VERSION}: rebuild it with dogmflow shards --rebuild --out {path}",
            path=path,
        )
    if version != SCHEMA_VERSION:
        raise DatasetError(
            f"unknown schema version {version!r}; this reader knows {SCHEMA_VERSION}", path=path
        )
    _check_attributes(dict(root.attrs), path)
    return root


def _check_attributes(attrs: dict, path: str) -> None:
    """The root attributes every reader relies on have their types (``zarr.json`` is input too)."""
    where = os.path.join(path, "zarr.json")
    try:
        sample_grid_from(attrs.get("grid"))
    except ValueError as exc:
        raise DatasetError(f"attribute grid: {exc}", path=where) from exc
    manifest = attrs.get("manifest")
    if manifest is not None and not (
        isinstance(manifest, dict)
        and all(isinstance(k, str) and k.count("/") == 1 for k in manifest)
        and all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in manifest.values())
    ):
        raise DatasetError('attribute manifest must be {"split/scene": n_samples >= 0, ...}', path=where)
    for key in ("config", "failures"):
        if attrs.get(key) is not None and not isinstance(attrs[key], dict):
            raise DatasetError(f"attribute {key} must be a JSON object, got {attrs[key]!r:.60}", path=where)


def store_grid(root) -> GridSpec:
    """The sample grid of a store (its root group, or a path): root attribute ``grid``, which
    every store records (:data:`~datasets.grid.SAMPLE_GRID` for a store without one)."""
    if isinstance(root, str):
        root = open_store(root)
    return sample_grid_from(root.attrs.get("grid"))


def store_completeness(root) -> list[str]:
    """Why the store is not complete (empty when it is): its manifest, written before the first
    scene, against the scene groups present and their sample counts. Scenes the run recorded as
    failed (root attribute ``failures``) count as accounted for.
    """
    manifest = root.attrs.get("manifest")
    if manifest is None:
        return [
            "no manifest: the store was not made by a dogmflow shards run, so nothing says it is complete"
        ]
    failed = set(root.attrs.get("failures") or {})
    problems = []
    for key, n in sorted(manifest.items()):
        split, scene = key.split("/", 1)
        if scene in failed:
            continue
        if split not in root or scene not in root[split]:
            problems.append(f"{key}: in the manifest ({n} samples) but missing from the store")
            continue
        have = int(root[split][scene].attrs.get("n_samples", -1))
        if have != int(n):
            problems.append(f"{key}: {have} samples in the store, manifest says {n}")
    return problems


def complete_scenes(root, split: str) -> list[str]:
    """Scene groups of ``split`` that were completed (temporary ``.``-names are skipped)."""
    if split not in root:
        raise DatasetError(f"no split {split!r} in the store (has {sorted(root.group_keys())})")
    return sorted(name for name in root[split].group_keys() if not name.startswith("."))


@dataclass(frozen=True)
class _Index:
    scene: str
    i: int


class ShardDataset:
    """A ``torch.utils.data.Dataset`` over one split: each item a dict of float32 tensors.

    :param store: path of ``STORE.zarr``; :param split: ``'train'`` or ``'val'``.
    :param allow_incomplete: read a store whose manifest lists scenes it lacks (a killed or
        unfinished shards run) or that has no manifest; by default that is a :class:`DatasetError`.
    """

    def __init__(self, store: str, split: str, allow_incomplete: bool = False) -> None:
        self.store, self.split = store, split
        root = open_store(store)
        missing = store_completeness(root)
        if missing and not allow_incomplete:
            more = f" (and {len(missing) - 3} more)" if len(missing) > 3 else ""
            raise DatasetError(
                "the store is incomplete: "
                + "; ".join(missing[:3])
                + more
                + ". Finish it (rerun dogmflow shards) or pass allow_incomplete=True",
                path=store,
            )
        self.attrs = dict(root.attrs)
        self.grid = store_grid(root)
        self._index = [
            _Index(scene, i)
            for scene in complete_scenes(root, split)
            for i in range(int(root[split][scene].attrs["n_samples"]))
        ]
        self._root = None  # opened lazily in each DataLoader worker

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, k: int) -> dict:
        import torch
        import zarr

        if self._root is None:
            self._root = zarr.open_group(self.store, mode="r")
        entry = self._index[k]
        group = self._root[self.split][entry.scene]
        out = {}
        for name in array_specs(self.grid):
            try:
                data = np.asarray(group[name][entry.i])
            except Exception as exc:  # a corrupt or missing chunk, a missing array: say which
                raise DatasetError(
                    f"cannot read {name} of sample {entry.i} of {self.split}/{entry.scene}: "
                    f"{type(exc).__name__}: {exc}",
                    path=os.path.join(self.store, self.split, entry.scene, name),
                ) from exc
            out[name] = torch.from_numpy(data.astype(np.float32 if name != "meta" else np.int64))
        out["scene"] = entry.scene
        return out

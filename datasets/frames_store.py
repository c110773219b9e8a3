"""The frames store: the on-disk contract between the frames stage and every later stage.

It mirrors :mod:`datasets.shards` (the sample store's contract). The frames stage
(:mod:`pipeline.stages.frames`) writes it, ``infer-lss`` adds the S files, and the LSS and shards stages
read it, all through this module::

    FRAMES/
      frames_config.json    dataset, dataroot, version and the DOGM config of the run
      failures.json         the last run's scenes that failed, with why
      <scene>/
        kf_<k>.npz          P <float16: 4, H, W> = [free, stat, dyn, unk], V <float16: 2, H, W> (m/s)
                            in the ego frame of keyframe k, on the DOGM grid; its ground-truth rasters
                            vehicle, vehicle_dynamic, pedestrian(_dynamic), cyclist(_dynamic) <uint8>,
                            instance <int32>
        scene.json          keyframe poses, timestamps, tokens, resets and boxes; split, dataset,
                            the DOGM config
        COMPLETE            written last: a scene folder without it is not done
        lss_<k>.npz         (infer-lss) S <float16: H', W'> vehicle probability on the LSS grid
        lss.json            (infer-lss) the S grid, checkpoint, config and ``complete``

A scene folder appears whole (built under a temporary name, then renamed: :mod:`datasets.publish`);
each S file too.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Mapping

import numpy as np

from .errors import DatasetError
from .names import plain_name
from .records import Box

COMPLETE = "COMPLETE"
SCENE_JSON = "scene.json"
FRAMES_CONFIG = "frames_config.json"
FAILURES = "failures.json"
LSS_JSON = "lss.json"
#: The writers' lock (:func:`datasets.locks.exclusive_writer`); a ``.`` name, so no reader takes it
#: for a scene.
LOCK = ".dogmflow.lock"
#: The settings that shape every scene of a store: one store, one value of each.
SHAPING_KEYS = ("dataset", "version", "dogm_config")
#: The arrays of a keyframe file (``kf_<k>.npz``), in the order :func:`write_keyframe` writes them.
KEYFRAME_ARRAYS = (
    "P",
    "V",
    "vehicle",
    "vehicle_dynamic",
    "pedestrian",
    "pedestrian_dynamic",
    "cyclist",
    "cyclist_dynamic",
    "instance",
)


def keyframe_name(k: int) -> str:
    return f"kf_{k:03d}.npz"


def scene_dir(frames_dir: str, scene: str) -> str:
    """``FRAMES/<scene>``; a scene name that is no plain path component is a :class:`DatasetError`."""
    return os.path.join(frames_dir, plain_name(scene, "scene", path=frames_dir))


def keyframe_path(frames_dir: str, scene: str, k: int) -> str:
    return os.path.join(scene_dir(frames_dir, scene), keyframe_name(k))


def lss_path(frames_dir: str, scene: str, k: int) -> str:
    return os.path.join(scene_dir(frames_dir, scene), f"lss_{k:03d}.npz")


def is_complete(frames_dir: str, scene: str) -> bool:
    return os.path.isfile(os.path.join(scene_dir(frames_dir, scene), COMPLETE))


def read_frames_config(frames_dir: str) -> dict:
    """``frames_config.json``: dataset, dataroot, version, dogm_config (a clear error without one)."""
    path = os.path.join(frames_dir, FRAMES_CONFIG)
    if not os.path.isfile(path):
        raise DatasetError("not a frames store (no frames_config.json: run dogmflow frames)", path=frames_dir)
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"cannot read the frames config: {exc}", path=path) from exc


def settings_changes(frames_dir: str, head: dict) -> list[str]:
    """The shaping settings (``SHAPING_KEYS``; a DOGM setting as ``dogm_config.<key>``) in which
    ``head`` differs from what the store's scenes were built with: its ``frames_config.json``, or,
    without one, its first complete scene. Empty for a new store."""
    if os.path.isfile(os.path.join(frames_dir, FRAMES_CONFIG)):
        old = read_frames_config(frames_dir)
    else:
        scenes = complete_scenes(frames_dir) if os.path.isdir(frames_dir) else {}
        if not scenes:
            return []
        old = next(iter(scenes.values()))
    changed = [k for k in SHAPING_KEYS[:-1] if k in old and old[k] != head[k]]
    before, now = old.get("dogm_config") or {}, head["dogm_config"]
    same = lambda a, b: json.dumps(a) == json.dumps(b)  # noqa: E731 (tuples come back as lists)
    changed += [
        f"dogm_config.{k}" for k in sorted(set(before) | set(now)) if not same(before.get(k), now.get(k))
    ]
    return changed


def complete_scenes(frames_dir: str) -> dict[str, dict]:
    """{scene: head} of the complete scenes, sorted by name; a head holds the scene's split,
    dataset, dogm_config and keyframe ``timestamps`` (µs)."""
    if not os.path.isdir(frames_dir):
        raise DatasetError("frames store does not exist", path=frames_dir)
    out = {}
    for name in sorted(os.listdir(frames_dir)):
        try:
            if not is_complete(frames_dir, name):
                continue
        except DatasetError:  # a temporary ('.') or foreign name: no scene of this store
            continue
        doc = _read_scene_json(frames_dir, name)
        out[name] = {
            "split": doc["split"],
            "dataset": doc["dataset"],
            "dogm_config": doc["dogm_config"],
            "timestamps": [kf["timestamp_us"] for kf in doc["keyframes"]],
        }
    return out


def _read_scene_json(frames_dir: str, scene: str) -> dict:
    path = os.path.join(scene_dir(frames_dir, scene), SCENE_JSON)
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"cannot read the scene's keyframe table: {exc}", path=path, scene=scene) from exc


def box_to_json(box: Box) -> dict:
    """A box as ``scene.json`` keeps it (an unknown velocity component as null)."""
    return {
        "token": box.token,
        "instance_token": box.instance_token,
        "category": box.category,
        "agent_class": box.agent_class.value,
        "center": box.center.tolist(),
        "size_wlh": box.size_wlh.tolist(),
        "rotation": box.rotation.tolist(),
        "velocity": [None if not np.isfinite(v) else float(v) for v in box.velocity],
        "num_lidar_pts": box.num_lidar_pts,
        "attributes": list(box.attributes),
    }


def box_from_json(d: dict) -> Box:
    from .categories import AgentClass

    return Box(
        token=d["token"],
        instance_token=d["instance_token"],
        category=d["category"],
        agent_class=AgentClass(d["agent_class"]),
        center=np.asarray(d["center"]),
        size_wlh=np.asarray(d["size_wlh"]),
        rotation=np.asarray(d["rotation"]),
        velocity=np.asarray([np.nan if v is None else v for v in d["velocity"]], dtype=np.float64),
        num_lidar_pts=int(d["num_lidar_pts"]),
        attributes=tuple(d["attributes"]),
    )


def load_frames_scene(frames_dir: str, scene: str) -> dict:
    """``scene.json`` of a complete scene; boxes as :class:`Box` records, poses as
    <np.float64: 4, 4> ``global_from_ego``."""
    if not is_complete(frames_dir, scene):
        raise FileNotFoundError(f"{frames_dir}/{scene} is not a complete frames scene")
    doc = _read_scene_json(frames_dir, scene)
    for kf in doc["keyframes"]:
        kf["boxes"] = [box_from_json(b) for b in kf["boxes"]]
        kf["global_from_ego"] = np.asarray(kf["global_from_ego"])
    return doc


def write_npz(path: str, **arrays: np.ndarray) -> None:
    """An ``.npz`` that ``np.load`` reads as usual, deflated at zlib level 1 (``np.savez_compressed``
    takes the default level, 6): the grids are mostly runs of equal values, which the fastest level
    already packs to within about 10 % of the default's size, at a fraction of its CPU time."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for name, array in arrays.items():
            with z.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(array), allow_pickle=False)


def write_keyframe(path: str, arrays: Mapping[str, np.ndarray]) -> None:
    """One ``kf_<k>.npz``: exactly the :data:`KEYFRAME_ARRAYS`, in that order (see the module doc
    for their shapes and dtypes; the caller casts them)."""
    if set(arrays) != set(KEYFRAME_ARRAYS):
        raise ValueError(f"a keyframe file holds {KEYFRAME_ARRAYS}, got {tuple(arrays)}")
    write_npz(path, **{name: arrays[name] for name in KEYFRAME_ARRAYS})


def load_keyframe_grids(
    frames_dir: str, scene: str, k: int, names: tuple[str, ...] | None = None
) -> dict[str, np.ndarray]:
    """The arrays of keyframe ``k`` (only ``names`` if given: each member is decompressed on read)."""
    return read_keyframe(keyframe_path(frames_dir, scene, k), names, scene=scene)


def read_keyframe(
    path: str, names: tuple[str, ...] | None = None, scene: str | None = None
) -> dict[str, np.ndarray]:
    """The arrays of one ``kf_<k>.npz`` (see the module doc); a :class:`DatasetError` naming the
    file if it is missing, truncated or lacks one of ``names``."""
    try:
        with np.load(path) as z:
            return {name: z[name] for name in (names or z.files)}
    except Exception as exc:  # missing (OSError), truncated (zipfile.BadZipFile), no such member (KeyError)
        raise DatasetError(f"cannot read keyframe grids: {exc}", path=path, scene=scene) from exc


# --- the LSS output (infer-lss) --------------------------------------------------------------------


def lss_scene_status(frames_dir: str, scene: str) -> dict | None:
    """``lss.json`` of a scene whose S is complete, else None."""
    path = os.path.join(scene_dir(frames_dir, scene), LSS_JSON)
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        doc = json.load(f)
    return doc if doc.get("complete") else None


def write_lss_s(path: str, s: np.ndarray) -> None:
    """One ``lss_<k>.npz``: S <float16: H', W'> (the caller casts it) under the name ``S``."""
    write_npz(path, S=s)


def load_lss_s(frames_dir: str, scene: str, k: int) -> np.ndarray:
    """<np.float32: H, W> S of keyframe k (on the grid of the scene's ``lss.json``)."""
    path = lss_path(frames_dir, scene, k)
    try:
        with np.load(path) as z:
            return z["S"].astype(np.float32)
    except Exception as exc:  # missing, truncated, no S member
        raise DatasetError(f"cannot read the LSS S: {exc}", path=path, scene=scene) from exc


def describe_s_source(frames_dir: str, scenes: list[str]) -> str | dict:
    """What the S channel of a store built from ``frames_dir`` comes from (``s_source`` in its config)."""
    status = {s: lss_scene_status(frames_dir, s) for s in scenes}
    lss = {s: d for s, d in status.items() if d}
    if not lss:
        return "ground-truth vehicle raster (no LSS output in the frames store: run dogmflow infer-lss)"
    checkpoints = sorted({d["checkpoint"] for d in lss.values()})
    if len(lss) == len(scenes):
        return {"source": "lss", "checkpoints": checkpoints, "grid": next(iter(lss.values()))["grid"]}
    return {
        "source": "mixed",
        "lss_scenes": sorted(lss),
        "ground_truth_scenes": sorted(set(scenes) - set(lss)),
        "checkpoints": checkpoints,
    }

"""nuScenes-schema tables (nuScenes, Woven Planet/Lyft, our synthetic world) -> Scene records.

The tables are read by nuscenes-devkit's ``NuScenes``; this module only walks them. One scene
becomes every LIDAR_TOP sweep from its first sample on, following ``sample_data.next`` (so
nuScenes' non-keyframe sweeps are kept: nuScenes publishes LIDAR_TOP at ~20 Hz, the paper's
filter runs at 10 Hz, see :meth:`Scene.at_rate`), with the
cameras and boxes attached to keyframes. Subclasses (:mod:`datasets.nuscenes_adapter`,
:mod:`datasets.lyft_adapter`) supply the dataset name, the category mapping and the splits.

Layout: ``<dataroot>/<version>/*.json`` holds the 13 tables; ``sample_data.filename`` is
relative to ``<dataroot>``. Two optional files extend the schema:

- ``<dataroot>/boxes_velocity.json``: ``{annotation_token: [vx, vy] | null}`` global m/s, used
  instead of ``NuScenes.box_velocity`` for the tokens it lists (for tables whose prev/next
  neighbours are missing, e.g. the one-keyframe realdata slice).
- ``<dataroot>/<version>/splits.json``: ``{"train": [...], "val": [...]}`` scene names, for
  versions without an official split (the devkit's custom-split file, same place and format).
"""

from __future__ import annotations

import abc
import dataclasses
import json
import logging
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import ClassVar

import numpy as np

from . import geometry
from .adapter import DatasetAdapter, hash_split
from .categories import AgentClass
from .errors import DatasetError
from .names import path_inside, plain_name
from .records import Box, Camera, Frame, Scene
from .table_checks import check_table_sizes, check_unique_tokens, unreadable_table

log = logging.getLogger(__name__)

#: The six surround cameras of nuScenes (and of Woven Planet, which adds CAM_FRONT_ZOOMED).
SURROUND_CAMERAS: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_FRONT_LEFT",
)
#: Tables the devkit loads unconditionally.
TABLES: tuple[str, ...] = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)
VELOCITY_SIDECAR = "boxes_velocity.json"
CUSTOM_SPLITS_FILE = "splits.json"
#: How many missing files :meth:`DevkitTablesAdapter.load_scene` names in its error.
_MAX_LISTED = 5


class DevkitTablesAdapter(DatasetAdapter):
    """Shared reader of nuScenes-format tables. Use a subclass; override the hooks below.

    :param dataroot: the folder holding ``<version>/`` and the sensor files.
    :param version: the table folder name, e.g. ``'v1.0-mini'``; default :attr:`default_version`.
    :param cameras: camera channels attached to keyframes. Default: those of
        :attr:`default_cameras` that the ``sensor`` table has (a LiDAR-only dataroot has none:
        the absent ones are logged once and listed in :attr:`absent_cameras`). Channels given
        explicitly must all be camera channels of the ``sensor`` table.
    :param velocity_overrides: ``{annotation_token: [vx, vy] | None}`` global m/s, preferred over
        ``NuScenes.box_velocity`` (None = unknown, NaN). Merged over ``<dataroot>/boxes_velocity.json``,
        which is loaded automatically when present.
    :param verbose: let the devkit print its loading statistics.
    """

    name: str = "devkit-tables"
    #: the LiDAR whose sweeps make the frames; other LiDARs of the log are ignored.
    lidar_channel: ClassVar[str] = "LIDAR_TOP"
    default_cameras: ClassVar[tuple[str, ...]] = SURROUND_CAMERAS
    #: the table folder used when none is given
    default_version: ClassVar[str] = ""

    def __init__(
        self,
        dataroot: str | os.PathLike[str],
        version: str | None = None,
        cameras: Sequence[str] | None = None,
        velocity_overrides: Mapping[str, Sequence[float] | None] | None = None,
        verbose: bool = False,
    ) -> None:
        self.dataroot = os.fspath(dataroot)
        version = version or self.default_version
        if not version:
            raise DatasetError("no table version given (e.g. 'v1.0-mini')", path=self.dataroot)
        self.version = version
        self.table_root = os.path.join(self.dataroot, version)
        self._check_layout()
        from nuscenes.nuscenes import NuScenes  # heavy import (matplotlib, sklearn): only when used

        try:
            self.nusc = NuScenes(version=version, dataroot=self.dataroot, verbose=verbose)
        except MemoryError:  # reading the tables again to say which would only make it worse
            raise
        except Exception as exc:  # the devkit asserts and raises bare Exceptions on bad tables
            bad = unreadable_table(self.table_root, TABLES)
            if bad is not None:  # name the table, not the folder
                raise DatasetError(bad[1], path=bad[0]) from exc
            raise DatasetError(
                f"nuscenes-devkit cannot load the tables: {type(exc).__name__}: {exc}", path=self.table_root
            ) from exc
        check_unique_tokens(self.nusc, self._table_path)
        self._scenes: dict[str, list[dict]] = {}
        for rec in self.nusc.scene:
            self._scenes.setdefault(rec["name"], []).append(rec)
        if isinstance(cameras, str):  # one channel, not its characters
            cameras = (cameras,)
        #: default cameras the dataset does not have (a LiDAR-only dataroot: all of them)
        self.absent_cameras: tuple[str, ...] = ()
        self.cameras = self._open_cameras(None if cameras is None else tuple(cameras))
        self.velocity_overrides: dict[str, Sequence[float] | None] = self._load_velocity_sidecar()
        self.velocity_overrides.update(velocity_overrides or {})
        self._split_table: dict[str, list[str]] | None = None

    # -- hooks -----------------------------------------------------------------------------------
    @abc.abstractmethod
    def agent_class(self, category: str) -> AgentClass:
        """Agent class of a category name of this dataset."""

    def official_splits(self) -> dict[str, list[str]] | None:
        """``{split: scene names}`` if this version has an official split, else None."""
        return None

    def split_aliases(self) -> dict[str, str]:
        """Other accepted names of splits, ``{alias: split}``."""
        return {}

    # -- splits ------------------------------------------------------------------------------------
    def splits(self) -> list[str]:
        return list(self._splits())

    def scene_names(self, split: str) -> list[str]:
        table = self._splits()
        key = self.split_aliases().get(split, split)
        if key not in table:
            raise DatasetError(
                f"unknown split {split!r}; {self.version} has {sorted(table)}", path=self.table_root
            )
        return list(table[key])

    def _splits(self) -> dict[str, list[str]]:
        """Official split (restricted to the scenes present), else splits.json, else hash_split."""
        if self._split_table is None:
            present = list(self._scenes)
            official = self.official_splits()
            path = os.path.join(self.table_root, CUSTOM_SPLITS_FILE)
            if official is not None:
                have = set(present)
                table = {s: [n for n in names if n in have] for s, names in official.items()}
            elif os.path.isfile(path):
                table = self._read_splits_file(path, present)
            else:
                log.info(
                    "%s %s: no official split and no %s: hash_split over %d scenes",
                    self.name,
                    self.version,
                    CUSTOM_SPLITS_FILE,
                    len(present),
                )
                table = hash_split(present)
            self._split_table = table
        return self._split_table

    def _read_splits_file(self, path: str, present: list[str]) -> dict[str, list[str]]:
        try:
            with open(path) as f:
                raw = json.load(f)
        except (OSError, ValueError) as exc:
            raise DatasetError(f"cannot read the split file: {exc}", path=path) from exc
        if not isinstance(raw, dict) or not all(
            isinstance(v, list) and all(isinstance(n, str) for n in v) for v in raw.values()
        ):
            raise DatasetError('split file must be {"split": ["scene name", ...], ...}', path=path)
        for split in raw:
            plain_name(split, "a split of the split file", path=path)  # it names the store's split group
        listed = [n for names in raw.values() for n in names]
        unknown = sorted(set(listed) - set(present))
        if unknown:
            raise DatasetError(
                f"{len(unknown)} scenes not in the scene table, e.g. {unknown[:_MAX_LISTED]}", path=path
            )
        if len(listed) != len(set(listed)):
            raise DatasetError("a scene is listed more than once (splits must not overlap)", path=path)
        unlisted = sorted(set(present) - set(listed))
        if unlisted:
            log.warning("%s: %d scenes are in no split, e.g. %s", path, len(unlisted), unlisted[:_MAX_LISTED])
        return {str(k): list(v) for k, v in raw.items()}

    # -- scenes ------------------------------------------------------------------------------------
    def load_scene(self, name: str, check_files: bool = False, out_of_order: str = "raise") -> Scene:
        """Every ``LIDAR_TOP`` sweep of scene ``name`` as a :class:`Frame`, keyframes with cameras and boxes.

        The walk starts at the scene's first sample (or, in a cut-out whose first sample is not in
        the tables, at the earliest sample of the scene that is) and follows ``sample_data.next``
        until it is ``''``, reaches a sweep of another scene, or names a record that is missing (a
        cut-out: logged, not an error).

        :param name: scene name, e.g. ``'scene-0061'``.
        :param check_files: also verify that every LiDAR file exists, raising one
            :class:`DatasetError` that lists the missing ones. Camera images are not checked
            here (the DOGM stages never read them): the camera stages check theirs with
            :func:`~datasets.adapter.require_cameras` (``check_files=True``).
        :param out_of_order: a sweep not later than the one before it is a :class:`DatasetError`
            (``"raise"``: the stages, whose windows need time order) or is left out with a warning
            naming it (``"skip"``: online replay, which goes on as a live stream would).
        :return: the scene, frames strictly increasing in time.
        """
        records = self._scenes.get(name)
        if not records:
            some = sorted(self._scenes)[:_MAX_LISTED]
            raise DatasetError(
                f"no such scene in {self.version} ({len(self._scenes)} scenes, e.g. {some})",
                path=self.table_root,
                scene=name,
            )
        if len(records) > 1:
            raise DatasetError(
                f"{len(records)} scene records share this name", path=self._table_path("scene"), scene=name
            )
        scene = records[0]
        plain_name(name, f"scene record {scene['token']}", path=self._table_path("scene"))
        sample = self._first_sample(scene, name)
        frames = [self._frame(sd, smp, name) for sd, smp in self._walk_lidar(sample, scene["token"], name)]
        frames = self._in_time_order(frames, name, out_of_order)
        if check_files:
            self._check_files(frames, name)
        location = ""
        log_rec = self._find("log", scene.get("log_token", ""))
        if log_rec is not None:
            location = str(log_rec.get("location", ""))
        return Scene(
            name=name,
            token=scene["token"],
            dataset=self.name,
            frames=tuple(frames),
            location=location,
            description=str(scene.get("description", "")),
        )

    def _in_time_order(self, frames: list[Frame], name: str, out_of_order: str) -> list[Frame]:
        if out_of_order not in ("raise", "skip"):
            raise ValueError(f"out_of_order must be 'raise' or 'skip', got {out_of_order!r}")
        kept: list[Frame] = []
        for frame in frames:
            if kept and frame.timestamp_us <= kept[-1].timestamp_us:
                said = (
                    f"LiDAR sweeps not strictly increasing in time: {kept[-1].token} at "
                    f"{kept[-1].timestamp_us} us is followed by {frame.token} at {frame.timestamp_us} us"
                )
                if out_of_order == "raise":
                    raise DatasetError(said, path=self._table_path("sample_data"), scene=name)
                log.warning("scene %r: %s: %s is left out", name, said, frame.token)
                continue
            kept.append(frame)
        return kept

    def _first_sample(self, scene: dict, name: str) -> dict:
        sample = self._find("sample", scene.get("first_sample_token", ""))
        if sample is not None:
            return sample
        # Cut-out tables (the Lyft test slice): the first sample is gone but later ones are here.
        present = [s for s in self.nusc.sample if s["scene_token"] == scene["token"]]
        if not present:
            raise DatasetError(
                "no sample of this scene is in the tables", path=self._table_path("sample"), scene=name
            )
        log.warning(
            "scene %r: first sample %s is not in the tables (cut-out); "
            "starting at the earliest of the %d present",
            name,
            scene.get("first_sample_token"),
            len(present),
        )
        return min(present, key=lambda s: float(s["timestamp"]))

    def _walk_lidar(self, sample: dict, scene_token: str, name: str) -> Iterator[tuple[dict, dict]]:
        """(sample_data, its sample) of every sweep of ``lidar_channel``, in chain order."""
        token = sample["data"].get(self.lidar_channel, "")
        if not token:
            raise DatasetError(
                f"sample {sample['token']} has no {self.lidar_channel} data",
                path=self._table_path("sample_data"),
                scene=name,
            )
        seen: set[str] = set()
        while token:
            if token in seen:
                raise DatasetError(
                    f"sample_data chain loops back to {token}",
                    path=self._table_path("sample_data"),
                    scene=name,
                )
            seen.add(token)
            sd = self._find("sample_data", token)
            sd_sample = None if sd is None else self._find("sample", sd["sample_token"])
            if sd is None or sd_sample is None:
                missing = ("sample_data", token) if sd is None else ("sample", sd["sample_token"])
                log.warning(
                    "scene %r: %s record %s is not in the tables (cut-out?): stopping after %d sweeps",
                    name,
                    missing[0],
                    missing[1],
                    len(seen) - 1,
                )
                return
            if sd_sample["scene_token"] != scene_token:
                return  # the chain runs on into the next scene of the log
            yield sd, sd_sample
            token = sd["next"]

    # -- records -----------------------------------------------------------------------------------
    def _frame(self, sd: dict, sample: dict, name: str) -> Frame:
        with self._record("sample_data", sd["token"], name):
            global_from_ego, ego_from_sensor, _ = self._poses(sd, name)
            keyframe = bool(sd["is_key_frame"])
            frame = Frame(
                token=sd["token"],
                timestamp_us=_timestamp_us(sd["timestamp"]),
                global_from_ego=global_from_ego,
                ego_from_lidar=ego_from_sensor,
                lidar_path=self._file(sd, name),
                is_keyframe=keyframe,
                sample_token=sd["sample_token"],
                scene=name,
            )
        if not keyframe:
            return frame
        cameras = {}
        for channel in self.cameras:
            camera = self._camera(sample, channel, name)
            if camera is not None:
                cameras[channel] = camera
        # dict.fromkeys: an annotation whose record the table holds twice is listed twice
        boxes = tuple(self._box(token, name) for token in dict.fromkeys(sample["anns"]))
        return dataclasses.replace(frame, cameras=cameras, boxes=boxes)

    def _file(self, sd: dict, name: str) -> str:
        """The sensor file of a ``sample_data`` record, refused if its filename leaves the dataroot."""
        what = f"sample_data {sd['token']} filename"
        return path_inside(
            self.dataroot, sd.get("filename"), what, path=self._table_path("sample_data"), scene=name
        )

    def _poses(self, sd: dict, name: str) -> tuple[np.ndarray, np.ndarray, dict]:
        """(global_from_ego at this sample_data's time, ego_from_sensor, calibrated_sensor record)."""
        pose = self._require("ego_pose", sd["ego_pose_token"], name)
        calib = self._require("calibrated_sensor", sd["calibrated_sensor_token"], name)
        with self._record("ego_pose", pose["token"], name):
            global_from_ego = _rigid(pose["rotation"], pose["translation"])
        with self._record("calibrated_sensor", calib["token"], name):
            ego_from_sensor = _rigid(calib["rotation"], calib["translation"])
        return global_from_ego, ego_from_sensor, calib

    def _camera(self, sample: dict, channel: str, name: str) -> Camera | None:
        token = sample["data"].get(channel)
        sd = None if token is None else self._find("sample_data", token)
        if sd is None:
            log.warning(
                "scene %r: keyframe %s has no %s image in the tables: camera left out",
                name,
                sample["token"],
                channel,
            )
            return None
        with self._record("sample_data", token, name):
            # The camera's own ego pose: cameras fire up to ~50 ms off the LiDAR, while driving.
            global_from_ego, ego_from_camera, calib = self._poses(sd, name)
            intrinsics = np.asarray(calib["camera_intrinsic"], dtype=np.float64)
            if intrinsics.shape != (3, 3):
                raise ValueError(f"camera_intrinsic must be 3x3, got shape {intrinsics.shape}")
            return Camera(
                channel=channel,
                image_path=self._file(sd, name),
                timestamp_us=_timestamp_us(sd["timestamp"]),
                width=int(sd["width"]),
                height=int(sd["height"]),
                intrinsics=intrinsics,
                ego_from_camera=ego_from_camera,
                global_from_ego=global_from_ego,
                scene=name,
            )

    def _box(self, token: str, name: str) -> Box:
        ann = self._require("sample_annotation", token, name)
        with self._record("sample_annotation", token, name):
            attributes = tuple(self._require("attribute", t, name)["name"] for t in ann["attribute_tokens"])
            category = ann["category_name"]  # added by the devkit's reverse index
            center = np.asarray(ann["translation"], dtype=np.float64).reshape(3)
            size_wlh = np.asarray(ann["size"], dtype=np.float64).reshape(3)
            rotation = np.asarray(ann["rotation"], dtype=np.float64).reshape(4)
        problem = _box_problem(center, size_wlh, rotation)
        if problem:
            # A zero-size box vanishes from every raster and a negative one is drawn as if
            # positive; a NaN one crashes a rasteriser far from here: refuse it by its token.
            raise DatasetError(
                f"sample_annotation {token} ({category}): {problem}",
                path=self._table_path("sample_annotation"),
                scene=name,
            )
        with self._record("sample_annotation", token, name):
            return Box(
                token=token,
                instance_token=ann["instance_token"],
                category=category,
                agent_class=self.agent_class(category),
                center=center,
                size_wlh=size_wlh,
                rotation=rotation,
                velocity=self._velocity(token, name),
                num_lidar_pts=int(ann.get("num_lidar_pts", -1)),
                attributes=attributes,
            )

    def _velocity(self, token: str, name: str) -> np.ndarray:
        """<np.float64: 2> global (vx, vy) m/s: the override if listed, else the devkit's estimate."""
        if token in self.velocity_overrides:
            value = self.velocity_overrides[token]
            if value is None:
                return np.full(2, np.nan)
            v = np.asarray(value, dtype=np.float64).reshape(-1)
            if v.shape[0] < 2:
                raise DatasetError(
                    f"velocity override of {token} must be [vx, vy] or null, got {value!r}", scene=name
                )
            return v[:2].copy()
        try:
            return np.asarray(self.nusc.box_velocity(token), dtype=np.float64)[:2]
        except KeyError:  # prev/next annotation or its sample cut out of the tables
            return np.full(2, np.nan)

    # -- checks ------------------------------------------------------------------------------------
    def _check_layout(self) -> None:
        if not os.path.isdir(self.dataroot):
            raise DatasetError("dataroot does not exist or is not a folder", path=self.dataroot)
        if not os.path.isdir(self.table_root):
            # a version folder is one holding tables; lidar/, samples/, maps/ ... are not
            present = sorted(
                d
                for d in os.listdir(self.dataroot)
                if os.path.isfile(os.path.join(self.dataroot, d, "scene.json"))
            )
            raise DatasetError(
                f"table folder of version {self.version!r} not found; version folders present: "
                f"{present or 'none'}",
                path=self.table_root,
            )
        missing = [t for t in TABLES if not os.path.isfile(self._table_path(t))]
        if missing:
            raise DatasetError(
                f"tables missing: {', '.join(t + '.json' for t in missing)}", path=self.table_root
            )
        check_table_sizes([self._table_path(t) for t in TABLES])

    def available_cameras(self) -> list[str]:
        """Camera channels of the ``sensor`` table, sorted."""
        return sorted(s["channel"] for s in self.nusc.sensor if s["modality"] == "camera")

    def _open_cameras(self, requested: tuple[str, ...] | None) -> tuple[str, ...]:
        """The cameras to attach: the requested ones (all must exist), or the defaults that exist.

        The DOGM stages need no camera, so a dataroot without some or all of the default cameras
        opens; the camera stages ask :func:`~datasets.adapter.require_cameras` for theirs.
        """
        available = self.available_cameras()
        if requested is not None:
            unknown = [c for c in requested if c not in available]
            if unknown:
                raise DatasetError(
                    f"unknown camera channels {unknown}; this dataset has {available}",
                    path=self._table_path("sensor"),
                )
            return requested
        self.absent_cameras = tuple(c for c in self.default_cameras if c not in available)
        if self.absent_cameras:  # said once, here: frames simply come without these cameras
            log.warning(
                "%s %s: %s absent from the sensor table (%s); the LiDAR stages run, "
                "the camera stages (train-lss, infer-lss) refuse this dataroot",
                self.name,
                self.version,
                "every camera is" if not available else f"{len(self.absent_cameras)} camera(s)",
                ", ".join(self.absent_cameras),
            )
        return tuple(c for c in self.default_cameras if c in available)

    def _check_files(self, frames: list[Frame], name: str) -> None:
        paths = [f.lidar_path for f in frames]
        missing = [p for p in paths if not os.path.isfile(p)]
        if missing:
            raise DatasetError(
                f"{len(missing)} of {len(paths)} LiDAR files are missing: "
                f"{', '.join(missing[:_MAX_LISTED])}{' ...' if len(missing) > _MAX_LISTED else ''}",
                path=self.dataroot,
                scene=name,
            )

    def _load_velocity_sidecar(self) -> dict[str, Sequence[float] | None]:
        path = os.path.join(self.dataroot, VELOCITY_SIDECAR)
        if not os.path.isfile(path):
            return {}
        try:
            with open(path) as f:
                raw = json.load(f)
        except (OSError, ValueError) as exc:
            raise DatasetError(f"cannot read the velocity sidecar: {exc}", path=path) from exc
        if not isinstance(raw, dict):
            raise DatasetError("velocity sidecar must map annotation tokens to [vx, vy] or null", path=path)
        log.info("%s: velocities of %d annotations taken from %s", self.name, len(raw), path)
        return raw

    # -- table access ------------------------------------------------------------------------------
    def _table_path(self, table: str) -> str:
        return os.path.join(self.table_root, f"{table}.json")

    def _find(self, table: str, token: str) -> dict | None:
        try:
            return self.nusc.get(table, token)
        except KeyError:
            return None

    def _require(self, table: str, token: str, name: str) -> dict:
        rec = self._find(table, token)
        if rec is None:
            raise DatasetError(
                f"{table} record {token!r} is missing", path=self._table_path(table), scene=name
            )
        return rec

    @contextmanager
    def _record(self, table: str, token: str, name: str) -> Iterator[None]:
        """Turn a malformed record (missing field, wrong shape) into a DatasetError naming it."""
        try:
            yield
        except (KeyError, ValueError, TypeError, ZeroDivisionError) as exc:
            raise DatasetError(
                f"malformed {table} record {token}: {type(exc).__name__}: {exc}",
                path=self._table_path(table),
                scene=name,
            ) from exc

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.dataroot!r}, {self.version!r}, {len(self._scenes)} scenes)"


#: The longest side an annotated agent may have, metres: a road train is 50 m; a 1e30 m box would
#: fill every grid it touches.
MAX_BOX_SIDE_M = 100.0


def _box_problem(center: np.ndarray, size_wlh: np.ndarray, rotation: np.ndarray) -> str:
    """What is wrong with an annotation's geometry, in words ('' if nothing)."""
    if not np.isfinite(size_wlh).all() or not (size_wlh > 0).all():
        return f"size (w, l, h) {size_wlh.tolist()} m must be positive and finite"
    if (size_wlh > MAX_BOX_SIDE_M).any():
        return f"size (w, l, h) {size_wlh.tolist()} m: a side over {MAX_BOX_SIDE_M:g} m is no agent"
    if not np.isfinite(center).all():
        return f"centre {center.tolist()} is not finite"
    if not np.isfinite(rotation).all() or np.linalg.norm(rotation) < 1e-6:
        return f"rotation quaternion {rotation.tolist()} is not a finite, non-zero quaternion"
    return ""


def _timestamp_us(value: float | int) -> int:
    """Integer microseconds; Woven Planet stores float microseconds (e.g. 1556675185903083.2)."""
    if isinstance(value, int):
        return value
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"timestamp is {value}")
    return int(round(value))


def _rigid(rotation_wxyz: Sequence[float], translation: Sequence[float]) -> np.ndarray:
    """<np.float64: 4, 4> of a table record; a zero or non-finite quaternion is refused (the
    geometry module would turn it into a degenerate all-zero rotation without a word)."""
    a_from_b = geometry.transform_from_quaternion(rotation_wxyz, translation)
    if not np.isfinite(a_from_b).all() or abs(np.linalg.det(a_from_b[:3, :3]) - 1.0) > 1e-6:
        raise ValueError(
            f"not a rigid transform: rotation {list(rotation_wxyz)}, translation {list(translation)}"
        )
    return a_from_b

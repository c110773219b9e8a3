"""The one interface every dataset adapter implements, trajdata-style, and helpers around it.

An adapter turns one dataset on disk into :class:`~datasets.records.Scene` records::

    adapter = NuScenesAdapter('/data/sets/nuscenes', 'v1.0-mini')
    failures: list[SceneFailure] = []
    for scene in iter_scenes(adapter, adapter.scene_names('mini_train'), failures=failures):
        ...
    # failures: the scenes that could not be loaded, with the reason

Scenes are independent: one broken scene is reported and skipped, it never takes the others down.
"""

from __future__ import annotations

import abc
import hashlib
import logging
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from .errors import DatasetError
from .records import Frame, Scene

log = logging.getLogger(__name__)


class DatasetAdapter(abc.ABC):
    """A dataset on disk, as named scenes in named splits.

    :cvar name: short dataset name written into every :class:`Scene` (``'nuscenes'``, ``'lyft'`` ...).
    """

    name: str = ""

    @abc.abstractmethod
    def splits(self) -> list[str]:
        """Names of the splits this dataset (version) has, e.g. ``['train', 'val']``."""

    @abc.abstractmethod
    def scene_names(self, split: str) -> list[str]:
        """Names of the scenes of ``split`` that can be loaded from this dataroot.

        Raises :class:`DatasetError` for a split the adapter does not know (the message lists
        the known ones).
        """

    @abc.abstractmethod
    def load_scene(self, name: str, check_files: bool = False, out_of_order: str = "raise") -> Scene:
        """Build the :class:`Scene` ``name``; sensor files are read lazily, later.

        :param check_files: verify that every LiDAR file exists.
        :param out_of_order: a sweep not later than the one before it: ``"raise"`` a
            :class:`DatasetError`, or ``"skip"`` it with a warning (online replay).

        Raises :class:`DatasetError` naming the scene (and the file or record) on bad input.
        """


@dataclass(frozen=True)
class SceneFailure:
    """A scene that :func:`iter_scenes` skipped.

    :param scene: the scene name.
    :param reason: one line saying why, for a report.
    :param error: the exception itself (not compared, not printed).
    """

    scene: str
    reason: str
    error: BaseException = field(repr=False, compare=False)


def iter_scenes(
    adapter: DatasetAdapter,
    names: Iterable[str],
    on_error: Literal["skip", "raise"] = "skip",
    failures: list[SceneFailure] | None = None,
    **load_kwargs: Any,
) -> Iterator[Scene]:
    """Load scenes one after the other, skipping the broken ones.

    A scene whose ``load_scene`` raises :class:`DatasetError`, or ``KeyError`` (a table record
    that points at a record that is not there), is logged as a warning naming the scene and the
    reason, appended to ``failures`` and skipped. Any other exception is a bug and propagates.

    :param adapter: any object with ``load_scene(name, **load_kwargs) -> Scene``.
    :param names: scene names, loaded in this order.
    :param on_error: ``'skip'`` (default) or ``'raise'`` (re-raise the first failure, after
        recording it in ``failures``).
    :param failures: if given, a list that receives one :class:`SceneFailure` per skipped scene.
    :param load_kwargs: passed to ``load_scene`` (e.g. ``check_files=True``).
    :return: an iterator over the scenes that loaded.
    """
    if on_error not in ("skip", "raise"):
        raise ValueError(f"on_error must be 'skip' or 'raise', got {on_error!r}")
    for name in names:
        try:
            scene = adapter.load_scene(name, **load_kwargs)
        except (DatasetError, KeyError) as exc:
            if isinstance(exc, KeyError):
                reason = f"broken table record: missing key/token {exc}"
            else:
                reason = str(exc)
            if failures is not None:
                failures.append(SceneFailure(scene=name, reason=reason, error=exc))
            if on_error == "raise":
                raise
            log.warning("%s: skipping scene %r: %s", getattr(adapter, "name", "dataset"), name, reason)
            continue
        yield scene


def require_cameras(source: Any, channels: Sequence[str], check_files: bool = False) -> None:
    """Refuse a dataset, scene or frame that lacks cameras a camera stage needs.

    :param source: an adapter (its opened ``cameras``), a :class:`Scene` (every keyframe must
        carry each channel) or a :class:`~datasets.records.Frame` (a keyframe).
    :param channels: the camera channels needed, e.g. ``LssConfig.cameras``.
    :param check_files: also require every needed image file to exist (scenes and frames).
    :raises DatasetError: naming the missing cameras (and the scene and keyframe), or the
        missing image file.
    """
    channels = tuple(channels)
    if isinstance(source, Scene):
        frames, scene = source.keyframes, source.name
    elif isinstance(source, Frame):
        frames, scene = (source,), source.scene
    else:  # an adapter
        have = tuple(getattr(source, "cameras", ()))
        missing = [c for c in channels if c not in have]
        if missing:
            where = getattr(source, "table_root", None) or getattr(source, "dataroot", None)
            raise DatasetError(
                f"this dataset has no camera {', '.join(missing)} (it has "
                f"{', '.join(have) if have else 'no camera at all: LiDAR only'}); "
                "the camera stages need them",
                path=where,
            )
        return
    for frame in frames:
        missing = [c for c in channels if c not in frame.cameras]
        if missing:
            raise DatasetError(
                f"keyframe {frame.token} has no camera {', '.join(missing)}", scene=scene or None
            )
        if check_files:
            for c in channels:
                path = frame.cameras[c].image_path
                if not os.path.isfile(path):
                    raise DatasetError(
                        f"camera image of {c} at keyframe {frame.token} is missing", path=path, scene=scene
                    )


def hash_split(
    names: Iterable[str], val_fraction: float = 0.2, seed: str = "dogmflow"
) -> dict[str, list[str]]:
    """Deterministic train/val split for datasets without an official one.

    Each name goes to ``val`` iff ``sha1(f"{seed}:{name}")``, read as a number in [0, 1) from its
    first 64 bits, is below ``val_fraction``. A scene's split therefore depends on its name and
    the seed only: not on the order of ``names``, the machine, ``PYTHONHASHSEED``, or which other
    scenes are present, so adding scenes never moves existing ones between splits. The val share
    is ``val_fraction`` in expectation, not exactly (a handful of scenes may land all in one split).

    :param names: scene names (duplicates are counted once).
    :param val_fraction: expected fraction of scenes in ``val``, in [0, 1].
    :param seed: salt; change it to draw a different split.
    :return: ``{'train': [...], 'val': [...]}``, each sorted; every name in exactly one of them.
    """
    if not 0.0 <= val_fraction <= 1.0:
        raise ValueError(f"val_fraction must be in [0, 1], got {val_fraction}")
    split: dict[str, list[str]] = {"train": [], "val": []}
    for name in sorted(set(names)):
        digest = hashlib.sha1(f"{seed}:{name}".encode()).digest()
        bucket = int.from_bytes(digest[:8], "big")  # uniform in [0, 2**64); int < float compares exactly
        split["val" if bucket < val_fraction * 2.0**64 else "train"].append(name)
    return split

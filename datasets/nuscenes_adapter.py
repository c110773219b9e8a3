"""nuScenes -> Scene records (also any nuScenes-format version: the realdata slice, our synthetic world).

Frames are every LIDAR_TOP sweep as published, keyframes and the sweeps between them (the
paper quotes 10 Hz; the nuScenes sensor spec says 20 Hz: nothing here assumes a rate). Keyframes
(2 Hz) carry the six surround cameras and the annotation boxes. See :mod:`datasets.devkit_tables`
for the walk and the optional files.

Splits:

- official versions use the devkit's ``create_splits_scenes()``: ``v1.0-mini`` ->
  ``mini_train``/``mini_val`` (``train``/``val`` accepted as aliases), ``v1.0-trainval`` ->
  ``train``/``val``, ``v1.0-test`` -> ``test``; restricted to the scenes the tables hold;
- any other version (``v1.0-derived``, a synthetic world ...) never touches the official split
  table: ``<dataroot>/<version>/splits.json`` if present, else
  :func:`~datasets.adapter.hash_split` of the scene names (deterministic).
"""

from __future__ import annotations

from .categories import AgentClass, nuscenes_agent_class
from .devkit_tables import SURROUND_CAMERAS, DevkitTablesAdapter

#: Official versions -> the split names of ``create_splits_scenes()`` they use.
OFFICIAL_SPLITS: dict[str, tuple[str, ...]] = {
    "v1.0-mini": ("mini_train", "mini_val"),
    "v1.0-trainval": ("train", "val"),
    "v1.0-test": ("test",),
}


class NuScenesAdapter(DevkitTablesAdapter):
    """nuScenes tables through nuscenes-devkit.

    :param dataroot: folder with ``<version>/`` tables and ``samples/``, ``sweeps/``.
    :param version: ``'v1.0-mini'``, ``'v1.0-trainval'``, ``'v1.0-test'`` or a custom version.
    :param cameras: keyframe cameras, default the six surround cameras.
    :param velocity_overrides: ``{annotation_token: [vx, vy] | None}`` (m/s, global), merged over
        ``<dataroot>/boxes_velocity.json`` when that file exists (the realdata slice ships one,
        since its single keyframe gives ``box_velocity`` no neighbours).
    :param verbose: let the devkit print its loading statistics.
    """

    name = "nuscenes"
    default_cameras = SURROUND_CAMERAS
    default_version = "v1.0-mini"

    def agent_class(self, category: str) -> AgentClass:
        return nuscenes_agent_class(category)

    def official_splits(self) -> dict[str, list[str]] | None:
        names = OFFICIAL_SPLITS.get(self.version)
        if names is None:
            return None  # create_splits_scenes knows only the official versions' scenes
        from nuscenes.utils.splits import create_splits_scenes

        table = create_splits_scenes()
        return {split: list(table[split]) for split in names}

    def split_aliases(self) -> dict[str, str]:
        if self.version == "v1.0-mini":
            return {"train": "mini_train", "val": "mini_val"}
        return {}

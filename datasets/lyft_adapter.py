"""Woven Planet Perception (Lyft Level 5 AV dataset) -> Scene records.

The Lyft tables are the nuScenes schema, so nuscenes-devkit's ``NuScenes`` reads them and the walk
of :mod:`datasets.devkit_tables` applies unchanged. Layout expected (as mmdetection3d sets it up)::

    <dataroot>/                     e.g. .../lyft/v1.01-train
        v1.01-train/*.json          the 13 tables (the release's train_data/)
        lidar/  images/  maps/      sensor files and map rasters (train_lidar/, train_images/, train_maps/)

so ``LyftAdapter('<...>/lyft/v1.01-train')`` means ``NuScenes(version='v1.01-train', dataroot=...)``.

Quirks, and what this adapter does about them:

- **Float timestamps** (``1556675185903083.2``, microseconds): rounded to int microseconds.
- **64-hex tokens** instead of nuScenes' 32: tokens are opaque strings, nothing to do.
- **Three LiDARs** (LIDAR_TOP, LIDAR_FRONT_LEFT, LIDAR_FRONT_RIGHT on some hosts): only
  LIDAR_TOP's sweeps make frames; the other two are ignored.
- **CAM_FRONT_ZOOMED**, a seventh, narrow camera: left out by default (it duplicates CAM_FRONT's
  view at a different focal length, and the paper uses 6 cameras); pass ``cameras=LYFT_CAMERAS``
  to load it too.
- **5 Hz LiDAR, every sample a keyframe**: every frame carries cameras and boxes.
- **Flat category names** (``car``, ``other_vehicle`` ...): mapped by
  :func:`~datasets.categories.lyft_agent_class`.
- **No official split** (the public test set has no labels): scenes are split by
  :func:`~datasets.adapter.hash_split` with its defaults (20 % val, seed ``'dogmflow'``; sha1 of
  the scene name, so deterministic and independent of which scenes are present), unless
  ``<dataroot>/<version>/splits.json`` gives one.
- **Cut-out tables** (e.g. the one-sample test slice): ``prev``/``next``, ``first_sample_token``
  and instance links point at records that are not there. The walk starts at the earliest sample
  present and stops at the first missing hop with a warning; ``box_velocity`` raising
  ``KeyError`` gives NaN velocities.
- ``num_lidar_pts`` is ``-1`` (not annotated) in the releases seen so far: kept as is.
"""

from __future__ import annotations

from .categories import AgentClass, lyft_agent_class
from .devkit_tables import SURROUND_CAMERAS, DevkitTablesAdapter

#: All seven Woven Planet cameras: the six surround ones and CAM_FRONT_ZOOMED.
LYFT_CAMERAS: tuple[str, ...] = SURROUND_CAMERAS + ("CAM_FRONT_ZOOMED",)


class LyftAdapter(DevkitTablesAdapter):
    """Woven Planet / Lyft Level 5 perception tables through nuscenes-devkit.

    :param dataroot: folder holding ``<version>/`` tables and ``lidar/``, ``images/``.
    :param version: table folder, ``'v1.01-train'``.
    :param cameras: keyframe cameras, default the six surround cameras (no CAM_FRONT_ZOOMED).
    :param velocity_overrides: ``{annotation_token: [vx, vy] | None}`` (m/s, global), merged over
        ``<dataroot>/boxes_velocity.json`` if present.
    :param verbose: let the devkit print its loading statistics.
    """

    name = "lyft"
    default_cameras = SURROUND_CAMERAS
    default_version = "v1.01-train"

    def agent_class(self, category: str) -> AgentClass:
        return lyft_agent_class(category)

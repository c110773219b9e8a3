"""A synthetic driving world written as a real nuScenes dataroot, with exact ground truth.

``generate_world(out, n_scenes, seed)`` writes tables, LiDAR sweeps, camera JPEGs, a map raster
and a truth sidecar; ``NuScenes(version='v1.0-synthetic', dataroot=out)`` loads it.
"""

from .config import TOPOLOGIES, SynthConfig

__all__ = ["TOPOLOGIES", "SynthConfig", "WorldSummary", "generate_world"]


def __getattr__(name: str):
    # The writer pulls in Numba, OpenCV and shapely: loaded when first used, so that the CLI's
    # parser (which lists the topologies) starts without them.
    if name in ("WorldSummary", "generate_world"):
        from . import world

        return getattr(world, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

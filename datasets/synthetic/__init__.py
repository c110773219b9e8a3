"""A synthetic driving world written as a real nuScenes dataroot, with exact ground truth.

``generate_world(out, n_scenes, seed)`` writes tables, LiDAR sweeps, camera JPEGs, a map raster
and a truth sidecar; ``NuScenes(version='v1.0-synthetic', dataroot=out)`` loads it.
"""

from .config import SynthConfig
from .world import WorldSummary, generate_world

__all__ = ["SynthConfig", "WorldSummary", "generate_world"]

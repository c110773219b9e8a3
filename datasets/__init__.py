"""datasets: the data contract. Raw dataset -> Scene/Frame records; geometry and the grid spec.

Adapters share one small interface, :class:`datasets.adapter.DatasetAdapter`:
``scene_names(split)`` and ``load_scene(name)``. This package imports nothing else of dogmflow.
"""

from .categories import AgentClass
from .errors import DatasetError
from .grid import DOGM_GRID, SAMPLE_GRID, GridSpec
from .records import Box, Camera, Frame, LidarSweep, Scene

__all__ = [
    "AgentClass",
    "Box",
    "Camera",
    "DatasetError",
    "DOGM_GRID",
    "Frame",
    "GridSpec",
    "LidarSweep",
    "SAMPLE_GRID",
    "Scene",
]

"""Map raw dataset categories to the four agent classes that dogmflow rasterises.

docs/design.md: vehicles = nuScenes ``vehicle.{car,truck,bus.*,trailer,construction,emergency.*}``;
cyclists = ``vehicle.{bicycle,motorcycle}``; pedestrians = ``human.pedestrian.*``.
Woven Planet / Lyft uses flat names (``car``, ``other_vehicle``, ``bicycle`` ...), mapped the same way.
"""

from __future__ import annotations

from enum import Enum


class AgentClass(str, Enum):
    VEHICLE = "vehicle"
    PEDESTRIAN = "pedestrian"
    CYCLIST = "cyclist"
    OTHER = "other"


_NUSCENES_VEHICLE_PREFIXES = (
    "vehicle.car",
    "vehicle.truck",
    "vehicle.bus.",
    "vehicle.trailer",
    "vehicle.construction",
    "vehicle.emergency.",
)
_NUSCENES_CYCLIST = ("vehicle.bicycle", "vehicle.motorcycle")

_LYFT = {
    "car": AgentClass.VEHICLE,
    "truck": AgentClass.VEHICLE,
    "bus": AgentClass.VEHICLE,
    "other_vehicle": AgentClass.VEHICLE,
    "emergency_vehicle": AgentClass.VEHICLE,
    "bicycle": AgentClass.CYCLIST,
    "motorcycle": AgentClass.CYCLIST,
    "pedestrian": AgentClass.PEDESTRIAN,
    "animal": AgentClass.OTHER,
}


def nuscenes_agent_class(category: str) -> AgentClass:
    """Agent class of a nuScenes category name such as ``vehicle.bus.rigid``."""
    if category in _NUSCENES_CYCLIST:
        return AgentClass.CYCLIST
    if category.startswith(_NUSCENES_VEHICLE_PREFIXES) or category in ("vehicle.bus", "vehicle.emergency"):
        return AgentClass.VEHICLE
    if category.startswith("human.pedestrian"):
        return AgentClass.PEDESTRIAN
    return AgentClass.OTHER


def lyft_agent_class(category: str) -> AgentClass:
    """Agent class of a Woven Planet / Lyft Level 5 category name such as ``other_vehicle``."""
    return _LYFT.get(category, AgentClass.OTHER)

"""nuScenes category name -> detection class (the detection benchmark's mapping).

This is the nuscenes-devkit's `category_to_detection_name` (nuscenes/eval/detection/utils.py),
matched by category *name*, never by index. Categories without a detection class
(animal, debris, emergency vehicles, personal mobility, strollers, wheelchairs,
bicycle racks, ...) map to ''.
"""
from __future__ import annotations

# The 10 detection classes, in the devkit's DETECTION_NAMES order.
DETECTION_CLASSES: tuple[str, ...] = (
    "car", "truck", "bus", "trailer", "construction_vehicle",
    "pedestrian", "motorcycle", "bicycle", "traffic_cone", "barrier",
)

CATEGORY_TO_DETECTION: dict[str, str] = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}


def category_to_detection_name(category_name: str) -> str:
    """Detection class of a nuScenes category name, or '' when it has none."""
    return CATEGORY_TO_DETECTION.get(category_name, "")

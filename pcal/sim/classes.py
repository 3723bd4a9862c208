"""The simulator's own classes and, per domain, the native raw ids they are written as."""

from __future__ import annotations

#: Classes of scene parts, in a fixed order (the index is the class code in arrays).
SIM_CLASSES: tuple[str, ...] = (
    "road", "lane-marking", "parking", "sidewalk", "terrain", "building", "fence", "pole",
    "traffic-sign", "trunk", "vegetation", "car", "truck", "bus", "bicycle", "motorcycle",
    "person", "bicyclist", "ridden-bicycle", "motorcyclist", "ridden-motorcycle",
    "garbage-can", "cone", "ego-vehicle",
)
CODE = {name: i for i, name in enumerate(SIM_CLASSES)}

#: Material reflectivity of each class, for the intensity models.
REFLECTIVITY: dict[str, float] = {
    "road": 0.3, "lane-marking": 0.85, "parking": 0.32, "sidewalk": 0.4, "terrain": 0.5,
    "building": 0.5, "fence": 0.55, "pole": 0.5, "traffic-sign": 0.95, "trunk": 0.45,
    "vegetation": 0.6, "car": 0.35, "truck": 0.4, "bus": 0.4, "bicycle": 0.4,
    "motorcycle": 0.4, "person": 0.42, "bicyclist": 0.42, "ridden-bicycle": 0.4,
    "motorcyclist": 0.42, "ridden-motorcycle": 0.4, "garbage-can": 0.45, "cone": 0.85,
    "ego-vehicle": 0.3,
}

# Raw ids per domain: class -> id, or a tuple of ids chosen per instance (e.g. SynLiDAR's
# female / male / kid persons). MOVING_IDS overrides the id of moving objects. Only nuScenes
# keeps points on the sensor's own vehicle; elsewhere they are dropped (NO_POINT).
RAW_IDS: dict[str, dict[str, int | tuple[int, ...]]] = {
    "semantickitti": {
        "road": 40, "lane-marking": 60, "parking": 44, "sidewalk": 48, "terrain": 72,
        "building": 50, "fence": 51, "pole": 80, "traffic-sign": 81, "trunk": 71,
        "vegetation": 70, "car": 10, "truck": 18, "bus": 13, "bicycle": 11, "motorcycle": 15,
        "person": 30, "bicyclist": 31, "ridden-bicycle": 31, "motorcyclist": 32,
        "ridden-motorcycle": 32, "garbage-can": 99, "cone": 99, "ego-vehicle": -1,
    },
    "nuscenes": {
        "road": 24, "lane-marking": 24, "parking": 24, "sidewalk": 26, "terrain": 27,
        "building": 28, "fence": 28, "pole": 28, "traffic-sign": 28, "trunk": 30,
        "vegetation": 30, "car": 17, "truck": 23, "bus": 16, "bicycle": 14, "motorcycle": 21,
        "person": 2, "bicyclist": 2, "ridden-bicycle": 14, "motorcyclist": 2,
        "ridden-motorcycle": 21, "garbage-can": 11, "cone": 12, "ego-vehicle": 31,
    },
    "synlidar": {
        "road": 8, "lane-marking": 8, "parking": 10, "sidewalk": 9, "terrain": 22,
        "building": 18, "fence": 26, "pole": 24, "traffic-sign": 23, "trunk": 21,
        "vegetation": 20, "car": 1, "truck": 3, "bus": 4, "bicycle": 5, "motorcycle": 6,
        "person": (12, 13, 14), "bicyclist": 16, "ridden-bicycle": 16, "motorcyclist": 17,
        "ridden-motorcycle": 17, "garbage-can": 27, "cone": 25, "ego-vehicle": -1,
    },
    "semanticposs": {
        "road": 22, "lane-marking": 22, "parking": 22, "sidewalk": 22, "terrain": 22,
        "building": 15, "fence": 17, "pole": 13, "traffic-sign": (10, 11, 12), "trunk": 8,
        "vegetation": 9, "car": 7, "truck": 0, "bus": 0, "bicycle": 21, "motorcycle": 21,
        "person": (4, 5), "bicyclist": 6, "ridden-bicycle": 6, "motorcyclist": 6,
        "ridden-motorcycle": 6, "garbage-can": 14, "cone": 16, "ego-vehicle": -1,
    },
}

#: The raw id of a point that a dataset does not record.
NO_POINT = -1

MOVING_IDS: dict[str, dict[str, int]] = {
    "semantickitti": {
        "car": 252, "truck": 258, "bus": 257, "person": 254, "bicyclist": 253,
        "ridden-bicycle": 253, "motorcyclist": 255, "ridden-motorcycle": 255,
    },
}


def raw_id(dataset: str, sim_class: str, instance: int, moving: bool) -> int:
    """The raw id ``dataset`` gives a part of ``sim_class`` (instance picks a variant).

    Examples
    --------
    >>> raw_id("semantickitti", "car", 3, moving=True), raw_id("synlidar", "person", 4, False)
    (252, 13)
    """
    if moving and sim_class in MOVING_IDS.get(dataset, {}):
        return MOVING_IDS[dataset][sim_class]
    ids = RAW_IDS[dataset][sim_class]
    return ids[instance % len(ids)] if isinstance(ids, tuple) else ids

"""Class maps: native raw label ids -> the unified train ids of a benchmark task.

The tables are those of ``shared/spec/class-maps.md``. Train id 0 is "ignored"; classes are
``1..C``. Mapping is one lookup-table gather, never a Python loop over points.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pcal.datasets.formats import NativeFormat, get_format
from pcal.errors import BadFileError, OptionError, lookup
from pcal.fileio import parse_yaml, read_text

#: Native formats and the raw ids each defines (id -> name).
RAW_CLASSES: dict[str, dict[int, str]] = {
    "semantickitti": {
        0: "unlabeled", 1: "outlier", 10: "car", 11: "bicycle", 13: "bus", 15: "motorcycle",
        16: "on-rails", 18: "truck", 20: "other-vehicle", 30: "person", 31: "bicyclist",
        32: "motorcyclist", 40: "road", 44: "parking", 48: "sidewalk", 49: "other-ground",
        50: "building", 51: "fence", 52: "other-structure", 60: "lane-marking", 70: "vegetation",
        71: "trunk", 72: "terrain", 80: "pole", 81: "traffic-sign", 99: "other-object",
        252: "moving-car", 253: "moving-bicyclist", 254: "moving-person",
        255: "moving-motorcyclist", 256: "moving-on-rails", 257: "moving-bus",
        258: "moving-truck", 259: "moving-other-vehicle",
    },
    "synlidar": {
        0: "unlabeled", 1: "car", 2: "pick-up", 3: "truck", 4: "bus", 5: "bicycle",
        6: "motorcycle", 7: "other-vehicle", 8: "road", 9: "sidewalk", 10: "parking",
        11: "other-ground", 12: "female", 13: "male", 14: "kid", 15: "crowd", 16: "bicyclist",
        17: "motorcyclist", 18: "building", 19: "other-structure", 20: "vegetation", 21: "trunk",
        22: "terrain", 23: "traffic-sign", 24: "pole", 25: "traffic-cone", 26: "fence",
        27: "garbage-can", 28: "electric-box", 29: "table", 30: "chair", 31: "bench",
        32: "other-object",
    },
    "semanticposs": {
        0: "unlabeled", 4: "person", 5: "people", 6: "rider", 7: "car", 8: "trunk",
        9: "plants", 10: "traffic-sign-1", 11: "traffic-sign-2", 12: "traffic-sign-3",
        13: "pole", 14: "garbage-can", 15: "building", 16: "cone/stone", 17: "fence",
        21: "bike", 22: "ground",
        # 1-3 and 18-20 are defined by the format but unused or unlabeled.
        1: "unused", 2: "unused", 3: "unused", 18: "unused", 19: "unused", 20: "unused",
    },
    "nuscenes": {
        0: "noise", 1: "animal", 2: "human.pedestrian.adult", 3: "human.pedestrian.child",
        4: "human.pedestrian.construction_worker", 5: "human.pedestrian.personal_mobility",
        6: "human.pedestrian.police_officer", 7: "human.pedestrian.stroller",
        8: "human.pedestrian.wheelchair", 9: "movable_object.barrier",
        10: "movable_object.debris", 11: "movable_object.pushable_pullable",
        12: "movable_object.trafficcone", 13: "static_object.bicycle_rack",
        14: "vehicle.bicycle", 15: "vehicle.bus.bendy", 16: "vehicle.bus.rigid",
        17: "vehicle.car", 18: "vehicle.construction", 19: "vehicle.emergency.ambulance",
        20: "vehicle.emergency.police", 21: "vehicle.motorcycle", 22: "vehicle.trailer",
        23: "vehicle.truck", 24: "flat.driveable_surface", 25: "flat.other", 26: "flat.sidewalk",
        27: "flat.terrain", 28: "static.manmade", 29: "static.other", 30: "static.vegetation",
        31: "vehicle.ego",
    },
}

#: SemanticKITTI's colour map (its yaml stores BGR), by SemanticKITTI raw id.
_KITTI_BGR: dict[int, tuple[int, int, int]] = {
    10: (245, 150, 100), 11: (245, 230, 100), 15: (150, 60, 30), 18: (180, 30, 80),
    20: (255, 0, 0), 30: (30, 30, 255), 31: (200, 40, 255), 32: (90, 30, 150),
    40: (255, 0, 255), 44: (255, 150, 255), 48: (75, 0, 75), 49: (75, 0, 175),
    50: (0, 200, 255), 51: (50, 120, 255), 70: (0, 175, 0), 71: (0, 60, 135),
    72: (80, 240, 150), 80: (150, 240, 255), 81: (0, 0, 255),
}

#: Colour (RGB) that pcal draws ignored points with.
IGNORED_RGB = (128, 128, 128)


def kitti_rgb(raw_id: int) -> tuple[int, int, int]:
    """RGB colour of a SemanticKITTI raw class (the yaml's BGR, reversed)."""
    b, g, r = _KITTI_BGR[raw_id]
    return (r, g, b)


#: Fixed palette for classes with no SemanticKITTI counterpart (RGB).
EXTRA_RGB: dict[str, tuple[int, int, int]] = {
    "garbage-can": (0, 128, 128),
    "cone/stone": (255, 165, 0),
}


@dataclass(frozen=True)
class UserFormat:
    """A format that a class map defines for a dataset of its own ontology: the KITTI layout
    (``sequences/SS/velodyne/*.bin`` float32 x4, ``labels/*.label`` uint32), its raw ids and
    their names, its intensity scale and (optionally) its train / val sequences."""

    native: NativeFormat
    raw_classes: dict[int, str]

    def to_dict(self) -> dict:
        data = {"name": self.native.name, "intensity_scale": self.native.intensity_scale,
                "raw_classes": dict(sorted(self.raw_classes.items()))}
        if self.native.train is not None:
            data.update(train=list(self.native.train), val=list(self.native.val))
        return data


@dataclass(frozen=True)
class ClassMap:
    """The unified label space of one task and how each side's raw ids map into it.

    ``source`` and ``target`` map raw id -> unified id (1..C); raw ids not listed map to 0.
    """

    task: str
    classes: tuple[str, ...]
    colors: tuple[tuple[int, int, int], ...]
    source_format: str
    target_format: str
    source: dict[int, int] = field(repr=False)
    target: dict[int, int] = field(repr=False)
    #: Formats this map defines itself (a dataset of its own ontology), by name.
    user_formats: dict[str, UserFormat] = field(default_factory=dict, repr=False)

    def native_format(self, name: str) -> NativeFormat:
        """The format ``name``: one this map defines, else a built-in one."""
        if name in self.user_formats:
            return self.user_formats[name].native
        return get_format(name)

    def raw_classes(self, name: str) -> dict[int, str]:
        """raw id -> class name of the format ``name`` (this map's own, or a built-in one)."""
        return _raw_classes(name, self.user_formats)

    @property
    def num_classes(self) -> int:
        """C, the number of classes (train ids 1..C)."""
        return len(self.classes)

    def format_of(self, side: str) -> str:
        """Native format of ``side`` ('source' or 'target')."""
        return {"source": self.source_format, "target": self.target_format}[check_side(side)]

    def raw_map(self, side: str) -> dict[int, int]:
        """raw id -> unified id for ``side``."""
        return {"source": self.source, "target": self.target}[check_side(side)]

    def lookup_table(self, side: str, size: int = 1 << 16) -> np.ndarray:
        """A ``uint8`` table ``lut`` with ``lut[raw] == unified id`` (0 where unmapped).

        Examples
        --------
        >>> cm = TASKS["nus2kitti"]
        >>> cm.lookup_table("source")[[17, 24, 31]].tolist()
        [1, 3, 0]
        """
        lut = np.zeros(size, dtype=np.uint8)
        raw = self.raw_map(side)
        lut[list(raw)] = list(raw.values())
        return lut

    def inverse(self, side: str) -> dict[int, int]:
        """unified id -> raw id for export (the smallest raw id of each class; 0 -> 0)."""
        inv: dict[int, int] = {0: 0}
        for raw, unified in sorted(self.raw_map(side).items()):
            inv.setdefault(unified, raw)
        return inv

    def to_dict(self) -> dict:
        """The map as plain data, in the shape that :func:`load_class_map` reads."""
        rows = []
        for i, (name, rgb) in enumerate(zip(self.classes, self.colors), start=1):
            rows.append({
                "id": i,
                "name": name,
                "color": list(rgb),
                "source": sorted(r for r, u in self.source.items() if u == i),
                "target": sorted(r for r, u in self.target.items() if u == i),
            })
        return {
            "task": self.task,
            "source_format": self._format_data(self.source_format),
            "target_format": self._format_data(self.target_format),
            "classes": rows,
        }

    def _format_data(self, name: str) -> str | dict:
        user = self.user_formats.get(name)
        return name if user is None else user.to_dict()


def raw_id_table(unified_to_raw: dict[int, int], num_classes: int) -> np.ndarray:
    """(C + 1,) uint32 lookup: unified id -> raw id (0 for ignored and unmapped classes).

    Examples
    --------
    >>> raw_id_table({0: 0, 1: 10, 2: 40}, 3).tolist()
    [0, 10, 40, 0]
    """
    table = np.zeros(num_classes + 1, dtype=np.uint32)
    for unified, raw in unified_to_raw.items():
        table[int(unified)] = raw
    return table


def check_side(side: str) -> str:
    """Return ``side`` if it is 'source' or 'target', else raise :class:`OptionError`."""
    if side not in ("source", "target"):
        raise OptionError("--side", f"unknown side {side!r} (choose source or target)")
    return side


def _task(task, source_format, target_format, rows) -> ClassMap:
    """Build a ClassMap from rows of (name, rgb, source raw ids, target raw ids)."""
    source = {raw: i for i, row in enumerate(rows, start=1) for raw in row[2]}
    target = {raw: i for i, row in enumerate(rows, start=1) for raw in row[3]}
    return ClassMap(
        task=task,
        classes=tuple(row[0] for row in rows),
        colors=tuple(tuple(row[1]) for row in rows),
        source_format=source_format,
        target_format=target_format,
        source=source,
        target=target,
    )


K = kitti_rgb
_SEVEN = [  # (name, rgb, SemanticKITTI raw, nuScenes raw)
    ("vehicle", K(10), [10, 252], [17, 20]),
    ("person", K(30), [30, 254], [2, 3, 4, 6]),
    ("road", K(40), [40, 44, 60], [24]),
    ("sidewalk", K(48), [48], [26]),
    ("terrain", K(72), [72], [27]),
    ("manmade", K(50), [50, 51, 80, 81], [28]),
    ("vegetation", K(70), [70, 71], [30]),
]


def _swap_sides(rows):
    return [(name, rgb, b, a) for name, rgb, a, b in rows]


#: The built-in tasks of the spec, by name.
TASKS: dict[str, ClassMap] = {
    "syn2kitti": _task("syn2kitti", "synlidar", "semantickitti", [
        # (name, rgb, SynLiDAR raw, SemanticKITTI raw)
        ("car", K(10), [1], [10, 252]),
        ("bicycle", K(11), [5], [11]),
        ("motorcycle", K(15), [6], [15]),
        ("truck", K(18), [3], [18, 258]),
        ("other-vehicle", K(20), [4, 7], [13, 16, 20, 256, 257, 259]),
        ("person", K(30), [12, 13, 14], [30, 254]),
        ("bicyclist", K(31), [16], [31, 253]),
        ("motorcyclist", K(32), [17], [32, 255]),
        ("road", K(40), [8], [40, 60]),
        ("parking", K(44), [10], [44]),
        ("sidewalk", K(48), [9], [48]),
        ("other-ground", K(49), [11], [49]),
        ("building", K(50), [18], [50]),
        ("fence", K(51), [26], [51]),
        ("vegetation", K(70), [20], [70]),
        ("trunk", K(71), [21], [71]),
        ("terrain", K(72), [22], [72]),
        ("pole", K(80), [24], [80]),
        ("traffic-sign", K(81), [23], [81]),
    ]),
    "syn2poss": _task("syn2poss", "synlidar", "semanticposs", [
        # (name, rgb, SynLiDAR raw, SemanticPOSS raw)
        ("car", K(10), [1], [7]),
        ("bike", K(11), [5], [21]),
        ("person", K(30), [12, 13, 14], [4, 5]),
        ("rider", K(31), [16, 17], [6]),
        ("ground", K(40), [8], [22]),
        ("building", K(50), [18], [15]),
        ("fence", K(51), [26], [17]),
        ("plants", K(70), [20], [9]),
        ("trunk", K(71), [21], [8]),
        ("pole", K(80), [24], [13]),
        ("traffic-sign", K(81), [23], [10, 11, 12]),
        ("garbage-can", EXTRA_RGB["garbage-can"], [27], [14]),
        ("cone/stone", EXTRA_RGB["cone/stone"], [25], [16]),
    ]),
    "kitti2nus": _task("kitti2nus", "semantickitti", "nuscenes", _SEVEN),
    "nus2kitti": _task("nus2kitti", "nuscenes", "semantickitti", _swap_sides(_SEVEN)),
}


def get_task(name: str) -> ClassMap:
    """The built-in task ``name``; raises :class:`OptionError` for an unknown one."""
    return lookup(TASKS, name, "--task", "task")


def _bad(path: Path, reason: str) -> OptionError:
    return OptionError(path, f"invalid class map: {reason}")


def _raw_ids(path: Path, row: dict, side: str, fmt: str,
             raw_classes: dict[int, str]) -> list[int]:
    ids = row.get(side, [])
    if not isinstance(ids, list) or not all(isinstance(i, int) for i in ids):
        raise _bad(path, f"class {row.get('name')!r}: {side} must be a list of integers")
    unknown = sorted(set(ids) - set(raw_classes))
    if unknown:
        raise _bad(path, f"class {row.get('name')!r}: {fmt} defines no raw id {unknown[0]}")
    return ids


def class_map_from_dict(data: dict, path: Path) -> ClassMap:
    """Validate plain data in the shape of :meth:`ClassMap.to_dict` and build the map."""
    if not isinstance(data, dict):
        raise _bad(path, "expected a mapping with task, source_format, target_format, classes")
    for key in ("task", "source_format", "target_format", "classes"):
        if key not in data:
            raise _bad(path, f"missing key {key!r}")
    user = {}
    for key in ("source_format", "target_format"):
        if not isinstance(data[key], dict | str):
            raise _bad(path, f"{key} must be a format's name or a mapping, not "
                             f"{type(data[key]).__name__}")
        if isinstance(data[key], dict):
            fmt = _user_format(data[key], path, key)
            user[fmt.native.name] = fmt
            data = {**data, key: fmt.native.name}
        elif data[key] not in RAW_CLASSES:
            raise _bad(path, f"{key} {data[key]!r} is not one of {', '.join(RAW_CLASSES)}, nor "
                             "a format of your own (name, raw_classes: see the README)")
    rows = data["classes"]
    if not isinstance(rows, list) or not rows or len(rows) > 255:
        raise _bad(path, "classes must be a list of 1 to 255 entries")
    parsed, seen = [], {"source": set(), "target": set()}
    for i, row in enumerate(rows, start=1):
        if not isinstance(row, dict) or not isinstance(row.get("name"), str) or not row["name"]:
            raise _bad(path, f"class {i} needs a name")
        if any(row["name"] == p[0] for p in parsed):
            raise _bad(path, f"class {row['name']!r} is named twice")
        if row.get("id", i) != i:
            raise _bad(path, f"class {row['name']!r} has id {row['id']}, expected {i}")
        color = row.get("color", [0, 0, 0])
        if not (isinstance(color, list) and len(color) == 3
                and all(isinstance(c, int) and 0 <= c <= 255 for c in color)):
            raise _bad(path, f"class {row['name']!r}: color must be three integers 0-255")
        ids = {}
        for side, fmt_key in (("source", "source_format"), ("target", "target_format")):
            ids[side] = _raw_ids(path, row, side, data[fmt_key],
                                 _raw_classes(data[fmt_key], user))
            twice = seen[side] & set(ids[side])
            if twice:
                raise _bad(path, f"{side} raw id {min(twice)} is mapped to two classes")
            seen[side] |= set(ids[side])
        parsed.append((row["name"], color, ids["source"], ids["target"]))
    return replace(_task(str(data["task"]), data["source_format"], data["target_format"],
                         parsed), user_formats=user)


def _raw_classes(name: str, user_formats: dict[str, UserFormat]) -> dict[int, str]:
    """raw id -> class name of the format ``name``: one of ``user_formats``, else built in."""
    return user_formats[name].raw_classes if name in user_formats else RAW_CLASSES[name]


def _user_format(data: dict, path: Path, key: str) -> UserFormat:
    """A format of the map's own: ``{name, raw_classes: {id: name}, intensity_scale, train,
    val}`` (KITTI layout; without ``train``, val is a seeded share of each sequence)."""
    name = data.get("name")
    if not isinstance(name, str) or not name or name in RAW_CLASSES:
        raise _bad(path, f"{key}: a format of your own needs a new name (not "
                         f"{', '.join(RAW_CLASSES)})")
    raw = data.get("raw_classes")
    if (not isinstance(raw, dict) or not raw
            or not all(isinstance(k, int) and 0 <= k < 1 << 16 and isinstance(v, str)
                       for k, v in raw.items())):
        raise _bad(path, f"{key} {name}: raw_classes must map raw ids 0-65535 to names")
    scale = data.get("intensity_scale", 1.0)
    if not isinstance(scale, int | float) or not 0 < scale < float("inf"):
        raise _bad(path, f"{key} {name}: intensity_scale must be a positive number")
    train, val = data.get("train"), data.get("val", [])
    for split, seqs in (("train", train or []), ("val", val)):
        if not isinstance(seqs, list) or not all(isinstance(q, str) for q in seqs):
            raise _bad(path, f"{key} {name}: {split} must be a list of sequence names")
    native = NativeFormat(name, "kitti", float(scale),
                          train=None if train is None else tuple(train), val=tuple(val))
    return UserFormat(native, dict(raw))


def load_class_map(path: str | Path) -> ClassMap:
    """Read a user class map from YAML (the shape of :meth:`ClassMap.to_dict`)."""
    path = Path(path)
    text = read_text(path)
    try:
        data = parse_yaml(path, text)
    except BadFileError as e:
        raise _bad(path, e.reason) from None
    return class_map_from_dict(data, path)

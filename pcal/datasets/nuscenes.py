"""nuScenes-lidarseg files and tables, read without the nuScenes devkit.

Scans: ``samples/LIDAR_TOP/*.pcd.bin`` (float32 x, y, z, intensity 0-255, ring). Labels:
``lidarseg/<version>/<sample_data_token>_lidarseg.bin`` (uint8 per point). Scans and labels are
paired through the json tables ``<version>/sample_data.json`` and ``<version>/lidarseg.json``;
``sample.json`` and ``scene.json``, where present, give each scan its scene (and so its official
split). Without tables, a CSV file of ``scan_path,label_path`` rows pairs them.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pcal.datasets.binfiles import read_records
from pcal.errors import BadFileError
from pcal.fileio import atomic_write_array, atomic_write_text, parse_json, read_text

POINT_COLUMNS = 5
INTENSITY_MAX = 255.0

# The official val scenes of v1.0-trainval and v1.0-mini (nuscenes-devkit utils/splits.py);
# every other trainval (mini) scene is train. Written as ranges of scene numbers.
_VAL_SCENES = ("3,12-18,35-36,38-39,92-110,221,268-278,329-332,344-346,519-524,552-565,625-627,"
               "629-630,632-638,770-771,775,777-778,780-784,794-800,802,904-917,919-931,962-963,"
               "966-969,971-972,1059-1073")
_MINI_VAL_SCENES = "103,916"


def _scene_names(ranges: str) -> frozenset[str]:
    names = set()
    for part in ranges.split(","):
        lo, _, hi = part.partition("-")
        names.update(f"scene-{n:04d}" for n in range(int(lo), int(hi or lo) + 1))
    return frozenset(names)


VAL_SCENES = _scene_names(_VAL_SCENES)
MINI_VAL_SCENES = _scene_names(_MINI_VAL_SCENES)


def official_split(scene: str, version: str) -> str:
    """The official split ('train', 'val' or 'test') of ``scene`` in table ``version``."""
    if version.endswith("test"):
        return "test"
    val = MINI_VAL_SCENES if version.endswith("mini") else VAL_SCENES
    return "val" if scene in val else "train"


@dataclass(frozen=True)
class Sample:
    """A labelled LIDAR_TOP scan: its files, and its scene and time where the tables say."""

    scan: Path
    label: Path
    scene: str | None = None
    timestamp: int = 0


def read_points(path: str | Path) -> np.ndarray:
    """Memory-map a nuScenes ``.pcd.bin`` as float32 (N, 5)."""
    return read_records(path, np.float32, POINT_COLUMNS)


def read_lidarseg(path: str | Path) -> np.ndarray:
    """Memory-map a ``_lidarseg.bin`` as uint8 (N,)."""
    return read_records(path, np.uint8)


def _load_table(path: Path) -> list[dict]:
    table = parse_json(path, read_text(path))
    if not isinstance(table, list) or not all(isinstance(r, dict) for r in table):
        raise BadFileError(path, "expected a JSON list of records")
    return table


def _field(path: Path, record: dict, key: str, kind: type = str, default=None):
    """``record[key]``, which must be a ``kind`` (``default`` where absent, if given)."""
    if key not in record and default is not None:
        return default
    try:
        value = record[key]
    except KeyError:
        raise BadFileError(path, f"a record has no {key!r} field") from None
    if not isinstance(value, kind) or isinstance(value, bool):
        raise BadFileError(path, f"a record's {key!r} is {value!r}, not a {kind.__name__}")
    return value


def table_versions(root: str | Path) -> list[Path]:
    """Folders ``ROOT/<version>`` that hold both ``sample_data.json`` and ``lidarseg.json``."""
    return sorted(p.parent for p in Path(root).glob("*/lidarseg.json")
                  if (p.parent / "sample_data.json").is_file())


def _scenes_by_sample(version_dir: Path) -> dict[str, str]:
    """sample token -> scene name, or {} where sample.json / scene.json are absent."""
    sample_json, scene_json = version_dir / "sample.json", version_dir / "scene.json"
    if not (sample_json.is_file() and scene_json.is_file()):
        return {}
    scene_names = {_field(scene_json, r, "token"): _field(scene_json, r, "name")
                   for r in _load_table(scene_json)}
    return {_field(sample_json, r, "token"): scene_names.get(_field(sample_json, r, "scene_token"))
            for r in _load_table(sample_json)}


def samples_from_tables(root: str | Path, version_dir: Path) -> list[Sample]:
    """Pair scans and labels through the tables in ``version_dir``, ordered by scene and time."""
    root = Path(root)
    sd_json, seg_json = version_dir / "sample_data.json", version_dir / "lidarseg.json"
    sample_data = {_field(sd_json, r, "token"): r for r in _load_table(sd_json)}
    scenes = _scenes_by_sample(version_dir)
    samples = []
    for record in _load_table(seg_json):
        token = _field(seg_json, record, "sample_data_token")
        if token not in sample_data:
            raise BadFileError(seg_json, f"sample_data_token {token} is not in {sd_json.name}")
        sd = sample_data[token]
        samples.append(Sample(
            scan=root / _field(sd_json, sd, "filename"),
            label=root / _field(seg_json, record, "filename"),
            scene=scenes.get(sd.get("sample_token")),
            timestamp=_field(sd_json, sd, "timestamp", int, default=0),
        ))
    return sorted(samples, key=lambda s: (s.scene or "", s.timestamp, str(s.scan)))


def samples_from_pairs(root: str | Path, pairs_csv: str | Path) -> list[Sample]:
    """Pair scans and labels from a CSV of ``scan_path,label_path`` rows (relative to ROOT)."""
    root, pairs_csv = Path(root), Path(pairs_csv)
    rows = list(csv.reader(read_text(pairs_csv).splitlines()))
    if rows and rows[0][:2] == ["scan_path", "label_path"]:
        rows = rows[1:]
    samples = []
    for line, row in enumerate(rows, start=1):
        if not row:
            continue
        if len(row) != 2:
            raise BadFileError(pairs_csv, f"row {line} has {len(row)} fields, expected 2")
        samples.append(Sample(scan=root / row[0].strip(), label=root / row[1].strip()))
    if not samples:
        raise BadFileError(pairs_csv, "no scan_path,label_path rows")
    return samples


def write_sample(root: str | Path, name: str, token: str, points: np.ndarray,
                 labels: np.ndarray, version: str = "v1.0-trainval") -> tuple[Path, Path]:
    """Write one scan (N, 5) and its lidarseg labels in the nuScenes layout."""
    root = Path(root)
    scan = root / "samples" / "LIDAR_TOP" / f"{name}.pcd.bin"
    label = root / "lidarseg" / version / f"{token}_lidarseg.bin"
    atomic_write_array(scan, np.asarray(points, dtype=np.float32).reshape(-1, POINT_COLUMNS))
    atomic_write_array(label, np.asarray(labels, dtype=np.uint8))
    return scan, label


def write_tables(root: str | Path, samples: list[tuple[str, Path, Path, str, int]],
                 version: str = "v1.0-trainval") -> Path:
    """Write minimal ``sample_data.json``, ``lidarseg.json``, ``sample.json``, ``scene.json``.

    ``samples`` holds (sample_data token, scan path, label path, scene name, timestamp).
    """
    root = Path(root)
    out = root / version
    scenes = sorted({scene for *_, scene, _ in samples})
    scene_token = {name: f"scene{i:028d}" for i, name in enumerate(scenes)}
    sample_data, lidarseg, sample = [], [], []
    for token, scan, label, scene, timestamp in samples:
        sample_token = f"s{token[1:]}"
        sample_data.append({"token": token, "sample_token": sample_token, "timestamp": timestamp,
                            "filename": scan.relative_to(root).as_posix(), "is_key_frame": True,
                            "fileformat": "pcd"})
        lidarseg.append({"token": f"l{token[1:]}", "sample_data_token": token,
                         "filename": label.relative_to(root).as_posix()})
        sample.append({"token": sample_token, "timestamp": timestamp,
                       "scene_token": scene_token[scene]})
    tables = {
        "sample_data.json": sample_data, "lidarseg.json": lidarseg, "sample.json": sample,
        "scene.json": [{"token": t, "name": n} for n, t in scene_token.items()],
    }
    for name, table in tables.items():
        atomic_write_text(out / name, json.dumps(table, indent=1))
    return out

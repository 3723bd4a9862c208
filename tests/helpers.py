"""What the tests share: small native datasets written with pcal's own writers, the sample
data, the spec's tables, and checks of CLI errors and of regenerated datasets."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from pcal.datasets import kitti, nuscenes
from pcal.datasets.classmaps import RAW_CLASSES, TASKS
from pcal.datasets.convert import convert

#: The repository's root.
REPO = Path(__file__).resolve().parents[1]
#: The simulated datasets committed with pcal.
SAMPLE_DATA = REPO / "data_samples"


def random_points(rng: np.random.Generator, n: int, intensity_max: float = 1.0) -> np.ndarray:
    """(n, 4) float32 points: xyz in a 100 m box, intensity in [0, intensity_max]."""
    pts = rng.uniform(-50, 50, size=(n, 4)).astype(np.float32)
    pts[:, 3] = rng.uniform(0, intensity_max, size=n)
    return pts


def random_kitti_labels(rng: np.random.Generator, n: int, fmt: str) -> np.ndarray:
    """uint32 labels with raw ids of ``fmt`` in the low 16 bits and instance ids above."""
    sem = rng.choice(sorted(RAW_CLASSES[fmt]), size=n).astype(np.uint32)
    inst = rng.integers(0, 5, size=n).astype(np.uint32)
    return (inst << 16) | sem


def make_kitti(root: Path, scans: dict[str, int], fmt: str = "semantickitti",
               points: int = 200, seed: int = 0) -> Path:
    """A KITTI-layout dataset: ``scans`` maps sequence -> number of scans."""
    rng = np.random.default_rng(seed)
    for seq, count in scans.items():
        for i in range(count):
            kitti.write_scan(root, seq, i, random_points(rng, points),
                             random_kitti_labels(rng, points, fmt))
    return root


def make_nuscenes(root: Path, scenes: dict[str, int], points: int = 100, seed: int = 0,
                  version: str = "v1.0-trainval", tables: bool = True) -> Path:
    """A nuScenes-lidarseg folder: ``scenes`` maps scene name -> number of keyframes."""
    rng = np.random.default_rng(seed)
    records = []
    for scene, count in scenes.items():
        for i in range(count):
            token = f"t{scene[-4:]}{i:027d}"
            pts = np.concatenate([random_points(rng, points, 255.0),
                                  rng.integers(0, 32, (points, 1)).astype(np.float32)], axis=1)
            labels = rng.integers(0, 32, size=points).astype(np.uint8)
            scan, label = nuscenes.write_sample(root, f"n015__LIDAR_TOP__{scene}{i:06d}",
                                                token, pts, labels, version)
            records.append((token, scan, label, scene, 1000 * i))
    if tables:
        nuscenes.write_tables(root, records, version)
    return root


def dataset_files(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` by relative path."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def dataset_differences(made: Path, reference: Path, atol: float = 1e-4) -> list[str]:
    """What differs between two KITTI-layout datasets, allowing another CPU's rounding.

    Point files (``.bin``, float32 x4) must have the same number of points and agree within
    ``atol`` (metres, and intensity units); every other file (labels, ``simulate.json``) must
    be byte-identical. Returns one line per difference (empty: the same dataset).
    """
    ours, theirs = dataset_files(made), dataset_files(reference)
    problems = [f"{name}: only in one of them" for name in sorted(set(ours) ^ set(theirs))]
    for name in sorted(set(ours) & set(theirs)):
        if name.endswith(".bin"):
            a, b = (np.frombuffer(v, np.float32).reshape(-1, 4) for v in (ours[name],
                                                                           theirs[name]))
            if a.shape != b.shape:
                problems.append(f"{name}: {len(a)} points, the reference {len(b)}")
            elif not np.allclose(a, b, rtol=0, atol=atol):
                problems.append(f"{name}: values differ by up to {np.abs(a - b).max():.3g}")
        elif ours[name] != theirs[name]:
            problems.append(f"{name}: bytes differ")
    return problems


def assert_one_line_error(result, *fragments):
    """The command failed with exit code 2 and one ``pcal: error:`` line holding
    ``fragments``, and no traceback."""
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("pcal: error: ")
    for fragment in fragments:
        assert fragment in lines[0]
    assert "Traceback" not in result.output


#: The committed kitti64 sample's train sequence.
SAMPLE = SAMPLE_DATA / "kitti64" / "sequences" / "00"


def small_dataset(root, points: int, sequences=("00",), radius: float = 20.0):
    """A converted dataset of one cropped, subsampled kitti64 sample scan per sequence."""
    xyz = kitti.read_points(SAMPLE / "velodyne" / "000000.bin")
    labels = kitti.read_labels(SAMPLE / "labels" / "000000.label")
    near = np.flatnonzero(np.linalg.norm(xyz[:, :2], axis=1) < radius)
    keep = np.sort(np.random.default_rng(0).choice(near, points, replace=False))
    for seq in sequences:
        kitti.write_scan(root / "native", seq, 0, xyz[keep], labels[keep])
    convert(root / "native", root / "u", "semantickitti", TASKS["syn2kitti"])
    return root / "u"


_DATASET_COLUMNS = {"SemanticKITTI": "semantickitti", "SynLiDAR": "synlidar",
                    "SemanticPOSS": "semanticposs", "nuScenes": "nuscenes"}


def parse_spec_tables(text: str) -> dict[str, dict[str, dict[int, set[int]]]]:
    """task -> format -> class id -> raw ids, read from the spec's markdown tables."""
    tables, tasks, columns = {}, [], []
    for line in text.splitlines():
        if line.startswith("## Task"):
            tasks = re.findall(r"`(\w+)`", line)
            columns = []
        elif tasks and line.startswith("| id |"):
            columns = [c.strip().removesuffix(" raw") for c in line.strip("|").split("|")]
        elif tasks and columns and re.match(r"\| [1-9]", line):
            cells = [c.strip() for c in line.strip("|").split("|")]
            class_id = int(cells[0])
            for column, cell in zip(columns[2:], cells[2:]):
                raw = {int(x) for x in re.findall(r"\d+", cell.split("(")[0])}
                for task in tasks:
                    tables.setdefault(task, {}).setdefault(_DATASET_COLUMNS[column], {})[
                        class_id] = raw
                    tables[task].setdefault("names", {})[class_id] = cells[1]
    return tables

"""Small native datasets for tests, written with pcal's own writers."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pcal.datasets import kitti, nuscenes
from pcal.datasets.classmaps import RAW_CLASSES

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

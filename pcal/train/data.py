"""Scans -> voxelized training samples, with augmentation, and their batching."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pcal.datasets.unified import UnifiedDataset
from pcal.nn.models import VoxelInput
from pcal.select.store import LabelStore
from pcal.voxel import first_point_index, voxelize


def augment(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random z-rotation, scaling 0.9-1.1, x / y flips and a small translation (N, 4)."""
    angle = rng.uniform(0, 2 * np.pi)
    c, s = np.cos(angle), np.sin(angle)
    rotation = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    flips = np.where(rng.random(2) < 0.5, -1.0, 1.0)
    rotation[:, :2] *= flips
    out = points.astype(np.float32, copy=True)
    out[:, :3] = (points[:, :3] @ rotation.T) * rng.uniform(0.9, 1.1) + rng.normal(0, 0.1, 3)
    return out


@dataclass
class Sample:
    """One voxelized scan: voxel coords (V, 3), voxel feats (V, 4), point -> voxel, labels,
    and one representative point per voxel (its first)."""

    scan_id: str
    coords: np.ndarray
    feats: np.ndarray
    inverse: np.ndarray
    point_feats: np.ndarray
    labels: np.ndarray | None
    representatives: np.ndarray


def voxelize_scan(scan_id: str, points: np.ndarray, labels: np.ndarray | None,
                  voxel_size: float, features: str = "mean") -> Sample:
    """Quantize a scan to the training grid; a voxel's features are the mean of its points'
    x, y, z, i (``mean``) or its first point's (``first``, the official code).

    Examples
    --------
    >>> points = np.array([[0.1, 0, 0, 1], [0.3, 0, 0, 0], [1.5, 0, 0, 0.5]], np.float32)
    >>> voxelize_scan("s", points, None, 1.0).feats[:, [0, 3]].tolist()
    [[0.20000000298023224, 0.5], [1.5, 0.5]]
    >>> voxelize_scan("s", points, None, 1.0, "first").feats[:, [0, 3]].tolist()
    [[0.10000000149011612, 1.0], [1.5, 0.5]]
    """
    vm = voxelize(points[:, :3], voxel_size)
    first = first_point_index(vm)
    if features == "first":
        feats = np.asarray(points, dtype=np.float32)[first]
    else:
        feats = vm.mean(points).astype(np.float32)
    return Sample(scan_id, vm.coords, feats, vm.inverse,
                  np.ascontiguousarray(points, dtype=np.float32), labels, np.sort(first))


class ScanDataset(torch.utils.data.Dataset):
    """The scans ``scan_ids`` of a converted dataset as training samples.

    With ``augment_seed`` set, scan ``i`` of epoch ``e`` is augmented with a generator seeded
    by (seed, e, i), so a run is reproducible whatever the loader's workers. With
    ``label_store``, labels come from the store (its committed rounds as the training loop
    holds them): the annotated points keep theirs, every other point is 0 (ignored).
    """

    def __init__(self, dataset: UnifiedDataset, scan_ids: list[str], voxel_size: float,
                 augment_seed: int | None = None, label_store: LabelStore | None = None,
                 voxel_features: str = "mean") -> None:
        self.dataset = dataset
        self.scan_ids = scan_ids
        self.voxel_size = voxel_size
        self.voxel_features = voxel_features
        self.augment_seed = augment_seed
        self.label_store = label_store
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.scan_ids)

    def __getitem__(self, i: int) -> Sample:
        scan = self.dataset.load(self.scan_ids[i])
        labels = scan.labels
        if self.label_store is not None:
            record = self.label_store.load_scan(scan.scan_id, scan.num_points)
            labels = record.labels.astype(np.int64)
        points = np.asarray(scan.points)
        if self.augment_seed is not None:
            points = augment(points, np.random.default_rng([self.augment_seed, self.epoch, i]))
        return voxelize_scan(scan.scan_id, points, labels, self.voxel_size,
                             self.voxel_features)


@dataclass
class Batch:
    """Samples joined into one network input, with point labels, where each scan's points
    are (``point_offsets``, length B + 1) and each voxel's representative point."""

    inputs: VoxelInput
    labels: torch.Tensor | None
    scan_ids: list[str]
    point_offsets: list[int]
    representatives: torch.Tensor


def collate(samples: list[Sample]) -> Batch:
    """Join samples: batch index as the first coordinate, inverse maps shifted per scan."""
    voxel_offsets = np.cumsum([0] + [len(s.coords) for s in samples])
    point_offsets = np.cumsum([0] + [len(s.inverse) for s in samples])
    coords = np.concatenate([np.column_stack([np.full(len(s.coords), b), s.coords])
                             for b, s in enumerate(samples)])
    inputs = VoxelInput(
        coords=torch.from_numpy(coords.astype(np.int64)),
        feats=torch.from_numpy(np.concatenate([s.feats for s in samples])),
        inverse=torch.from_numpy(np.concatenate([s.inverse + o for s, o in
                                                 zip(samples, voxel_offsets)])),
        point_feats=torch.from_numpy(np.concatenate([s.point_feats for s in samples])),
    )
    labels = None
    if all(s.labels is not None for s in samples):
        labels = torch.from_numpy(np.concatenate([s.labels for s in samples]).astype(np.int64))
    representatives = np.concatenate([s.representatives + o for s, o in
                                      zip(samples, point_offsets)])
    return Batch(inputs, labels, [s.scan_id for s in samples], point_offsets.tolist(),
                 torch.from_numpy(representatives))

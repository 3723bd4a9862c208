"""Point -> voxel maps on a regular grid: floor(xyz / d) coordinates, int64 keys, inverse map.

Vectorized with numpy (no loop over points or voxels). Used for the training grid (d = 0.05 m)
and the selection grid (d = 0.25 m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Bits per packed coordinate; coordinates must lie in [-2**(BITS-1), 2**(BITS-1)).
COORD_BITS = 18
_OFFSET = 1 << (COORD_BITS - 1)
_MASK = (1 << COORD_BITS) - 1


def voxel_coords(xyz: np.ndarray, size: float) -> np.ndarray:
    """Integer voxel coordinates ``floor(xyz / size)`` as int64 (N, 3)."""
    return np.floor(np.asarray(xyz, dtype=np.float64) / size).astype(np.int64)


def pack(coords: np.ndarray, batch: np.ndarray | int = 0) -> np.ndarray:
    """Pack (N, 3) int coordinates (and a batch index) into one int64 key per row.

    Keys are monotonic in (batch, x, y, z) and adding ``pack(offset) - pack(0)`` to a key moves
    it by ``offset`` as long as coordinates stay in range.

    Examples
    --------
    >>> keys = pack(np.array([[0, 0, 0], [0, 0, 1], [-1, 2, 3]]))
    >>> (keys[1] - keys[0]).item(), unpack(keys)[1][2].tolist()
    (1, [-1, 2, 3])
    """
    c = np.asarray(coords, dtype=np.int64) + _OFFSET
    if c.size and (c.min() < 0 or c.max() > _MASK):
        raise ValueError(f"voxel coordinates outside +-{_OFFSET} cannot be packed")
    b = np.asarray(batch, dtype=np.int64)
    return (((b << COORD_BITS | c[:, 0]) << COORD_BITS | c[:, 1]) << COORD_BITS) | c[:, 2]


def unpack(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pack`: (batch (N,), coords (N, 3))."""
    keys = np.asarray(keys, dtype=np.int64)
    coords = np.stack([(keys >> (2 * COORD_BITS)) & _MASK, (keys >> COORD_BITS) & _MASK,
                       keys & _MASK], axis=1) - _OFFSET
    return keys >> (3 * COORD_BITS), coords


@dataclass(frozen=True)
class VoxelMap:
    """The voxels of one scan on a grid of ``size``.

    ``coords`` (V, 3) int64 are the occupied voxels in key order, ``inverse`` (N,) the voxel of
    each point, ``counts`` (V,) the points per voxel.
    """

    size: float
    coords: np.ndarray
    inverse: np.ndarray
    counts: np.ndarray

    @property
    def num_voxels(self) -> int:
        """V."""
        return len(self.coords)

    @property
    def keys(self) -> np.ndarray:
        """Packed int64 keys of the voxels (sorted)."""
        return pack(self.coords)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Each voxel's (min corner, max corner), (V, 3) float64 in metres."""
        return self.coords * self.size, (self.coords + 1) * self.size

    def mean(self, values: np.ndarray) -> np.ndarray:
        """Per-voxel mean of per-point ``values`` (N,) or (N, F)."""
        values = np.asarray(values, dtype=np.float64)
        flat = values.reshape(len(values), -1)
        sums = np.stack([np.bincount(self.inverse, weights=flat[:, k],
                                     minlength=self.num_voxels) for k in range(flat.shape[1])],
                        axis=1)
        means = sums / self.counts[:, None]
        return means.reshape((self.num_voxels, *values.shape[1:]))


def _sorted_unique_inverse(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted unique keys and the inverse map, with one plain sort: each key is packed with its
    position into one int64 (a plain sort is much faster than numpy's argsort)."""
    lowest = keys.min()
    bits = max(int(len(keys) - 1).bit_length(), 1)
    if int(keys.max() - lowest).bit_length() + bits > 62:  # too wide to pack: argsort
        unique, inverse = np.unique(keys, return_inverse=True)
        return unique, inverse.reshape(-1)
    combined = ((keys - lowest) << bits) | np.arange(len(keys))
    combined.sort()
    sorted_keys = combined >> bits
    is_new = np.empty(len(keys), dtype=bool)
    is_new[0] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=is_new[1:])
    inverse = np.empty(len(keys), dtype=np.int64)
    inverse[combined & ((1 << bits) - 1)] = np.cumsum(is_new) - 1
    return sorted_keys[is_new] + lowest, inverse


def _unique_inverse(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(keys, return_inverse=True)``, faster for scans in sensor order: runs of equal
    keys (neighbouring points share a voxel) are collapsed before the sort."""
    if len(keys) == 0:
        return keys, np.zeros(0, dtype=np.int64)
    is_start = np.empty(len(keys), dtype=bool)
    is_start[0] = True
    np.not_equal(keys[1:], keys[:-1], out=is_start[1:])
    run_unique, run_inverse = _sorted_unique_inverse(keys[is_start])
    return run_unique, run_inverse[np.cumsum(is_start) - 1]


def voxel_keys(xyz: np.ndarray, size: float) -> np.ndarray:
    """``pack(voxel_coords(xyz, size))``, computed column by column without the (N, 3) copy."""
    keys = np.zeros(len(xyz), dtype=np.int64)
    for axis in range(3):
        column = np.asarray(xyz[:, axis], dtype=np.float64) / size
        np.floor(column, out=column)
        if len(column) and (column.min() < -_OFFSET or column.max() > _MASK - _OFFSET):
            raise ValueError(f"voxel coordinates outside +-{_OFFSET} cannot be packed")
        keys <<= COORD_BITS
        keys |= column.astype(np.int64) + _OFFSET
    return keys


def voxelize(xyz: np.ndarray, size: float) -> VoxelMap:
    """Map each point to its voxel: floor(xyz / size), one voxel per occupied cell.

    Examples
    --------
    >>> vm = voxelize(np.array([[0.01, 0.0, 0.0], [0.04, 0.02, 0.0], [-0.01, 0.0, 0.0]]), 0.05)
    >>> vm.coords.tolist(), vm.inverse.tolist(), vm.counts.tolist()
    ([[-1, 0, 0], [0, 0, 0]], [1, 1, 0], [1, 2])
    """
    keys = voxel_keys(xyz, size)
    unique_keys, inverse = _unique_inverse(keys)
    counts = np.bincount(inverse, minlength=len(unique_keys))
    return VoxelMap(size, unpack(unique_keys)[1], inverse, counts)


def open3d_voxel_grid(xyz: np.ndarray, size: float):
    """The scan's voxels as an Open3D ``VoxelGrid`` on pcal's grid (origin a multiple of
    ``size``, so that ``grid_index + origin / size`` is pcal's voxel coordinate).

    Open3D's own ``VoxelGrid.create_from_point_cloud`` puts the origin at the points' minimum
    minus half a voxel; pcal's grid starts at multiples of ``size`` (floor(xyz / size)).
    """
    import open3d as o3d  # heavy: loaded on first use

    xyz = np.asarray(xyz, dtype=np.float64)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    lo = np.floor(xyz.min(axis=0) / size) * size
    hi = (np.floor(xyz.max(axis=0) / size) + 1) * size
    return o3d.geometry.VoxelGrid.create_from_point_cloud_within_bounds(cloud, size, lo, hi)

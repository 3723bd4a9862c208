"""Point -> voxel maps on a regular grid: floor(xyz / d) coordinates, int64 keys, inverse map.

Vectorized with numpy (no loop over points or voxels). Used for the training grid (d = 0.05 m)
and the selection grid (d = 0.25 m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pcal.errors import OptionError

#: Bits per packed coordinate; coordinates must lie in [-2**(BITS-1), 2**(BITS-1)).
COORD_BITS = 18
_OFFSET = 1 << (COORD_BITS - 1)
#: Packable coordinates lie in [-COORD_LIMIT, COORD_LIMIT).
COORD_LIMIT = _OFFSET
_MASK = (1 << COORD_BITS) - 1


#: Voxel sizes pcal takes, in metres: every key of a scan within +-1000 m fits down to 0.01 m.
VOXEL_SIZE_RANGE = (0.01, 100.0)
#: How a coordinate becomes a voxel index: ``floor(x / d)`` (the paper's text, pcal's default),
#: or ``trunc`` toward 0 as the official code's ``(xyz / d).int()`` (cells at 0 are 2 d wide).
ROUNDINGS = ("floor", "trunc")


def check_voxel_size(option: str, size: float) -> float:
    """``size`` if it is a number of metres in :data:`VOXEL_SIZE_RANGE`; else raises
    :class:`~pcal.errors.OptionError` naming ``option``.

    Examples
    --------
    >>> check_voxel_size("--select-voxel-size", 0.25)
    0.25
    """
    low, high = VOXEL_SIZE_RANGE
    if not low <= size <= high:  # NaN fails too
        raise OptionError(option, f"must be {low:g} to {high:g} metres, got {size}")
    return size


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
    rounding: str = "floor"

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
        return voxel_bounds(self.coords, self.size, self.rounding)

    def mean(self, values: np.ndarray) -> np.ndarray:
        """Per-voxel mean of per-point ``values`` (N,) or (N, F)."""
        values = np.asarray(values, dtype=np.float64)
        flat = values.reshape(len(values), -1)
        sums = np.stack([np.bincount(self.inverse, weights=flat[:, k],
                                     minlength=self.num_voxels) for k in range(flat.shape[1])],
                        axis=1)
        means = sums / self.counts[:, None]
        return means.reshape((self.num_voxels, *values.shape[1:]))


def _sorted_unique(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For non-negative keys: one index of each distinct key, in key order, and the inverse
    map. One plain sort: each key is packed with its position into one int64 (a plain sort is
    much faster than an argsort)."""
    bits = max(int(len(keys) - 1).bit_length(), 1)
    if int(keys.max()).bit_length() + bits > 62:  # too wide to pack: argsort
        _, index, inverse = np.unique(keys, return_index=True, return_inverse=True)
        return index, inverse.reshape(-1)
    combined = keys << bits
    combined |= np.arange(len(keys))
    combined.sort()
    position = combined & ((1 << bits) - 1)
    combined >>= bits  # now the sorted keys
    is_new = np.empty(len(keys), dtype=bool)
    is_new[0] = True
    np.not_equal(combined[1:], combined[:-1], out=is_new[1:])
    inverse = np.empty(len(keys), dtype=np.int64)
    inverse[position] = np.cumsum(is_new) - 1
    return position[is_new], inverse


def _unique_runs(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_sorted_unique` for points in sensor order: runs of equal keys (neighbouring
    points share a voxel) are collapsed before the sort and expanded after it."""
    is_start = np.empty(len(keys), dtype=bool)
    is_start[0] = True
    np.not_equal(keys[1:], keys[:-1], out=is_start[1:])
    starts = np.flatnonzero(is_start)
    run_index, run_inverse = _sorted_unique(keys[starts])
    return starts[run_index], np.repeat(run_inverse, np.diff(starts, append=len(keys)))


def voxel_bounds(coords: np.ndarray, size: float, rounding: str = "floor"
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The (min corner, max corner) in metres of voxels ``coords`` (V, 3) on a grid of ``size``.

    Examples
    --------
    >>> [b.tolist() for b in voxel_bounds(np.array([[-1, 0, 2]]), 0.5, "trunc")]
    [[[-1.0, -0.5, 1.0]], [[-0.5, 0.5, 1.5]]]
    """
    coords = np.asarray(coords)
    if rounding == "trunc":  # index k > 0 covers [k, k+1) d, k < 0 (k-1, k] d, 0 (-1, 1) d
        return (coords - (coords <= 0)) * size, (coords + (coords >= 0)) * size
    return coords * size, (coords + 1) * size


def _voxel_columns(xyz: np.ndarray, size: float, rounding: str) -> list[np.ndarray]:
    """``floor`` (or ``trunc``) of ``xyz / size`` per axis as int32 columns, checked to fit
    the packed keys."""
    columns = []
    for axis in range(3):
        column = np.divide(xyz[:, axis], size, dtype=np.float64)
        (np.trunc if rounding == "trunc" else np.floor)(column, out=column)
        if column.min() < -_OFFSET or column.max() > _MASK - _OFFSET:
            raise ValueError(f"voxel coordinates outside +-{_OFFSET} cannot be packed")
        columns.append(column.astype(np.int32))  # float64 -> int32 is vectorized, -> int64 not
    return columns


def _cell_index(columns: list[np.ndarray]) -> np.ndarray:
    """Row-major index of each point's voxel in the points' bounding box: ordered like the
    packed keys, and small."""
    cell = np.zeros(len(columns[0]), dtype=np.int64)
    for column in columns:
        lowest = column.min()
        cell *= int(column.max()) - int(lowest) + 1
        cell += column - lowest
    return cell


def voxelize(xyz: np.ndarray, size: float, rounding: str = "floor") -> VoxelMap:
    """Map each point to its voxel: floor(xyz / size) (or trunc, see :data:`ROUNDINGS`), one
    voxel per occupied cell.

    Voxels are numbered in key order, i.e. lexicographically by (x, y, z) coordinate.

    Examples
    --------
    >>> vm = voxelize(np.array([[0.01, 0.0, 0.0], [0.04, 0.02, 0.0], [-0.01, 0.0, 0.0]]), 0.05)
    >>> vm.coords.tolist(), vm.inverse.tolist(), vm.counts.tolist()
    ([[-1, 0, 0], [0, 0, 0]], [1, 1, 0], [1, 2])
    """
    xyz = np.asarray(xyz)
    if len(xyz) == 0:
        return VoxelMap(size, np.zeros((0, 3), np.int64), np.zeros(0, np.int64),
                        np.zeros(0, np.int64), rounding)
    columns = _voxel_columns(xyz, size, rounding)
    first, inverse = _unique_runs(_cell_index(columns))
    coords = np.stack([column[first] for column in columns], axis=1).astype(np.int64)
    return VoxelMap(size, coords, inverse, np.bincount(inverse, minlength=len(coords)),
                    rounding)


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


#: The official code's per-voxel point cap (``get_point_in_voxel``): the point count of the
#: voxel at the top :data:`CAP_SHARE` of voxels by count, at most :data:`CAP_LIMIT`.
CAP_SHARE, CAP_LIMIT = 0.01, 100


def check_point_cap(option: str, setting: int | str) -> int | str:
    """``setting`` if it is ``"all"``, ``"auto"`` or a whole number of points >= 1; else
    raises :class:`~pcal.errors.OptionError` naming ``option``."""
    if setting in ("all", "auto"):
        return setting
    if isinstance(setting, str) and setting.isdigit():
        setting = int(setting)
    if isinstance(setting, bool) or not isinstance(setting, int) or setting < 1:
        raise OptionError(option, f"must be all, auto or a number of points >= 1, got "
                                  f"{setting!r}")
    return setting


def point_cap(voxels: VoxelMap, setting: int | str) -> int | None:
    """Points per voxel that are scored and labelled: None (all) for ``"all"``; for
    ``"auto"`` the official M = min(count of the int(1% x V)-th fullest voxel, 100); else
    ``setting`` itself.

    Examples
    --------
    >>> vm = voxelize(np.repeat(np.arange(200.0), 3)[:, None] * [1, 0, 0], 1.0)
    >>> point_cap(vm, "auto"), point_cap(vm, "all"), point_cap(vm, 2)
    (3, None, 2)
    """
    if setting == "all":
        return None
    if setting != "auto":
        return int(setting)
    k = max(1, int(voxels.num_voxels * CAP_SHARE))
    kth_fullest = np.partition(voxels.counts, voxels.num_voxels - k)[voxels.num_voxels - k]
    return int(min(kth_fullest, CAP_LIMIT))


def first_point_index(voxels: VoxelMap) -> np.ndarray:
    """(V,) the index of each voxel's first point in the scan's order (one pass, no sort).

    Examples
    --------
    >>> first_point_index(voxelize(np.array([[1.0, 0, 0], [0.1, 0, 0], [1.2, 0, 0]]), 1.0))
    array([1, 0])
    """
    first = np.full(voxels.num_voxels, len(voxels.inverse), dtype=np.int64)
    np.minimum.at(first, voxels.inverse, np.arange(len(voxels.inverse)))
    return first


def first_points(voxels: VoxelMap, cap: int | None) -> np.ndarray:
    """(N,) bool: each voxel's first ``cap`` points in the scan's order (all for None)."""
    if cap is None:
        return np.ones(len(voxels.inverse), dtype=bool)
    order = np.argsort(voxels.inverse, kind="stable")
    starts = np.concatenate([[0], np.cumsum(voxels.counts)[:-1]])
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order)) - starts[voxels.inverse[order]]
    return rank < cap


def capped(voxels: VoxelMap, kept: np.ndarray) -> VoxelMap:
    """The same voxels over the points ``kept`` (every voxel keeps at least one)."""
    inverse = voxels.inverse[kept]
    return VoxelMap(voxels.size, voxels.coords, inverse,
                    np.bincount(inverse, minlength=voxels.num_voxels), voxels.rounding)

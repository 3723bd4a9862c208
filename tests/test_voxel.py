"""pcal.voxel against Open3D's VoxelGrid, on random (hypothesis) and real points."""

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pcal.datasets import kitti
from pcal.voxel import first_point_index, first_points, open3d_voxel_grid, pack, unpack, voxelize

coordinates = st.floats(-50, 50, allow_nan=False, width=32)
clouds = arrays(np.float32, st.tuples(st.integers(1, 200), st.just(3)), elements=coordinates)
sizes = st.sampled_from([0.05, 0.1, 0.25, 0.5, 1.0])


def open3d_partition(xyz: np.ndarray, size: float) -> np.ndarray:
    """Per point, its voxel in Open3D's own ``create_from_point_cloud`` grid.

    Open3D puts the grid's origin at the points' minimum minus half a voxel. An anchor point
    half a voxel below pcal's first voxel row makes that origin a multiple of ``size``, where
    both grids coincide; the anchor is dropped from the result.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    anchor = (np.floor(xyz.min(axis=0) / size) - 0.5) * size
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack([anchor, xyz])))
    grid = o3d.geometry.VoxelGrid.create_from_point_cloud(cloud, size)
    return np.array([grid.get_voxel(p) for p in xyz])


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two per-point labellings group the points the same way."""
    _, ia = np.unique(a, axis=0, return_inverse=True)
    _, ib = np.unique(b, axis=0, return_inverse=True)
    pairs = np.unique(np.stack([ia.ravel(), ib.ravel()], 1), axis=0)
    return len(pairs) == len(np.unique(ia)) == len(np.unique(ib))


# Points built as (voxel index + a fraction in [0.001, 0.999]) * size: away from voxel
# boundaries, where Open3D (which subtracts its origin before dividing) rounds differently
# from floor(xyz / size) (-1e-38 and 0, say, fall in one Open3D voxel).
cells = st.integers(1, 150).flatmap(lambda n: st.tuples(
    arrays(np.int64, (n, 3), elements=st.integers(-200, 200)),
    arrays(np.float64, (n, 3), elements=st.floats(0.001, 0.999))))


def off_boundary_points(cell, size: float) -> np.ndarray:
    index, fraction = cell
    return ((index + fraction) * size).astype(np.float32)


@settings(max_examples=60, deadline=None)
@given(cell=cells, size=sizes)
def test_partition_equals_open3d(cell, size):
    xyz = off_boundary_points(cell, size)
    vm = voxelize(xyz, size)
    assert vm.counts.sum() == len(xyz) and (vm.counts > 0).all()
    assert np.array_equal(vm.coords[vm.inverse], np.floor(cell[0] + cell[1]).astype(np.int64))
    assert same_partition(vm.coords[vm.inverse], open3d_partition(xyz, size))


@settings(max_examples=60, deadline=None)
@given(cell=cells, size=sizes)
def test_open3d_grid_on_pcal_grid(cell, size):
    xyz = off_boundary_points(cell, size)
    vm = voxelize(xyz, size)
    grid = open3d_voxel_grid(xyz, size)
    origin = np.round(grid.origin / size).astype(np.int64)
    o3d_coords = np.array([v.grid_index for v in grid.get_voxels()]) + origin
    assert {tuple(c) for c in o3d_coords} == {tuple(c) for c in vm.coords}
    for p, c in zip(xyz[:20], vm.coords[vm.inverse[:20]]):
        assert tuple(np.asarray(grid.get_voxel(p.astype(np.float64))) + origin) == tuple(c)


@settings(max_examples=30, deadline=None)
@given(xyz=clouds, size=sizes, seed=st.integers(0, 1000))
def test_partition_does_not_depend_on_point_order(xyz, size, seed):
    perm = np.random.default_rng(seed).permutation(len(xyz))
    a, b = voxelize(xyz, size), voxelize(xyz[perm], size)
    assert np.array_equal(a.coords, b.coords)
    assert np.array_equal(a.inverse[perm], b.inverse)


def test_floor_not_truncation():
    vm = voxelize(np.array([[-0.1, 0.1, -0.26]]), 0.25)
    assert vm.coords.tolist() == [[-1, 0, -2]]
    lo, hi = vm.bounds()
    assert np.allclose(lo, [[-0.25, 0, -0.5]]) and np.allclose(hi, [[0, 0.25, -0.25]])


def test_pack_round_trip_and_range():
    coords = np.array([[-131072, 0, 131071], [5, -7, 9]])
    assert np.array_equal(unpack(pack(coords))[1], coords)
    with pytest.raises(ValueError, match="cannot be packed"):
        pack(np.array([[1 << 20, 0, 0]]))


def test_real_scan_partition_equals_open3d(real):
    xyz = kitti.read_points(real / "semantickitti/sequences/00/velodyne/000000.bin")[:, :3]
    vm = voxelize(xyz, 0.25)
    grid = open3d_voxel_grid(xyz, 0.25)
    assert len(grid.get_voxels()) == vm.num_voxels == 25_143
    assert same_partition(vm.coords[vm.inverse], open3d_partition(xyz, 0.25))


@pytest.mark.parametrize("spread", [10.0, 30_000.0])  # the second overflows the packed sort
def test_equals_numpy_unique_at_any_extent(spread):
    xyz = np.random.default_rng(0).uniform(-spread, spread, (3000, 3)).astype(np.float32)
    vm = voxelize(xyz, 0.25)
    keys, inverse = np.unique(pack(np.floor(xyz.astype(np.float64) / 0.25)), return_inverse=True)
    assert np.array_equal(vm.keys, keys) and np.array_equal(vm.inverse, inverse)
    assert np.array_equal(vm.counts, np.bincount(inverse))


@settings(max_examples=40, deadline=None)
@given(xyz=clouds, size=sizes)
def test_first_point_index_is_each_voxels_earliest_point(xyz, size):
    vm = voxelize(xyz, size)
    first = first_point_index(vm)
    assert np.array_equal(first, np.unique(vm.inverse, return_index=True)[1])
    assert np.array_equal(np.sort(first), np.flatnonzero(first_points(vm, 1)))


def test_points_beyond_the_packed_range_are_refused():
    with pytest.raises(ValueError, match="cannot be packed"):
        voxelize(np.array([[1e6, 0.0, 0.0]]), 0.25)


@settings(max_examples=30, deadline=None)
@given(points=arrays(np.float32, st.tuples(st.integers(1, 300), st.just(3)),
                     elements=st.floats(-60, 60, width=32)),
       size=st.sampled_from([0.05, 0.25, 1.0]))
def test_truncated_grid_holds_each_point_in_its_voxel(points, size):
    vm = voxelize(points, size, "trunc")
    assert np.array_equal(vm.coords[vm.inverse],
                          np.trunc(points.astype(np.float64) / size).astype(np.int64))
    lo, hi = vm.bounds()
    inside = (points >= lo[vm.inverse] - 1e-9) & (points <= hi[vm.inverse] + 1e-9)
    assert inside.all()


def test_truncation_and_floor_on_the_real_scan(real):
    xyz = kitti.read_points(real / "semantickitti/sequences/00/velodyne/000000.bin")[:, :3]
    assert voxelize(xyz, 0.25).num_voxels == 25_143
    assert voxelize(xyz, 0.25, "trunc").num_voxels == 24_408  # the official (xyz / d).int()

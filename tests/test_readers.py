"""Native readers and writers: round trips and malformed files."""

import numpy as np
import open3d as o3d
import pytest

from pcal.datasets import kitti, nuscenes
from pcal.datasets.binfiles import read_records
from pcal.datasets.pointfile import read_point_file
from pcal.errors import BadFileError
from tests.helpers import random_kitti_labels, random_points


def test_kitti_round_trip_is_memory_mapped(tmp_path):
    rng = np.random.default_rng(1)
    pts, labels = random_points(rng, 50), random_kitti_labels(rng, 50, "semantickitti")
    path = kitti.write_scan(tmp_path, "03", 7, pts, labels)
    assert path == tmp_path / "sequences/03/velodyne/000007.bin"
    read = kitti.read_points(path)
    assert isinstance(read, np.memmap) and np.array_equal(read, pts)
    assert np.array_equal(kitti.read_labels(kitti.label_path(tmp_path, "03", 7)), labels)
    assert np.array_equal(kitti.semantic(labels), labels & 0xFFFF)


def test_kitti_labels_beside_scans_are_found(tmp_path):
    rng = np.random.default_rng(2)
    path = kitti.write_scan(tmp_path, "00", 0, random_points(rng, 5))
    assert kitti.find_label(path) is None
    kitti.write_labels(path.with_suffix(".label"), np.zeros(5, np.uint32))
    assert kitti.find_label(path) == path.with_suffix(".label")
    kitti.write_labels(kitti.label_path(tmp_path, "00", 0), np.zeros(5, np.uint32))
    assert kitti.find_label(path) == kitti.label_path(tmp_path, "00", 0)


def test_record_size_is_checked(tmp_path):
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\0" * 17)
    with pytest.raises(BadFileError, match=r"bad.bin: size 17 bytes is not a multiple of "
                                           r"the 16-byte record"):
        kitti.read_points(bad)
    with pytest.raises(BadFileError, match="no such file"):
        read_records(tmp_path / "none.bin", np.float32, 4)


def test_empty_file_reads_as_no_records(tmp_path):
    (tmp_path / "e.bin").write_bytes(b"")
    assert kitti.read_points(tmp_path / "e.bin").shape == (0, 4)


def test_nuscenes_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(30, 5)).astype(np.float32)
    labels = rng.integers(0, 32, 30).astype(np.uint8)
    scan, label = nuscenes.write_sample(tmp_path, "n1__LIDAR_TOP__1", "tok1", pts, labels)
    assert scan.name == "n1__LIDAR_TOP__1.pcd.bin"
    assert label == tmp_path / "lidarseg/v1.0-trainval/tok1_lidarseg.bin"
    assert np.array_equal(nuscenes.read_points(scan), pts)
    assert np.array_equal(nuscenes.read_lidarseg(label), labels)


def test_nuscenes_tables_pair_and_order_samples(tmp_path):
    rng = np.random.default_rng(4)
    records = []
    for i, (scene, t) in enumerate([("scene-0003", 5), ("scene-0001", 9), ("scene-0001", 2)]):
        token = f"t{i:031d}"
        scan, label = nuscenes.write_sample(tmp_path, f"s{i}", token,
                                            rng.normal(size=(4, 5)), np.zeros(4, np.uint8))
        records.append((token, scan, label, scene, t))
    version = nuscenes.write_tables(tmp_path, records)
    assert nuscenes.table_versions(tmp_path) == [version]
    samples = nuscenes.samples_from_tables(tmp_path, version)
    assert [(s.scene, s.timestamp) for s in samples] == [
        ("scene-0001", 2), ("scene-0001", 9), ("scene-0003", 5)]
    assert all(s.scan.is_file() and s.label.is_file() for s in samples)


def test_nuscenes_official_split():
    assert len(nuscenes.VAL_SCENES) == 150
    assert nuscenes.official_split("scene-0003", "v1.0-trainval") == "val"
    assert nuscenes.official_split("scene-0001", "v1.0-trainval") == "train"
    assert nuscenes.official_split("scene-0103", "v1.0-mini") == "val"
    assert nuscenes.official_split("scene-0061", "v1.0-mini") == "train"
    assert nuscenes.official_split("scene-0077", "v1.0-test") == "test"


def test_nuscenes_pairs_csv(tmp_path):
    csv = tmp_path / "pairs.csv"
    csv.write_text("scan_path,label_path\na.pcd.bin,b.bin\n\nc.pcd.bin, d.bin\n")
    samples = nuscenes.samples_from_pairs(tmp_path, csv)
    assert [(s.scan.name, s.label.name) for s in samples] == [("a.pcd.bin", "b.bin"),
                                                              ("c.pcd.bin", "d.bin")]
    csv.write_text("a,b,c\n")
    with pytest.raises(BadFileError, match="row 1 has 3 fields"):
        nuscenes.samples_from_pairs(tmp_path, csv)


def test_broken_nuscenes_table_names_the_file(tmp_path):
    (tmp_path / "v1.0-mini").mkdir()
    (tmp_path / "v1.0-mini/sample_data.json").write_text("{not json")
    (tmp_path / "v1.0-mini/lidarseg.json").write_text("[]")
    with pytest.raises(BadFileError, match=r"sample_data.json: not valid JSON"):
        nuscenes.samples_from_tables(tmp_path, tmp_path / "v1.0-mini")


@pytest.mark.parametrize("name, columns", [("scan.bin", 4), ("scan.pcd.bin", 5)])
def test_point_file_bin(tmp_path, name, columns):
    rng = np.random.default_rng(5)
    data = rng.uniform(0, 1, size=(20, columns)).astype(np.float32)  # 20 rows fit x4 and x5
    data.tofile(tmp_path / name)
    points = read_point_file(tmp_path / name)
    assert points.shape == (20 * columns // columns, 4)
    assert np.allclose(points[:, :3], data[:, :3])


def test_point_file_bin_x5_by_size(tmp_path):
    np.zeros((3, 5), np.float32).tofile(tmp_path / "a.bin")  # 60 bytes: only x5 fits
    assert read_point_file(tmp_path / "a.bin").shape == (3, 4)
    (tmp_path / "b.bin").write_bytes(b"\0" * 44)
    with pytest.raises(BadFileError, match="neither a multiple of 16"):
        read_point_file(tmp_path / "b.bin")


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_point_file_open3d(tmp_path, suffix):
    rng = np.random.default_rng(6)
    xyz = rng.normal(size=(40, 3)).astype(np.float32)
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz))
    cloud.point.intensity = o3d.core.Tensor(rng.uniform(0, 255, (40, 1)).astype(np.float32))
    o3d.t.io.write_point_cloud(str(tmp_path / f"s{suffix}"), cloud)
    points = read_point_file(tmp_path / f"s{suffix}")
    assert np.allclose(points[:, :3], xyz, atol=1e-5)
    assert np.allclose(points[:, 3], cloud.point.intensity.numpy()[:, 0] / 255, atol=1e-5)


def test_point_file_npy_and_bad_inputs(tmp_path):
    np.save(tmp_path / "a.npy", np.ones((5, 3)))
    assert read_point_file(tmp_path / "a.npy")[:, 3].tolist() == [0] * 5
    np.save(tmp_path / "b.npy", np.ones((5, 2)))
    with pytest.raises(BadFileError, match=r"expected an \(N, 3\+\) array"):
        read_point_file(tmp_path / "b.npy")
    np.save(tmp_path / "c.npy", np.array([[np.nan, 0, 0]]))
    with pytest.raises(BadFileError, match="NaN or inf"):
        read_point_file(tmp_path / "c.npy")
    with pytest.raises(BadFileError, match=r"unknown point file type '\.txt'"):
        read_point_file(tmp_path / "x.txt")


def _warnings_of(path):
    import warnings

    from pcal.errors import PcalWarning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        read_point_file(path)
    return [str(w.message) for w in caught if issubclass(w.category, PcalWarning)]


def test_odd_scans_read_with_a_warning(tmp_path):
    rng = np.random.default_rng(0)
    points = random_points(rng, 1_000)
    np.save(tmp_path / "plain.npy", points)
    assert _warnings_of(tmp_path / "plain.npy") == []
    np.save(tmp_path / "xyz.npy", points[:, :3])
    assert _warnings_of(tmp_path / "xyz.npy") == [
        f"{tmp_path / 'xyz.npy'}: has no intensity channel: every point gets intensity 0, "
        "which a model trained with intensity has not seen"]
    no_return = points.copy()
    no_return[:400, :3] = 0
    no_return.astype(np.float32).tofile(tmp_path / "zeros.bin")
    (said,) = _warnings_of(tmp_path / "zeros.bin")
    assert "40% of its points lie at (0, 0, 0)" in said
    labels = random_kitti_labels(rng, 4_000, "semantickitti")
    kitti.write_labels(tmp_path / "000000.bin", labels)  # a .label renamed .bin
    (said,) = _warnings_of(tmp_path / "000000.bin")
    assert "integers read as float32, such as a .label file named .bin?" in said


@pytest.mark.parametrize("suffix, header", [
    (".ply", "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float z\n"
             "end_header\n1 2\n3 4\n"),
    (".pcd", "VERSION .7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 2\nHEIGHT 1\n"
             "POINTS 2\nDATA ascii\n1 2\n3 4\n")])
def test_a_point_file_without_a_coordinate_is_refused(tmp_path, suffix, header):
    path = tmp_path / f"s{suffix}"
    path.write_text(header)
    missing = "y" if suffix == ".ply" else "z"
    with pytest.raises(BadFileError, match=f"its header declares no {missing} coordinate"):
        read_point_file(path)

"""The real SemanticKITTI and nuScenes samples in ../shared/data/real (skipped where absent)."""

import numpy as np

from pcal.datasets import kitti
from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.pointfile import read_point_file
from pcal.datasets.real import convert_real_semantickitti
from pcal.datasets.unified import UnifiedDataset
from pcal.voxel import first_points, point_cap, voxelize
from tests.helpers import parse_spec_tables


def test_semantickitti_counts_match_the_spec(real, spec, tmp_path):
    src = real / "semantickitti"
    summary = convert(src, tmp_path / "out", "semantickitti", TASKS["syn2kitti"],
                      side="target")
    raw = kitti.read_labels(src / "sequences/00/labels/000000.label") & 0xFFFF
    ids, counts = np.unique(raw, return_counts=True)
    histogram = dict(zip(ids.tolist(), counts.tolist()))
    table = parse_spec_tables(spec.read_text())["syn2kitti"]["semantickitti"]
    expected = {cid: sum(histogram.get(r, 0) for r in raws) for cid, raws in table.items()}
    expected[0] = len(raw) - sum(expected.values())
    got = summary.class_counts["train"]
    assert {c: int(got[c]) for c in expected} == expected
    assert summary.points == 124_668 and summary.unknown_ids == {}
    scan = UnifiedDataset(tmp_path / "out").load("00/000000")
    assert scan.num_points == 124_668 and np.bincount(scan.labels).tolist() == got.tolist()


def test_nuscenes_sample_converts_as_source(real, tmp_path):
    src = real / "nuscenes"
    scan = next((src / "samples/LIDAR_TOP").glob("*.pcd.bin"))
    label = next((src / "lidarseg").glob("*/*_lidarseg.bin"))
    pairs = tmp_path / "pairs.csv"
    pairs.write_text(f"scan_path,label_path\n{scan.relative_to(src)},{label.relative_to(src)}\n")
    summary = convert(src, tmp_path / "out", "nuscenes", TASKS["nus2kitti"], side="source",
                      pairs=pairs)
    counts = summary.point_counts()["train"]
    # lidarseg ids in the sample: 17 car (2), 24 driveable (15), 27 terrain (1),
    # 28 manmade (12), 30 vegetation (1), 31 ego vehicle (9, ignored).
    assert counts == {"ignored": 9, "vehicle": 2, "person": 0, "road": 15, "sidewalk": 0,
                      "terrain": 1, "manmade": 12, "vegetation": 1}
    points = UnifiedDataset(tmp_path / "out").load("00/000000").points
    assert points.shape == (40, 4) and points[:, 3].min() >= 0 and points[:, 3].max() <= 1


def test_tiny_scan_is_a_subset_of_the_full_scan(real):
    full = kitti.read_points(real / "semantickitti/sequences/00/velodyne/000000.bin")
    tiny = kitti.read_points(real / "semantickitti-tiny/sequences/00/velodyne/000000.bin")
    rows = {tuple(p) for p in np.asarray(full).tolist()}
    assert all(tuple(p) in rows for p in np.asarray(tiny).tolist())


def test_unlabelled_nuscenes_sweep_reads_as_x5(real):
    sweep = next((real / "nuscenes/sweeps_unlabeled").glob("*.pcd.bin"))
    points = read_point_file(sweep)
    assert points.shape == (34_688, 4)
    assert points[:, 3].max() <= 1


def test_convert_real_semantickitti(real, tmp_path):
    out = convert_real_semantickitti(real, tmp_path / "u")
    assert UnifiedDataset(out).scan_ids("train") == ["00/000000"]
    assert convert_real_semantickitti(tmp_path / "absent", tmp_path / "v") is None
    assert not (tmp_path / "v").exists()


def test_the_official_point_cap_is_40_on_the_real_scan(real):
    xyz = kitti.read_points(real / "semantickitti/sequences/00/velodyne/000000.bin")[:, :3]
    official = voxelize(xyz, 0.25, "trunc")  # the official (xyz / 0.25).int() grid
    assert official.num_voxels == 24_408 and point_cap(official, "auto") == 40
    kept = first_points(official, 40)
    assert kept.sum() == np.minimum(official.counts, 40).sum() < len(xyz)

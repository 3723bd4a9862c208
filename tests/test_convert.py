"""pcal.datasets.convert: splits, counts, atomicity."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcal.datasets import kitti
from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import SUMMARY_NAME, convert
from pcal.datasets.manifest import read_manifest
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import BadFileError, OptionError
from tests.helpers import make_kitti, make_nuscenes


def test_semantickitti_splits_and_counts(tmp_path):
    src = make_kitti(tmp_path / "src", {"00": 2, "08": 1, "11": 1})
    (src / "sequences/11/labels").rename(src / "sequences/11/no_labels")  # a test sequence
    summary = convert(src, tmp_path / "out", "semantickitti", TASKS["syn2kitti"])
    m = read_manifest(tmp_path / "out")
    assert m.splits == {"train": ["00"], "val": ["08"]}
    assert m.scan_counts == {"train": 2, "val": 1}
    assert m.side == "target" and m.task == "syn2kitti" and m.num_classes == 19
    assert [why for _, why in summary.skipped] == ["no label files (an unlabelled test sequence)"]
    lut = TASKS["syn2kitti"].lookup_table("target")
    expected = np.zeros(20, np.int64)
    for i in range(2):
        raw = kitti.read_labels(kitti.label_path(src, "00", i))
        expected += np.bincount(lut[raw & 0xFFFF], minlength=20)
    assert list(m.point_counts["train"].values()) == expected.tolist()
    assert summary.unknown_ids == {}
    assert json.loads((tmp_path / "out" / SUMMARY_NAME).read_text())["points"] == 600


def test_converted_scan_keeps_points_and_instances(tmp_path):
    src = make_kitti(tmp_path / "src", {"00": 1})
    convert(src, tmp_path / "out", "semantickitti", TASKS["kitti2nus"])
    before = kitti.read_labels(kitti.label_path(src, "00", 0))
    after = kitti.read_labels(kitti.label_path(tmp_path / "out", "00", 0))
    assert np.array_equal(after >> 16, before >> 16)
    lut = TASKS["kitti2nus"].lookup_table("source")
    assert np.array_equal(after & 0xFFFF, lut[before & 0xFFFF])
    assert np.array_equal(kitti.read_points(kitti.scan_path(tmp_path / "out", "00", 0)),
                          kitti.read_points(kitti.scan_path(src, "00", 0)))


def test_semanticposs_split_convention(tmp_path):
    src = make_kitti(tmp_path / "src", {"02": 1, "03": 1}, fmt="semanticposs")
    convert(src, tmp_path / "out", "semanticposs", TASKS["syn2poss"])
    assert read_manifest(tmp_path / "out").splits == {"train": ["02"], "val": ["03"]}


def test_synlidar_seeded_val_is_ten_percent_and_reproducible(tmp_path):
    src = make_kitti(tmp_path / "src", {"00": 20, "01": 10}, fmt="synlidar", points=10)
    convert(src, tmp_path / "a", "synlidar", TASKS["syn2kitti"], seed=3)
    convert(src, tmp_path / "b", "synlidar", TASKS["syn2kitti"], seed=3)
    convert(src, tmp_path / "c", "synlidar", TASKS["syn2kitti"], seed=4)
    a, b, c = (UnifiedDataset(tmp_path / x) for x in "abc")
    assert a.manifest.splits == {"train": ["00", "01"], "val": ["00-val", "01-val"]}
    assert a.manifest.scan_counts == {"train": 27, "val": 3}
    assert a.scan_ids("val") == b.scan_ids("val") != c.scan_ids("val")
    train_idx = {i.replace("-val", "") for i in a.scan_ids("train")}
    val_idx = {i.replace("-val", "") for i in a.scan_ids("val")}
    assert not train_idx & val_idx and len(train_idx | val_idx) == 30


def test_nuscenes_with_tables_uses_scenes_and_official_split(tmp_path):
    src = make_nuscenes(tmp_path / "src", {"scene-0001": 2, "scene-0003": 1})
    summary = convert(src, tmp_path / "out", "nuscenes", TASKS["nus2kitti"])
    ds = UnifiedDataset(tmp_path / "out")
    assert ds.manifest.splits == {"train": ["scene-0001"], "val": ["scene-0003"]}
    assert ds.scan_ids() == ["scene-0001/000000", "scene-0001/000001", "scene-0003/000000"]
    scan = ds.load("scene-0001/000000")
    assert scan.points.shape == (100, 4) and scan.points[:, 3].max() <= 1
    assert ds.manifest.intensity_scale == pytest.approx(1 / 255)
    assert summary.intensity_clipped == 0


def test_nuscenes_without_tables_needs_pairs(tmp_path):
    src = make_nuscenes(tmp_path / "src", {"scene-0001": 3}, tables=False)
    with pytest.raises(BadFileError, match="no nuScenes tables"):
        convert(src, tmp_path / "out", "nuscenes", TASKS["nus2kitti"])
    scans = sorted((src / "samples/LIDAR_TOP").glob("*.pcd.bin"))
    labels = sorted((src / "lidarseg/v1.0-trainval").glob("*.bin"))
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("".join(f"{s.relative_to(src)},{lab.relative_to(src)}\n"
                             for s, lab in zip(scans, labels)))
    convert(src, tmp_path / "out", "nuscenes", TASKS["nus2kitti"], pairs=pairs)
    assert UnifiedDataset(tmp_path / "out").manifest.scan_counts == {"train": 2, "val": 1}


def test_unknown_raw_ids_are_counted_and_ignored(tmp_path):
    src = make_kitti(tmp_path / "src", {"00": 1}, points=10)
    labels = np.array([10, 10, 7, 7, 7, 40, 300, 0, 0, 0], np.uint32)
    kitti.write_labels(kitti.label_path(src, "00", 0), labels)
    summary = convert(src, tmp_path / "out", "semantickitti", TASKS["syn2kitti"])
    assert summary.unknown_ids == {7: 3, 300: 1}
    assert summary.point_counts()["train"]["ignored"] == 7


@pytest.mark.parametrize("breakage, message", [
    (lambda s: (s / "sequences/00/velodyne/000001.bin").write_bytes(b"\0" * 20),
     "not a multiple of the 16-byte record"),
    (lambda s: (s / "sequences/00/labels/000001.label").write_bytes(b"\0" * 8),
     "has 2 labels but its scan has 50 points"),
    (lambda s: (s / "sequences/00/labels/000001.label").unlink(), "missing label file"),
    (lambda s: (s / "sequences/00/velodyne/000001.bin").write_bytes(b""), "empty scan"),
    (lambda s: kitti.write_points(s / "sequences/00/velodyne/000001.bin",
                                  np.full((50, 4), np.nan)), "NaN or inf"),
])
def test_bad_input_leaves_nothing_behind(tmp_path, breakage, message):
    src = make_kitti(tmp_path / "src", {"00": 3}, points=50)
    breakage(src)
    with pytest.raises(BadFileError, match=message):
        convert(src, tmp_path / "out", "semantickitti", TASKS["syn2kitti"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]


def test_out_must_be_new_empty_or_overwritten(tmp_path):
    src = make_kitti(tmp_path / "src", {"00": 1})
    (tmp_path / "empty").mkdir()
    convert(src, tmp_path / "empty", "semantickitti", TASKS["syn2kitti"])
    with pytest.raises(OptionError, match="pass --overwrite"):
        convert(src, tmp_path / "empty", "semantickitti", TASKS["syn2kitti"])
    convert(src, tmp_path / "empty", "semantickitti", TASKS["kitti2nus"], overwrite=True)
    assert read_manifest(tmp_path / "empty").task == "kitti2nus"
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(OptionError, match="not a pcal dataset"):
        convert(src, tmp_path / "other", "semantickitti", TASKS["syn2kitti"], overwrite=True)


def test_side_must_match_the_format(tmp_path):
    src = make_kitti(tmp_path / "src", {"00": 1})
    with pytest.raises(OptionError, match="the source side of task syn2kitti is synlidar"):
        convert(src, tmp_path / "out", "semantickitti", TASKS["syn2kitti"], side="source")
    with pytest.raises(OptionError, match="maps synlidar and semanticposs, not semantickitti"):
        convert(src, tmp_path / "out", "semantickitti", TASKS["syn2poss"])


def test_sequences_filter_and_workers(tmp_path):
    src = make_kitti(tmp_path / "src", {"00": 3, "01": 2, "08": 1})
    summary = convert(src, tmp_path / "out", "semantickitti", TASKS["syn2kitti"],
                      sequences=["01", "08"], workers=3)
    assert dict(summary.scans) == {"train": 2, "val": 1}
    with pytest.raises(OptionError, match="no labelled sequence '05'"):
        convert(src, tmp_path / "o2", "semantickitti", TASKS["syn2kitti"], sequences=["05"])


@settings(max_examples=25, deadline=None)
@given(raw=st.lists(st.sampled_from([0, 1, 10, 40, 44, 52, 60, 81, 252, 259, 999]),
                    min_size=1, max_size=60))
def test_counts_equal_the_lookup_of_the_raw_histogram(tmp_path_factory, raw):
    root = tmp_path_factory.mktemp("prop")
    n = len(raw)
    kitti.write_scan(root / "src", "00", 0, np.zeros((n, 4), np.float32),
                     np.array(raw, np.uint32))
    summary = convert(root / "src", root / "out", "semantickitti", TASKS["syn2kitti"])
    lut = TASKS["syn2kitti"].lookup_table("target")
    assert summary.class_counts["train"].tolist() == np.bincount(lut[raw], minlength=20).tolist()
    assert summary.points == n
    assert sum(summary.unknown_ids.values()) == raw.count(999)


def test_raw_intensity_keeps_nuscenes_0_to_255(tmp_path, run_cli):
    src = make_nuscenes(tmp_path / "src", {"scene-0001": 2})
    for raw, name in ((False, "scaled"), (True, "raw")):
        args = ["convert", "--data", src, "--out", tmp_path / name, "-f", "nuscenes",
                "--task", "nus2kitti"] + (["--raw-intensity"] if raw else [])
        assert run_cli(*args).exit_code == 0
    scaled, raw = UnifiedDataset(tmp_path / "scaled"), UnifiedDataset(tmp_path / "raw")
    scan_id = scaled.scan_ids()[0]
    a, b = scaled.load(scan_id).points[:, 3], raw.load(scan_id).points[:, 3]
    assert a.max() <= 1 < b.max() <= 255
    assert np.allclose(a, b / 255, atol=1e-6)
    assert raw.manifest.intensity_scale == 1.0 and raw.manifest.extra["raw_intensity"] is True


def test_unchanged_point_files_are_hard_links_and_others_are_written(tmp_path):
    import os

    src = make_kitti(tmp_path / "src", {"00": 2})  # float32 x4, intensities in [0, 1]
    summary = convert(src, tmp_path / "out", "semantickitti", TASKS["syn2kitti"])
    assert summary.linked_scans == 2
    for i in range(2):
        a, b = kitti.scan_path(src, "00", i), kitti.scan_path(tmp_path / "out", "00", i)
        assert os.path.samefile(a, b) and a.read_bytes() == b.read_bytes()
    bright = kitti.scan_path(src, "00", 1)
    points = np.fromfile(bright, np.float32).reshape(-1, 4)
    points[0, 3] = 2.0  # an intensity that conversion clips: the bytes change
    os.unlink(bright)  # (a new file: the first conversion's link keeps the old one)
    points.tofile(bright)
    summary = convert(src, tmp_path / "out2", "semantickitti", TASKS["syn2kitti"])
    assert summary.linked_scans == 1 and summary.intensity_clipped == 1
    assert not os.path.samefile(bright, kitti.scan_path(tmp_path / "out2", "00", 1))


USER_MAP = """
task: rellis2kitti
source_format:
  name: rellis3d
  raw_classes: {0: void, 3: grass, 4: tree, 17: person, 18: fence}
  intensity_scale: 1.0
  train: ["00000"]
  val: ["00001"]
target_format: semantickitti
classes:
  - {name: person, color: [255, 30, 30], source: [17], target: [30]}
  - {name: vegetation, color: [0, 175, 0], source: [3, 4], target: [70, 72]}
  - {name: fence, color: [255, 120, 50], source: [18], target: [51]}
"""


def test_a_dataset_of_its_own_ontology_converts_with_a_user_format(tmp_path, run_cli):
    from pcal.datasets.classmaps import load_class_map

    (tmp_path / "map.yaml").write_text(USER_MAP)
    rng = np.random.default_rng(0)
    for seq in ("00000", "00001"):
        points = rng.uniform(-20, 20, (300, 4)).astype(np.float32)
        points[:, 3] = rng.uniform(0, 1, 300)
        labels = rng.choice([0, 3, 4, 17, 18, 99], 300).astype(np.uint32)  # 99: undefined
        kitti.write_scan(tmp_path / "rellis", seq, 0, points, labels)
    cm = load_class_map(tmp_path / "map.yaml")
    assert cm.source_format == "rellis3d" and cm.raw_classes("rellis3d")[17] == "person"
    assert load_class_map_roundtrip(cm, tmp_path) == cm.to_dict()
    result = run_cli("convert", "--data", tmp_path / "rellis", "--out", tmp_path / "u",
                     "--format", "rellis3d", "--map", tmp_path / "map.yaml")
    assert result.exit_code == 0, result.output
    data = UnifiedDataset(tmp_path / "u")
    assert data.scan_ids("train") == ["00000/000000"] and data.scan_ids("val") == ["00001/000000"]
    scan = data.load("00000/000000")
    raw = kitti.read_labels(tmp_path / "rellis/sequences/00000/labels/000000.label")
    expected = np.select([raw == 17, np.isin(raw, [3, 4]), raw == 18], [1, 2, 3], 0)
    assert np.array_equal(scan.labels, expected)
    assert "99 (" in " ".join(result.stdout.split())  # the undefined raw id is reported
    bad = USER_MAP.replace("name: rellis3d", "name: semantickitti")
    (tmp_path / "bad.yaml").write_text(bad)
    assert_bad_map = run_cli("convert", "--data", tmp_path / "rellis", "--out", tmp_path / "v",
                             "--format", "rellis3d", "--map", tmp_path / "bad.yaml")
    assert assert_bad_map.exit_code == 2 and "needs a new name" in assert_bad_map.stderr


def load_class_map_roundtrip(cm, tmp_path):
    import yaml

    from pcal.datasets.classmaps import load_class_map

    (tmp_path / "again.yaml").write_text(yaml.safe_dump(cm.to_dict()))
    return load_class_map(tmp_path / "again.yaml").to_dict()


def test_copy_writes_every_point_file_and_info_counts_the_links(tmp_path, run_cli):
    import os

    src = make_kitti(tmp_path / "src", {"00": 2})
    linked = run_cli("convert", "--data", src, "--out", tmp_path / "out", "-f", "semantickitti",
                     "--task", "syn2kitti")
    assert "2 hard links to the source's files" in linked.stdout
    assert "edits the source dataset" in linked.stdout
    assert "2 of 2 scans hard links" in run_cli("info", "--data", tmp_path / "out").stdout
    copied = run_cli("convert", "--data", src, "--out", tmp_path / "copy", "-f", "semantickitti",
                     "--task", "syn2kitti", "--copy")
    assert copied.exit_code == 0, copied.output
    assert "0 hard links" in copied.stdout and "edits the source" not in copied.stdout
    assert not os.path.samefile(kitti.scan_path(src, "00", 0),
                                kitti.scan_path(tmp_path / "copy", "00", 0))
    assert "0 of 2 scans hard links" in run_cli("info", "--data", tmp_path / "copy").stdout


def test_convert_warns_once_of_scans_with_points_at_the_origin(tmp_path):
    import warnings

    from pcal.errors import PcalWarning

    src = make_kitti(tmp_path / "src", {"00": 3})
    for i in (1, 2):
        path = kitti.scan_path(src, "00", i)
        points = np.fromfile(path, np.float32).reshape(-1, 4)
        points[:50, :3] = 0  # 25% no-return points
        points.tofile(path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = convert(src, tmp_path / "out", "semantickitti", TASKS["syn2kitti"])
    (said,) = [str(w.message) for w in caught if issubclass(w.category, PcalWarning)]
    assert said.startswith(str(kitti.scan_path(src, "00", 1)))
    assert "25% of its points lie at (0, 0, 0)" in said and "(2 of the 3 scans alike)" in said
    assert summary.to_dict()["odd_scans"]["origin"]["scans"] == 2

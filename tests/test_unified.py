"""The unified layout: manifest and lazy dataset."""

import numpy as np
import pytest

from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.manifest import manifest_path, read_manifest, write_manifest
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import BadFileError, ManifestError, OptionError
from tests.helpers import make_kitti


@pytest.fixture
def converted(tmp_path):
    src = make_kitti(tmp_path / "src", {"00": 2, "08": 1}, points=30)
    convert(src, tmp_path / "u", "semantickitti", TASKS["syn2kitti"])
    return tmp_path / "u"


def test_dataset_lists_by_split_and_loads_lazily(converted):
    ds = UnifiedDataset(converted)
    assert ds.splits == ["train", "val"]
    assert ds.scan_ids("train") == ["00/000000", "00/000001"]
    assert len(ds) == 3
    scan = ds.load("08/000000")
    assert isinstance(scan.points, np.memmap) and scan.points.dtype == np.float32
    assert scan.labels.dtype == np.int64 and scan.labels.max() <= 19
    assert ds.load("08/000000", with_labels=False).labels is None


def test_bad_scan_ids_and_splits(converted):
    ds = UnifiedDataset(converted)
    with pytest.raises(BadFileError, match="has no scan 00/000009"):
        ds.load("00/000009")
    with pytest.raises(OptionError, match="not a scan id"):
        ds.load("000000")
    with pytest.raises(OptionError, match="no split 'test'"):
        ds.scan_ids("test")


def test_manifest_round_trip(converted, tmp_path):
    m = read_manifest(converted)
    write_manifest(tmp_path / "copy", m)
    assert read_manifest(tmp_path / "copy") == m
    assert m.raw_to_unified[252] == 1 and m.unified_to_raw[1] == 10


@pytest.mark.parametrize("text, message", [
    ("dataset: [", "not valid YAML"),
    ("- a list", "expected a YAML mapping"),
    ("format_version: 7", "format_version 7 is not 1"),
    ("format_version: 1\ndataset: x", "missing key 'source_format'"),
])
def test_broken_manifests(tmp_path, text, message):
    manifest_path(tmp_path).write_text(text)
    with pytest.raises(ManifestError, match=message):
        read_manifest(tmp_path)


def test_missing_manifest(tmp_path):
    with pytest.raises(ManifestError, match="not a dataset converted by pcal convert"):
        UnifiedDataset(tmp_path).scan_ids()

"""A full disk, for real: each writing command on a small tmpfs says so in one line, naming
the file, and leaves nothing half-written (skipped where this process may not mount one)."""

from __future__ import annotations

import subprocess

import pytest

from pcal.train.checkpoint import LAST
from pcal.train.config import TrainConfig
from pcal.train.loop import fit
from tests.helpers import assert_one_line_error, make_kitti, small_dataset

#: The small disk's size: room for a few files, not for a command's output.
DISK_KB = 24


@pytest.fixture
def small_disk(tmp_path):
    """An empty tmpfs of :data:`DISK_KB` KiB at ``tmp_path/disk``, unmounted afterwards."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={DISK_KB}k", "tmpfs",
                              str(disk)], capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({mounted.stderr.strip()}): needs root")
    yield disk
    subprocess.run(["umount", str(disk)], check=True)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A converted dataset (one train and one val scan) and a checkpoint trained on it."""
    root = tmp_path_factory.mktemp("full_disk")
    data = small_dataset(root, 8_000, sequences=("00", "08"))
    fit(TrainConfig.of("target-only", data, str(root / "run"), width=0.25, epochs=1,
                       batch_size=1, voxel_size=0.3, augment=False))
    return data, root / "run" / LAST


def _full(result, disk):
    assert_one_line_error(result, str(disk), "no space left on device (the disk is full)")


def test_convert_on_a_full_disk(small_disk, tmp_path, run_cli):
    src = make_kitti(tmp_path / "src", {"00": 3}, points=4_000)
    _full(run_cli("convert", "--data", src, "--out", small_disk / "out", "-f", "semantickitti",
                  "--task", "syn2kitti"), small_disk)
    assert [p.name for p in small_disk.iterdir()] == []  # no OUT, no staging folder


def test_simulate_on_a_full_disk(small_disk, run_cli):
    _full(run_cli("simulate", "--sensor", "kitti64", "--scans", "2", "--out",
                  small_disk / "sim"), small_disk)
    assert not any(p.suffix == ".tmp" for p in small_disk.rglob("*"))


def test_predict_on_a_full_disk(small_disk, trained, run_cli):
    data, checkpoint = trained
    _full(run_cli("predict", data / "sequences", "--checkpoint", checkpoint, "--out",
                  small_disk / "pred"), small_disk)
    assert not any(".tmp" in p.name for p in small_disk.rglob("*"))


def test_evaluate_out_on_a_full_disk(small_disk, trained, run_cli):
    data, checkpoint = trained
    _full(run_cli("evaluate", "--checkpoint", checkpoint, "--data", data, "--out",
                  small_disk / "ev"), small_disk)
    assert not any(".tmp" in p.name for p in small_disk.rglob("*"))

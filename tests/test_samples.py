"""data_samples/ (made by the simulator, reproducible) and the demo."""

import json
import shutil

import numpy as np
import pytest

from pcal.sim.simulate import simulate
from tests.helpers import SAMPLE_DATA, dataset_differences, dataset_files


def test_committed_kitti64_sample_regenerates_within_rounding(tmp_path):
    """Regenerated on any x86_64 machine: labels and counts exact, coordinates within 0.1 mm
    (another CPU's vector units may round float32 ray hits differently in the last bit)."""
    simulate(tmp_path / "kitti64", "kitti64", 2, sequences=2, seed=0)
    assert dataset_differences(tmp_path / "kitti64", SAMPLE_DATA / "kitti64") == []


def _perturbed_copy(tmp_path, change):
    copy = tmp_path / "copy"
    shutil.copytree(SAMPLE_DATA / "kitti64", copy)
    path = copy / "sequences/00/velodyne/000000.bin"
    points = np.fromfile(path, np.float32).reshape(-1, 4)
    change(copy, points)
    points.tofile(path)
    return copy


def test_tolerance_accepts_last_bit_rounding_only(tmp_path):
    def last_bit(copy, points):  # what another CPU's rounding does to a float32 coordinate
        points[::7, :3] = np.nextafter(points[::7, :3], np.float32(np.inf))

    copy = _perturbed_copy(tmp_path, last_bit)
    assert dataset_files(copy) != dataset_files(SAMPLE_DATA / "kitti64")
    assert dataset_differences(copy, SAMPLE_DATA / "kitti64") == []


@pytest.mark.parametrize("change, fragment", [
    (lambda copy, points: points.__setitem__((5, 0), points[5, 0] + 0.01), "values differ"),
    (lambda copy, points: (copy / "sequences/00/labels/000000.label").write_bytes(b"\0" * 8),
     "labels/000000.label: bytes differ"),
])
def test_tolerance_refuses_real_differences(tmp_path, change, fragment):
    problems = dataset_differences(_perturbed_copy(tmp_path, change), SAMPLE_DATA / "kitti64")
    assert len(problems) == 1 and fragment in problems[0]


def test_samples_are_small_and_complete():
    assert {p.name for p in SAMPLE_DATA.iterdir() if p.is_dir()} == {
        "synthetic", "kitti64", "nuscenes32", "poss40"}
    total = sum(p.stat().st_size for p in SAMPLE_DATA.rglob("*") if p.is_file())
    assert total <= 15 * 2**20


@pytest.mark.slow
def test_demo_quick_runs_every_stage(tmp_path, run_cli):
    """The demo's smoke test: simulate, convert, pretrain, ASFDA-VCD, evaluate, render."""
    result = run_cli("demo", "--quick", "--out", tmp_path / "demo")
    assert result.exit_code == 0, result.output
    results = json.loads((tmp_path / "demo/results.json").read_text())
    assert set(results["settings"]) == {"Source-only", "ASFDA-vcd", "Target-only"}
    steps = {cell: row["steps"] for cell, row in results["settings"].items()}
    assert steps["Target-only"] == steps["ASFDA-vcd"]  # the reference of its share
    assert results["voxels_per_scan"] == 5 and 0 < results["labelled_share"] < 0.01
    for image in ("error_map.png", "frequency.png"):
        assert (tmp_path / "demo/images" / image).stat().st_size > 1000
    assert "ASFDA-vcd" in result.stdout and "Everything the demo made is in" in result.stdout
    assert "% of Target-only (same" in result.stdout

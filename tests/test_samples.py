"""data_samples/ (made by the simulator, reproducible) and the demo."""

import hashlib
import json

from pcal.sim.simulate import simulate
from tests.helpers import SAMPLE_DATA


def _digest(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_committed_kitti64_sample_regenerates_byte_identical(tmp_path):
    simulate(tmp_path / "kitti64", "kitti64", 2, sequences=2, seed=0)
    assert _digest(tmp_path / "kitti64") == _digest(SAMPLE_DATA / "kitti64")


def test_samples_are_small_and_complete():
    assert {p.name for p in SAMPLE_DATA.iterdir() if p.is_dir()} == {
        "synthetic", "kitti64", "nuscenes32", "poss40"}
    total = sum(p.stat().st_size for p in SAMPLE_DATA.rglob("*") if p.is_file())
    assert total <= 15 * 2**20


def test_demo_quick_runs_every_stage(tmp_path, run_cli):
    """The demo's smoke test: simulate, convert, pretrain, ASFDA-VCD, evaluate, render."""
    result = run_cli("demo", "--quick", "--out", tmp_path / "demo")
    assert result.exit_code == 0, result.output
    results = json.loads((tmp_path / "demo/results.json").read_text())
    assert set(results["settings"]) == {"Source-only", "ASFDA-VCD", "Target-only"}
    assert results["voxels_per_scan"] == 5 and 0 < results["labelled_share"] < 0.01
    for image in ("error_map.png", "frequency.png"):
        assert (tmp_path / "demo/images" / image).stat().st_size > 1000
    assert "ASFDA-VCD" in result.stdout and "Everything the demo made is in" in result.stdout

"""data_samples/: made by the simulator, reproducible, and usable by the demo."""

import hashlib

from cli.demo import SAMPLE_DATA, run_demo
from pcal.sim.simulate import simulate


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


def test_demo_runs_on_the_samples(tmp_path, capsys):
    run_demo(tmp_path, SAMPLE_DATA)
    out = capsys.readouterr().out
    for name in ("synthetic_syn2kitti", "kitti64_syn2kitti", "nuscenes32_nus2kitti",
                 "poss40_syn2poss"):
        assert (tmp_path / name / "pcal.yaml").is_file()
    assert out.count("Converted ") == 4


def test_demo_command(tmp_path, run_cli):
    result = run_cli("demo", "--out", tmp_path / "demo")
    assert result.exit_code == 0, result.output
    assert "Everything the demo made is in" in result.stdout
    assert any((tmp_path / "demo").glob("*/pcal.yaml"))

"""The label-efficiency benchmark's bookkeeping: budget curves, seed summaries, the table."""

import pytest

from benchmarks.label_efficiency import budget_curve, markdown, summarize


def test_budget_curve_reads_the_end_of_each_round():
    lines = [{"val_miou": epoch / 10} for epoch in range(1, 11)]  # 5 rounds, 2 epochs each
    assert budget_curve(lines, 2) == [0.2, 0.4, 0.6, 0.8, 1.0]


def seed(target_only: float, vcd: float, real: float) -> dict:
    return {"cells": {"Target-only": target_only, "ASFDA-vcd": vcd},
            "curves": {"ASFDA-vcd": [vcd] * 5},
            "real_cells": {"Target-only": real, "ASFDA-vcd": real / 2}}


def test_summary_gives_mean_spread_and_share_of_target_only():
    table = summarize([seed(0.2, 0.1, 0.08), seed(0.4, 0.3, 0.04)])["table"]
    vcd = table["ASFDA-vcd"]
    assert (vcd["miou"], vcd["min"], vcd["max"]) == pytest.approx((0.2, 0.1, 0.3))
    assert vcd["of_target_only"] == pytest.approx((0.5 + 0.75) / 2)  # per seed, then mean
    assert table["Target-only"]["real_scan"]["max"] == pytest.approx(0.08)


def test_markdown_has_one_row_per_cell_and_the_real_column():
    results = {"scale": "mini", "date": "d", "command": "c", "seeds": [0, 1], "machine": "m",
               "seconds": 1.0, "scans": {"t": "2 source, 2 target"},
               "tasks": {"t": summarize([seed(0.2, 0.1, 0.08), seed(0.4, 0.3, 0.04)])}}
    text = markdown(results)
    assert "| ASFDA-vcd | 20.0 (10.0-30.0) | 62 | 3.0 (2.0-4.0) |" in text
    assert "real SemanticKITTI scan" in text


def test_select_modes_overlap_and_table():
    from benchmarks.select_modes import markdown as modes_markdown
    from benchmarks.select_modes import overlap

    assert overlap({1, 2, 3}, {2, 3, 4}) == 0.5 and overlap(set(), set()) == 0
    cell = {"val_miou": {"eval": 0.1, "online": 0.12}, "queried": 20, "shared": 2,
            "overlap": 2 / 38, "round_1_overlap": 0.25}
    text = modes_markdown({0: {"AL-vcd": cell, "ASFDA-vcd": cell}}, "cmd")
    assert "| AL-vcd | 0 | 20 | 2 | 5.3% | 25.0% | 10.0 | 12.0 |" in text
    assert "Mean overlap ASFDA-vcd: 5.3%." in text


def test_the_spconv_baseline_has_pcals_layout():
    from benchmarks import spconv_minkunet
    from pcal.nn import build_network

    if spconv_minkunet.available() is not None:
        pytest.skip(spconv_minkunet.available())
    for width in (0.25, 1.0):
        ours = build_network("minkunet", 4, 19, width)
        theirs = spconv_minkunet.build(4, 19, width)
        assert sum(p.numel() for p in ours.parameters()) == \
            sum(p.numel() for p in theirs.parameters())


def test_the_gpu_check_stops_at_once_without_a_gpu(tmp_path):
    import shutil
    import subprocess

    from tests.helpers import REPO

    if shutil.which("nvidia-smi"):
        pytest.skip("an NVIDIA GPU is here: the check would run")
    result = subprocess.run(["bash", "benchmarks/gpu_check.sh"], cwd=REPO, timeout=60,
                            capture_output=True, text=True, env={"PATH": "/usr/bin:/bin",
                                                                "OUT": str(tmp_path)})
    assert result.returncode == 3 and "no NVIDIA GPU here" in result.stderr
    assert not any(tmp_path.iterdir())  # nothing half-written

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

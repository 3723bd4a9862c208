"""The benchmarks' bookkeeping: the label-efficiency plan, recipes, statistics and report on
made-up results, the select-modes table, the spconv baseline, the GPU check."""


import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict, replace

import pytest

from benchmarks.label_efficiency import (
    PRESETS,
    Cell,
    official_recipe,
    partners,
    pcal_recipe,
    pending,
    plan,
    print_pending,
    result_path,
    start_over_if_resized,
    superseded,
    timed,
)
from benchmarks.label_report import (
    ablations,
    budget_curve,
    differences,
    last_fifth_change,
    markdown,
    summarize,
)
from pcal.signals import on_sigterm
from pcal.train.config import TrainConfig

CPU = asdict(PRESETS["cpu"])  # the report's account of its preset
TASKS = ["synthetic->kitti64", "synthetic->poss40", "kitti64->nuscenes32",
         "nuscenes32->kitti64"]


def test_the_plan_pairs_seeds_and_trains_source_models_first():
    runs = plan(PRESETS["cpu"], TASKS)
    assert len(runs) == len(set(runs))
    count = {t: sum(1 for task, c, _ in runs if task == t and " " not in c.name) for t in TASKS}
    # 2 supervised + 3 settings x 4 strategies, 5 seeds / x 2 strategies, 3 seeds
    assert count == {"synthetic->kitti64": 14 * 5, "kitti64->nuscenes32": 14 * 3,
                     "synthetic->poss40": 8 * 3, "nuscenes32->kitti64": 8 * 3}
    position = {(t, c.name, s): i for i, (t, c, s) in enumerate(runs)}
    for task, cell, seed in runs:
        if cell.base.startswith(("ASFDA", "ADA")):
            source = "Source-only pcal-recipe" if cell.variant == "pcal-recipe" else "Source-only"
            assert position[(task, source, seed)] < position[(task, cell.name, seed)]
    extra = {c.name for t, c, s in runs if " " in c.name}
    assert extra == {"ASFDA-vcd b1", "ASFDA-vcd b2", "ASFDA-vcd b3", "ASFDA-random b1",
                     "ASFDA-random b2", "ASFDA-random b3", "AL-vcd eval-mode",
                     "ASFDA-vcd eval-mode", "AL-vcd no-cap", "ASFDA-vcd no-cap",
                     "AL-vcd pcal-recipe", "ASFDA-vcd pcal-recipe", "Source-only pcal-recipe"}
    assert {s for t, c, s in runs if " " in c.name} == {1, 2, 4}  # the extras' seeds
    assert PRESETS["tiny"].extras_at == (0, 1)  # by default, the first seeds
    assert Cell("ASFDA-vcd", budget=2).slug == "asfda-vcd_b2"


def test_a_run_pairs_with_its_official_cell_its_other_budgets_or_its_other_strategies():
    t = "synthetic->kitti64"
    assert partners(t, Cell("AL-vcd", variant="no-cap")) == [Cell("AL-vcd")]
    assert partners(t, Cell("ASFDA-vcd", budget=2)) == [
        Cell("ASFDA-vcd", budget=1), Cell("ASFDA-vcd", budget=3), Cell("ASFDA-vcd")]
    assert partners(t, Cell("ASFDA-vcd")) == [
        Cell("ASFDA-random"), Cell("ASFDA-entropy"), Cell("ASFDA-margin")]
    assert partners("synthetic->poss40", Cell("ADA-random")) == [Cell("ADA-vcd")]
    assert partners(t, Cell("Source-only", variant="pcal-recipe")) == []
    assert partners(t, Cell("Target-only")) == []


def test_pending_lists_the_runs_without_a_result_their_minutes_and_epochs_begun(
        tmp_path, capsys, monkeypatch):
    task = "nuscenes32->kitti64"
    runs = [(task, Cell(name), 0) for name in ("AL-random", "AL-vcd", "Target-only")]
    runs.append((task, Cell("AL-vcd"), 1))
    results, work = tmp_path / "results", tmp_path / "work"
    monkeypatch.setattr("benchmarks.label_efficiency.cpu_name", lambda: "CPU A")
    for seed, seconds, cpu in ((0, 600, "CPU A"), (1, 900, "CPU B"), (2, 960, "CPU A")):
        done = result_path(results, task, Cell("AL-random"), seed)  # AL-random's finished seeds
        done.parent.mkdir(parents=True, exist_ok=True)
        done.write_text(json.dumps({**result(task, "AL-random", seed, 0.2), "seconds": seconds,
                                    "cpu": cpu, "epochs": PRESETS["cpu"].scale.active_epochs}))
    begun = work / "nuscenes32-kitti64" / "seed0" / "runs" / "target-only" / "metrics.jsonl"
    begun.parent.mkdir(parents=True)
    begun.write_text("".join(json.dumps({"epoch": e}) + "\n" for e in (1, 2, 3)))
    print_pending(runs, results, work, PRESETS["cpu"].scale)
    assert capsys.readouterr().out.splitlines() == [
        "3 of 4 runs to do; 2 of them about 0.5 h of wall time, by the finished runs",
        f"  {task} AL-vcd seed 0 (runs of its kind: about 15 min)",  # AL-random's median
        f"  {task} Target-only seed 0 (3 epochs in the work folder)",  # none of its kind done
        f"  {task} AL-vcd seed 1 (runs of its kind: about 15 min; the runs it pairs with ran "
        "on CPU B, not this CPU)"]  # seed 1's AL-random: another CPU model


def test_a_result_of_another_schedule_length_is_superseded_and_listed(tmp_path, capsys):
    task, scale = "synthetic->poss40", PRESETS["cpu"].scale
    results = tmp_path / "results"
    runs = [(task, Cell("Target-only"), 0), (task, Cell("AL-vcd"), 0)]
    for (_, cell, seed), epochs in zip(runs, (150, scale.active_epochs)):
        path = result_path(results, task, cell, seed)
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps({**result(task, cell.name, seed, 0.5), "epochs": epochs,
                                    "seconds": 90 * 60}))
    assert scale.target_epochs != 150
    assert list(pending(runs, results, scale)) == runs[:1]  # Target-only's schedule grew
    old = result_path(results, task, Cell("Target-only"), 0)
    assert superseded(old, Cell("Target-only"), replace(scale, target_epochs=150)) is None
    assert superseded(old, Cell("Target-only"), scale)["epochs"] == 150
    print_pending(runs, results, tmp_path / "work", scale)
    assert capsys.readouterr().out.splitlines() == [
        f"1 of 2 runs to do; 1 of them about {1.5 * scale.target_epochs / 150:.1f} h of wall "
        "time, by the finished runs",
        f"  {task} Target-only seed 0 (replaces its 150-epoch result, {scale.target_epochs} "
        f"now: about {90 * scale.target_epochs / 150:.0f} min, its 90 scaled)"]
    # a finished run of its kind on the schedule planned now tells better; the old one is no
    # such run (with it the median would be 95)
    rerun = result_path(results, task, Cell("Target-only"), 1)
    rerun.write_text(json.dumps({**result(task, "Target-only", 1, 0.5), "seconds": 100 * 60,
                                 "epochs": scale.target_epochs}))
    print_pending(runs, results, tmp_path / "work", scale)
    assert capsys.readouterr().out.splitlines()[1] == (
        f"  {task} Target-only seed 0 (replaces its 150-epoch result, {scale.target_epochs} "
        "now; runs of its kind: about 100 min)")


def test_a_run_folder_of_another_schedule_length_starts_over(tmp_path):
    run = tmp_path / "target-only"
    run.mkdir()
    cfg = TrainConfig.of("al", tmp_path / "data", run, epochs=4)
    (run / "config.json").write_text(json.dumps(cfg.to_dict()))
    start_over_if_resized(cfg)  # the same schedule: resumed, kept
    assert (run / "config.json").is_file()
    start_over_if_resized(cfg.with_options(epochs=6))
    assert not run.exists()
    start_over_if_resized(cfg)  # no folder: nothing to do


def test_pending_into_a_reader_that_stops_early_ends_quietly(tmp_path):
    # The read end closes before the script writes (its imports take a second), as `| head`
    # does after its lines: the listing must end without a BrokenPipeError traceback.
    listing = subprocess.Popen(
        [sys.executable, "-m", "benchmarks.label_efficiency", "--pending",
         "--results", str(tmp_path / "results"), "--work", str(tmp_path / "work")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    listing.stdout.close()
    assert listing.wait(timeout=120) == 0
    assert listing.stderr.read() == b""


@pytest.mark.parametrize(("chosen", "refusal", "planned"), [
    (["--cells", "Target-only", "ADA-Margin"], "--cells: the chosen tasks plan no 'ADA-Margin'",
     "ADA-margin"),  # a name that no task plans
    (["--tasks", "synthetic-poss40", "--cells", "AL-entropy"],
     "--cells: the chosen tasks plan no 'AL-entropy'", "AL-vcd"),  # it runs Random and VCD
    (["--tasks", "synthetic-poss40", "--seeds", "5"], "--seeds: the chosen tasks plan no 5",
     "0, 1, 2"),  # its seeds are the preset's first three
    (["--tasks", "synthetic-kitti64", "--seeds", "3", "--cells", "ASFDA-vcd b1"],
     "--seeds: the chosen tasks plan the cells given at seeds", "1, 2, 4 only"),  # the budget
    # curve's seeds, not all paired ones: each option is planned, not the two together
])
def test_what_the_chosen_tasks_do_not_plan_is_refused(chosen, refusal, planned, tmp_path,
                                                       monkeypatch, capsys):
    from benchmarks import label_efficiency

    monkeypatch.setattr("sys.argv", ["label_efficiency", *chosen, "--pending",
                                     "--results", str(tmp_path / "results")])
    with pytest.raises(SystemExit) as refused:
        label_efficiency.main()
    assert refused.value.code == 2
    error = capsys.readouterr().err.splitlines()[-1]
    assert refusal in error and planned in error
    assert not (tmp_path / "results").exists()


def test_the_recipe_is_the_official_configs_less_the_scale():
    recipe = official_recipe("synthetic->kitti64", "asfda")
    assert recipe["outputs"] == "k+1" and recipe["loss_on"] == "voxels"
    assert recipe["select_mode"] == "online" and recipe["point_cap"] == "auto"
    assert recipe["lr_per_sample"] == 0.01 and recipe["schedule"] == "official"
    assert not {"epochs", "batch_size", "width", "voxel_size", "lr", "budget"} & set(recipe)
    own = pcal_recipe("synthetic->kitti64", "asfda")
    assert (own["outputs"], own["loss_on"], own["select_mode"], own["point_cap"]) == (
        "k", "points", "eval", "all")
    assert own["loss"] == recipe["loss"] == "ce+lovasz"


def result(task, cell, seed, miou, curve=None, real=None):
    init = "runs/source-only/last.pt" if cell.startswith(("ASFDA-", "ADA-")) else None
    return {"task": task, "cell": cell, "seed": seed, "val_miou": miou,
            "curve": curve or [miou], "real_scan_miou": real, "config": {"model": {"init": init}}}


def test_paired_differences_and_shares_seed_by_seed():
    t = "synthetic->kitti64"
    rows = [result(t, "Target-only", s, v, curve=[0.1] * 5 + [0.3] * 3 + [0.35, 0.3])
            for s, v in enumerate([0.30, 0.40, 0.50])]
    rows += [result(t, "ASFDA-vcd", s, v, real=0.05) for s, v in enumerate([0.27, 0.37, 0.46])]
    rows += [result(t, "ASFDA-random", s, v, curve=[0.1] * 9 + [v])
             for s, v in enumerate([0.24, 0.35, 0.43])]
    rows += [result(t, "Source-only", 0, 0.1, curve=[0.1, 0.2, 0.3, 0.4, 0.5])]
    rows[-1]["loss_curve"] = [2.0, 1.5, 1.2, 1.0, 0.9]
    for row in rows[3], rows[6]:  # seed 0's ASFDA-vcd and -random: a Source-only trained again
        row["start_model"] = {"val_miou": 0.12, "epochs": 5}
    rows.append(result(t, "ASFDA-margin", 0, 0.2))  # from the recorded one (not recorded)
    for row, seconds in zip(rows[3:6], (600, 660, 900)):  # ASFDA-vcd's three runs
        row["seconds"] = seconds
    rows[6]["seconds_this_invocation"] = 1200  # a result from before `seconds` was kept
    rows.insert(0, result("synthetic->poss40", "Target-only", 0, 0.5))
    assert list(summarize(rows, ())) == [t, "synthetic->poss40"]  # the paper's order
    summary = summarize(rows, ())[t]
    vcd = summary["table"]["ASFDA-vcd"]
    assert vcd["miou"]["mean"] == pytest.approx(36.667, abs=1e-3) and vcd["miou"]["n"] == 3
    assert vcd["of_target_only"]["mean"] == pytest.approx((90 + 92.5 + 92) / 3)
    assert vcd["real_scan"]["mean"] == pytest.approx(5.0)
    diff = summary["differences"]["ASFDA"]["VCD - Random"]
    assert diff["mean"] == pytest.approx(2.667, abs=1e-3) and diff["excludes_zero"]
    assert "VCD - Entropy" not in summary["differences"]["ASFDA"]  # never ran
    assert "VCD - Margin" not in summary["differences"]["ASFDA"]  # from another model
    assert summary["table"]["Target-only"]["flat"]  # falling at the end: no longer climbing
    assert not summary["table"]["Source-only"]["flat"]  # still climbing at the end
    text = markdown({t: summary}, "cpu", CPU, "cmd")
    assert "| ASFDA-vcd | 36.7 ± 23.6 (n=3) [92 ± 3%] |" in text
    assert "| VCD - Random | - | +2.7 [" in text and "* |" in text
    assert "Source-only: val mIoU across the last fifth" in text and "NOT flat" in text
    # two epochs each: no standard error
    assert "standard error) seed 0 -5.0, seed 1 -5.0, seed 2 -5.0 points (flat" in text
    assert "training loss seed 0 -10.0%" in text
    assert summary["minutes_per_run"]["ASFDA"] == {"median": 13.0, "runs": 4}  # 3 unknown
    assert "Target-only" not in summary["minutes_per_run"]
    assert "|---|---|\n| ASFDA | 13 (4) |\n\n" in text  # kinds with no time left out
    assert "ASFDA-random seed 0 +14.0, seed 1 +25.0, seed 2 +33.0 (NOT flat)" in text  # active
    assert summary["start_models"][0] == {"source-only": {"recorded": 10.0, "cells": {
        "ASFDA-random": 12.0, "ASFDA-margin": None, "ASFDA-vcd": 12.0}}}
    assert ("seed 0's ASFDA / ADA start models (source-only), val %: recorded 10.0; 12.0 "
            "(trained again): ASFDA-random, ASFDA-vcd; not recorded: ASFDA-margin") in text
    assert ("seed 1's ASFDA / ADA start models (source-only), val %: recorded -; not "
            "recorded: ASFDA-random, ASFDA-vcd") in text


def test_the_report_names_results_of_an_older_schedule_and_what_their_reruns_changed():
    t = "synthetic->kitti64"
    rows = [{**result(t, "Target-only", s, 0.5 + s / 10), "epochs": e}
            for s, e in ((0, 200), (1, 150), (2, 150))]
    rows[0]["replaces"] = {"epochs": 150, "val_miou": 0.45, "curve": [0.1] * 8 + [0.40, 0.45],
                           "real_scan_miou": 0.2}
    rows[0]["imported_from"] = "pilot/metrics.jsonl"
    rows[1].update(seconds=600.0, threads=[1, 2], cpu="AMD EPYC", real_scan_miou=0.25,
                   curve=[0.2, 0.7, 0.6, 0.7, 0.6])
    summary = summarize(rows, ())
    assert summary[t]["table"]["Target-only"]["replaced"] == {0: {
        "epochs": 150, "miou": pytest.approx(45.0), "real_scan": pytest.approx(20.0),
        "last_fifth_rise": pytest.approx(5.0)}}
    text = markdown(summary, "cpu", CPU, "cmd")
    assert ("has changed since (their cells run again, and each new result keeps the old "
            "one's figures): synthetic->kitti64 Target-only seeds 1, 2 (150 epochs; the preset: "
            "200).") in text
    assert "- Target-only seed 0: a run outside the plan, imported from pilot/metrics.jsonl" in text
    # one row a run: the best epoch is the first of the highest, the rerun says what it replaced
    assert ("| 0 | 200 | 50.0 | 50.0 (1) | - | - | - | - | - | not recorded | 150 epochs: 45.0 "
            "(now +5.0), last fifth +5.0, real scan 20.0 |\n"
            "| 1 | 150 | 60.0 | 70.0 (2) | - | - | 25.0 | 10 | 1, 2 | AMD EPYC | - |\n") in text
    for row in rows[1:]:
        row["epochs"] = 200
    assert "has changed since" not in markdown(summarize(rows, ()), "cpu", CPU, "cmd")


def test_the_budget_curve_comes_from_separate_runs():
    t = "synthetic->kitti64"
    rows = [result(t, "ASFDA-vcd b1", s, 0.10 + s / 100) for s in range(3)]
    rows += [result(t, "ASFDA-vcd b3", s, 0.20) for s in range(2)]
    rows += [result(t, "ASFDA-vcd", s, 0.30) for s in range(3)]
    cells = {}
    for r in rows:
        cells.setdefault(r["cell"], {})[r["seed"]] = r
    curve = budget_curve(cells, "ASFDA-vcd")
    assert sorted(curve) == [1, 3, 5]  # budget 2 never ran
    assert {b: iv.n for b, iv in curve.items()} == {1: 2, 3: 2, 5: 2}  # the seeds of budget 3
    assert curve[1].mean == pytest.approx(10.5)  # seeds 0 and 1, not seed 2's 12.0
    assert curve[3].low == curve[3].high == pytest.approx(20.0)  # two equal seeds
    assert curve[5].mean == pytest.approx(30.0)
    assert budget_curve(cells, "ASFDA-random") == {}
    assert differences(cells) == {}
    rows.append(result(t, "ASFDA-random b1", 0, 0.1))  # seed 0 at 1 voxel, seed 1 at 5:
    rows.append(result(t, "ASFDA-random", 1, 0.2))  # no seed ran every budget
    summary = summarize(rows, ())[t]
    assert list(summary["budget_curves"]) == ["ASFDA-vcd"]  # no empty curve
    assert "ASFDA-vcd b1" not in summary["table"]
    text = markdown({t: summary}, "cpu", CPU, "cmd")
    assert "budget curve ASFDA-vcd" in text and "budget curve ASFDA-random" not in text


def test_ablations_pair_only_runs_from_the_same_start_model():
    t = "synthetic->kitti64"
    rows = [result(t, "Source-only", s, 0.1) for s in range(3)]
    rows += [result(t, "ASFDA-vcd", s, 0.30 + s / 100) for s in range(3)]
    rows += [result(t, "ASFDA-vcd no-cap", s, 0.32 + s / 100) for s in range(3)]
    rows[-3]["start_model"] = {"val_miou": 0.12, "epochs": 5}  # seed 0: trained again
    rows += [result(t, "ASFDA-vcd pcal-recipe", s, 0.25 + s / 50) for s in range(3)]
    for row in rows[-3:]:  # from its own Source-only: paired with the official by design
        row["config"]["model"]["init"] = "runs/source-only_pcal-recipe/last.pt"
        row["start_model"] = {"val_miou": 0.3, "epochs": 5}
    cells = {}
    for r in rows:
        cells.setdefault(r["cell"], {})[r["seed"]] = r
    found = ablations(cells, ("ASFDA-vcd",), ("no-cap", "pcal-recipe"))["ASFDA-vcd"]
    assert found["no-cap"].n == 2 and found["no-cap"].mean == pytest.approx(2.0)
    assert found["pcal-recipe"].n == 3 and found["pcal-recipe"].mean == pytest.approx(-4.0)
    rows += [result(t, "Source-only pcal-recipe", s, 0.3) for s in range(3)]
    summary = summarize(rows, ("no-cap", "pcal-recipe"))  # its own Source-only has a row order
    assert summary[t]["ablations"]["ASFDA-vcd"]["pcal-recipe"]["n"] == 3
    text = markdown(summary, "cpu", CPU, "cmd")
    assert ("ASFDA-vcd (variant - official, points): no-cap +2.0 [+2.0, +2.0] (n=2) *, "
            "pcal-recipe -4.0 [-6.5, -1.5] (n=3) *") in text


def test_pairs_and_budget_curves_join_runs_of_one_cpu_only():
    t = "synthetic->kitti64"
    rows = [result(t, "AL-vcd", s, 0.10 + s / 100) for s in range(3)]  # CPU not recorded
    rows += [result(t, "AL-vcd no-cap", s, 0.12 + s / 100) for s in range(3)]
    rows += [result(t, "AL-vcd", 3, 0.2), result(t, "AL-vcd no-cap", 3, 0.25)]
    rows[-1]["cpu"] = rows[-2]["cpu"] = "CPU B"  # seed 3: both on one CPU
    rows[3]["cpu"] = "CPU B"  # seed 0's no-cap on another CPU than seed 0's official run
    rows += [result(t, "ASFDA-vcd b1", s, 0.05) for s in range(2)]
    rows += [result(t, "ASFDA-vcd", s, 0.15 + s / 10) for s in range(2)]
    rows[-4]["cpu"] = "CPU B"  # seed 0's budget run: the seed leaves the budget curve
    cells = {}
    for r in rows:
        cells.setdefault(r["cell"], {})[r["seed"]] = r
    found = ablations(cells, ("AL-vcd",), ("no-cap",))["AL-vcd"]["no-cap"]
    assert found.n == 3 and found.mean == pytest.approx(3.0)  # seeds 1, 2 (+2 each) and 3 (+5)
    curve = budget_curve(cells, "ASFDA-vcd")
    assert {b: iv.n for b, iv in curve.items()} == {1: 1, 5: 1}
    assert curve[5].mean == pytest.approx(25.0)  # seed 1 only
    summary = summarize(rows, ("no-cap",))[t]
    assert summary["cpus"] == {0: {"CPU B": 2, "not recorded": 2}, 1: {"not recorded": 4},
                               2: {"not recorded": 2}, 3: {"CPU B": 2}}
    text = markdown({t: summary}, "cpu", CPU, "cmd")
    assert "synthetic->kitti64, its budget curve and ablations at seeds 1, 2, 4)" in text
    assert ("runs of one CPU only): seed 0: not recorded (2), CPU B (2); seed 1: not recorded "
            "(4); seed 2: not recorded (2); seed 3: CPU B (2)") in text


def test_last_fifth_trend_is_the_fitted_line_across_the_last_fifth_and_its_error():
    from benchmarks.label_report import last_fifth_trend

    rise, error = last_fifth_trend([0.0] * 20 + [0.30, 0.31, 0.32, 0.33, 0.34])
    assert rise == pytest.approx(4.0) and error == pytest.approx(0.0, abs=1e-9)  # on its line
    noisy = [0.0] * 16 + [0.39, 0.40, 0.38, 0.39]  # noise, no trend worth a point
    rise, error = last_fifth_trend(noisy)
    assert abs(rise) < 1.0
    # by hand: slope -0.2 points an epoch, residuals -0.3, +0.9, -0.9, +0.3 about the line
    assert rise == pytest.approx(-0.6) and error == pytest.approx(3 * math.sqrt(1.8 / 2 / 5))
    assert last_fifth_trend([0.1] * 8 + [0.2, 0.3]) == (pytest.approx(10.0), None)  # no scatter
    assert last_fifth_trend([0.1] * 9) is None  # no fifth of two epochs


def test_the_theil_sen_rise_is_the_median_slope_which_a_dip_does_not_tilt():
    from benchmarks.label_report import last_fifth_robust_rise, last_fifth_trend

    line = [0.0] * 20 + [0.30, 0.31, 0.32, 0.33, 0.34]
    assert last_fifth_robust_rise(line) == pytest.approx(last_fifth_trend(line)[0])  # 4.0
    dipped = [0.0] * 40 + [0.5] * 10  # flat, but for two dips near the fifth's start
    dipped[40] = dipped[41] = 0.3
    assert last_fifth_trend(dipped)[0] > 1.0  # the least-squares line reads a climb
    assert last_fifth_robust_rise(dipped) == 0.0
    # by hand, in points: slopes -1 (epochs 1-2), +2 (2-3), +0.5 (1-3); median +0.5, 2 epochs
    assert last_fifth_robust_rise([0.0] * 12 + [0.10, 0.09, 0.11]) == pytest.approx(1.0)
    assert last_fifth_robust_rise([0.1] * 9) is None


def test_last_fifth_change():
    from benchmarks.label_report import last_fifth_loss_change

    assert last_fifth_loss_change([2.0] * 6 + [1.0, 1.0, 0.9, 0.9]) == pytest.approx(-10.0)
    assert last_fifth_loss_change([1.0]) is None
    assert last_fifth_change([0.1] * 8 + [0.2, 0.2]) == pytest.approx(10.0)
    assert last_fifth_change([0.5] * 10) == 0.0
    assert last_fifth_change([0.5]) is None
    assert last_fifth_change([None, 0.2, 0.2]) == 0.0


def test_select_modes_overlap_and_table():
    from benchmarks.select_modes import markdown as modes_markdown
    from benchmarks.select_modes import overlap

    assert overlap({1, 2, 3}, {2, 3, 4}) == 0.5 and overlap(set(), set()) == 0
    cell = {"val_miou": {"eval": 0.1, "online": 0.12}, "queried": 20, "shared": 2,
            "overlap": 2 / 38, "round_1_overlap": 0.25}
    text = modes_markdown({0: {"AL-vcd": cell, "ASFDA-vcd": cell}}, "cmd")
    assert "| AL-vcd | 0 | 20 | 2 | 5.3% | 25.0% | 10.0 | 12.0 |" in text
    assert "Mean overlap ASFDA-vcd: 5.3%." in text


def test_the_cpu_name_tells_apart_two_generations_of_one_model_name(tmp_path):
    from benchmarks.common import cpu_name

    cpuinfo = tmp_path / "cpuinfo"
    block = "processor\t: {n}\ncpu family\t: {family}\nmodel\t\t: 2\nmodel name\t: AMD EPYC\n"
    cpuinfo.write_text(block.format(n=0, family=26) + "\n" + block.format(n=1, family=25))
    assert cpu_name(cpuinfo) == "AMD EPYC (family 26, model 2)"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: Some CPU\n")
    assert cpu_name(cpuinfo) == "Some CPU"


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


def strict_json(constant: str):
    raise AssertionError(f"{constant} is not JSON")


def test_an_invocation_writes_each_cell_and_the_next_resumes(tmp_path, monkeypatch, capsys):
    from benchmarks import label_efficiency

    results = tmp_path / "results"
    argv = ["label_efficiency", "--preset", "tiny", "--tasks", "synthetic-kitti64", "--seeds",
            "0", "--cells", "Source-only", "ASFDA-vcd", "--threads", "1",
            "--work", str(tmp_path / "work"), "--results", str(results),
            "--real-data", str(tmp_path / "no-real-data")]

    def invoke(*extra):
        monkeypatch.setattr("sys.argv", argv + list(extra))
        label_efficiency.main()
        return capsys.readouterr().out

    assert "out of time" in invoke("--minutes", "0")  # stops after Source-only's first epoch
    assert not list(results.rglob("seed0.json"))
    source_run = tmp_path / "work" / "synthetic-kitti64" / "seed0" / "runs" / "source-only"
    first_epoch = (source_run / "metrics.jsonl").read_text().splitlines()
    assert len(first_epoch) == 1
    # out of time again, yet its last epoch ends the run: written, not left for next time
    assert "out of time" in invoke("--minutes", "0")  # in ASFDA-vcd's first epoch
    assert [p.parent.name for p in results.rglob("seed0.json")] == ["source-only"]
    invoke()
    # resumed: its first epoch's line (with its timing) kept, not trained again
    assert (source_run / "metrics.jsonl").read_text().splitlines()[0] == first_epoch[0]
    source = json.loads((results / "synthetic-kitti64/source-only/seed0.json").read_text())
    active = json.loads((results / "synthetic-kitti64/asfda-vcd/seed0.json").read_text())
    tiny = PRESETS["tiny"].scale
    assert len(source["curve"]) == source["epochs"] == tiny.source_epochs
    assert source["seconds"] > source["seconds_this_invocation"]  # both invocations counted
    assert active["epochs"] == tiny.active_epochs and active["labelled"]["voxels_per_scan"] == 5
    assert active["config"]["model"]["init"].endswith("source-only/last.pt")
    assert active["real_scan_miou"] is None and active["scans"]["target_train"] > 0
    report = json.loads(results.with_suffix(".json").read_text(), parse_constant=strict_json)
    assert "ASFDA-vcd" in report["tasks"]["synthetic->kitti64"]["table"]
    assert report["tasks"]["synthetic->kitti64"]["table"]["ASFDA-vcd"]["miou"]["low"] is None
    assert "2 runs finished" in results.with_suffix(".md").read_text()
    before = {p: p.stat().st_mtime_ns for p in results.rglob("seed0.json")}
    assert "2 runs planned, 2 done" in invoke()
    assert {p: p.stat().st_mtime_ns for p in results.rglob("seed0.json")} == before

    # on a new machine (no work folder), ASFDA's Source-only model is trained again, and
    # finished first where the invocation stopped inside it
    shutil.rmtree(tmp_path / "work")
    (results / "synthetic-kitti64/asfda-vcd/seed0.json").unlink()
    assert "out of time" in invoke("--minutes", "0")
    assert len((source_run / "metrics.jsonl").read_text().splitlines()) == 1
    invoke()
    again = json.loads((results / "synthetic-kitti64/asfda-vcd/seed0.json").read_text())
    retrained = json.loads((source_run / "metrics.jsonl").read_text().splitlines()[-1])
    assert {k: again["start_model"][k] for k in ("val_miou", "epochs")} == {
        "val_miou": retrained["val_miou"], "epochs": tiny.source_epochs}
    # the retraining's time, over both invocations, is the start model's, not the cell's own
    assert again["start_model"]["seconds"] > active["start_model"]["seconds"]
    assert not list((tmp_path / "work").rglob("seconds/*.txt"))  # nothing left once finished

    # the preset's Source-only grows by an epoch: it trains again from epoch 0 on the new
    # schedule (not on from the old one's end), and its result keeps the old one's figures
    first_line = (source_run / "metrics.jsonl").read_text().splitlines()[0]
    monkeypatch.setitem(PRESETS, "tiny", replace(PRESETS["tiny"], scale=replace(
        tiny, source_epochs=tiny.source_epochs + 1)))
    assert "1 runs planned, 0 done" in invoke("--cells", "Source-only")
    longer = json.loads((results / "synthetic-kitti64/source-only/seed0.json").read_text())
    assert longer["epochs"] == tiny.source_epochs + 1
    assert longer["replaces"]["epochs"] == tiny.source_epochs
    assert longer["replaces"]["val_miou"] == source["val_miou"]
    assert (source_run / "metrics.jsonl").read_text().splitlines()[0] != first_line


def test_a_killed_run_keeps_the_time_it_spent(tmp_path):
    spent = tmp_path / "seconds" / "al-vcd.txt"

    def killed():
        time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler's KeyboardInterrupt cuts this short

    previous = signal.getsignal(signal.SIGTERM)
    with on_sigterm(signal.default_int_handler), pytest.raises(KeyboardInterrupt):
        timed(spent, killed)
    assert signal.getsignal(signal.SIGTERM) is previous
    assert 0.05 <= float(spent.read_text()) < 5
    value, seconds = timed(spent, lambda: "finished")  # the next invocation's
    assert value == "finished" and seconds >= 0.05 and not spent.exists()

"""pcal.experiments: cells, recipes, an experiment's runs and configs, results and their
comparisons, the report, and ``pcal experiment`` end to end (resumed after a kill)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys

import pytest
from hypothesis import given
from hypothesis import strategies as st

from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import BadFileError, OptionError
from pcal.experiments import Cell, Experiment, ExperimentConfig, Run, RunResult, parse_cells
from pcal.experiments.recipes import RUN_OPTIONS, recipe, recipe_names, recipe_options
from pcal.experiments.report import write_report
from pcal.experiments.results import budget_interval, budget_to_reach, by_cell, share
from pcal.experiments.runner import pending
from pcal.experiments.simulated import convert_real_target, get_task
from pcal.select.strategies import STRATEGIES
from pcal.train.config import ACTIVE
from tests.helpers import REPO, assert_one_line_error

CONFIG = ExperimentConfig(options={"width": 0.25, "voxel_size": 0.3, "batch_size": 1},
                          settings={"asfda": {"finetune_lr_factor": 0.1}},
                          variants={"long": {"epochs": 100}, "rule": {"finetune_lr_factor": 1}})


def _experiment(tmp_path, cells, config=CONFIG, seeds=(0,)):
    return Experiment("syn2kitti", tmp_path / "tgt", tmp_path / "src", tmp_path / "exp",
                      tuple(parse_cells(cells)), seeds, config, "cpu")


@given(st.sampled_from(ACTIVE), st.sampled_from(sorted(STRATEGIES)),
       st.integers(1, 500), st.sampled_from([None, "long", "a-b.2"]))
def test_a_cells_name_parses_back_to_the_cell(setting, strategy, budget, variant):
    cell = Cell(setting, strategy, budget, variant)
    assert Cell.parse(cell.name) == cell
    assert cell.selection_options()["per_round"] * 5 >= budget


@pytest.mark.parametrize("text, fragment", [
    ("al-bald", "unknown cell"), ("target-only-vcd", "selects nothing"),
    ("asfda-vcd@0", "at least 1 voxel"), ("al vcd", "is not a cell"), ("super-vcd", "unknown"),
])
def test_a_bad_cell_is_one_error(text, fragment):
    with pytest.raises(OptionError, match=fragment):
        Cell.parse(text)


def test_cells_are_named_as_the_paper_names_them():
    cells = parse_cells("ASFDA-vcd, asfda-vcd,target-only+long,ada-random@20")
    assert [c.title for c in cells] == ["ASFDA-vcd", "Target-only+long", "ADA-random@20"]
    assert cells[2].selection_options() == {"budget": 20, "per_round": 4}
    with pytest.raises(OptionError, match="names no cell"):
        parse_cells(" , ")


def test_the_recipes_ship_with_the_package_for_every_task_and_setting():
    names = recipe_names()
    official = [n for n in names if n.split("/")[0] in ("minkunet", "spvcnn")]
    assert len(official) == 2 * len(TASKS) * 5 and "minkunet/syn2kitti/asfda" in names
    assert {"salsanext/syn2poss/al", "polarnet/syn2poss/target-only"} <= set(names)
    ada = recipe("minkunet", "syn2kitti", "ada")
    assert (ada.schedule.epochs, ada.selection.rounds_every, ada.model.outputs) == (50, 3, "k+1")
    assert not set(recipe_options("spvcnn", "nus2kitti", "al")) & set(RUN_OPTIONS)
    with pytest.raises(OptionError, match="no recipe 'minkunet/nope/al'"):
        recipe("minkunet", "nope", "al")


def test_each_run_follows_the_recipe_the_config_and_its_cell(tmp_path):
    exp = _experiment(tmp_path, "asfda-vcd@20,ada-random+rule,target-only+long")
    runs = exp.runs()
    assert [r.cell.name for r in runs] == ["source-only", "asfda-vcd@20", "ada-random+rule",
                                            "target-only+long"]  # a start model first
    source, asfda, ada, long = (exp.train_config(r) for r in runs)
    assert (source.data.root, source.data.val) == (str(exp.source), str(exp.target))
    assert asfda.model.init == str(exp.run_folder(runs[0]) / "last.pt")
    assert (asfda.selection.budget, asfda.selection.per_round) == (20, 4)
    assert asfda.peak_lr() == pytest.approx(0.1 * 0.01 * 1)  # the rule at batch 1, x 0.1
    assert ada.ada.source == str(exp.source) and ada.schedule.finetune_lr_factor == 1
    assert (long.schedule.epochs, long.model.width, long.loss.over) == (100, 0.25, "voxels")
    assert exp.result_path(runs[1]) == exp.out / "results" / "asfda-vcd@20" / "seed0.json"
    for cfg in (source, asfda, ada, long):
        cfg.check()


def test_what_an_experiment_lacks_is_refused(tmp_path):
    with pytest.raises(OptionError, match="no variant 'slow'"):
        _experiment(tmp_path, "al-vcd+slow").check()
    exp = Experiment("syn2kitti", tmp_path, None, tmp_path, (Cell.parse("ada-vcd"),))
    with pytest.raises(OptionError, match="needs the converted source"):
        exp.check()
    exp = Experiment("rellis", tmp_path, None, tmp_path, (Cell.parse("al-vcd"),))
    with pytest.raises(OptionError, match="--task: no recipes for task 'rellis' of minkunet"):
        exp.check()


@pytest.mark.parametrize("text, fragment", [
    ("options: {lr: 0.1, data: x}", "options: 'data' is not a training option"),
    ("settings: {al2: {}}", "unknown setting 'al2'"),
    ("variants: {v: 3}", "'variants' is {'v': 3}, not dict"),
    ("model: [1]", "'model' is [1], not str"),
    ("option: {}", "unknown key 'option'"),
])
def test_a_bad_experiment_config_names_the_file(tmp_path, text, fragment):
    path = tmp_path / "exp.yaml"
    path.write_text(text)
    with pytest.raises(BadFileError, match=re.escape(fragment)):
        ExperimentConfig.load(path)


def _result(cell, seed, miou, **extra):
    return RunResult(cell=cell, seed=seed, val_miou=miou, curve=[miou], loss_curve=[1.0],
                     epochs=1, steps=10, seconds=1.0, threads=[1], config={"setting": "al"},
                     **extra)


def _write_result(exp, run):
    RunResult(cell=run.cell.name, seed=run.seed, val_miou=0.3, curve=[0.3], loss_curve=[1.0],
              epochs=1, steps=10, seconds=1.0, threads=[1],
              config=exp.train_config(run).to_dict()).write(exp.result_path(run))


def test_a_start_model_whose_folder_is_gone_is_made_again(tmp_path):
    """Results kept but runs not (a fresh clone): Source-only is trained again before the
    runs that start from it, and only while one of them is still to do."""
    exp = _experiment(tmp_path, "asfda-vcd,al-vcd")
    source, asfda, al = exp.runs()
    _write_result(exp, source)
    assert pending(exp) == [source, asfda, al]
    exp.run_folder(source).mkdir(parents=True)
    (exp.run_folder(source) / "last.pt").touch()
    assert pending(exp) == [asfda, al]
    _write_result(exp, asfda)
    (exp.run_folder(source) / "last.pt").unlink()
    assert pending(exp) == [al]


def test_shares_and_budgets_are_taken_seed_by_seed():
    assert share({0: 50.0, 1: 30.0}, {0: 100.0, 1: 60.0, 2: 80.0}).mean == 50.0
    assert budget_to_reach({5: 95.0, 20: 80.0}, 90.0) == 5.0
    assert budget_to_reach({5: 50.0, 20: 89.0}, 90.0) is None
    value, missed = budget_interval({0: {5: 80.0, 20: 100.0}, 1: {5: 50.0, 20: 60.0}}, 90.0)
    assert value.n == 1 and missed == 1 and 5 < value.mean < 20
    assert budget_interval({0: {5: 50.0, 20: 60.0}, 1: {5: 50.0}}, 90.0)[1] == 1  # seed 1:
    # not run at 20 yet
    value, _ = budget_interval({0: {5: 95.0, 20: 100.0}, 1: {20: 95.0}}, 90.0)
    assert value.n == 1 and value.mean == 5.0  # seed 1 has not run 5 yet: left out
    points, _ = budget_interval({0: {5: 80.0, 20: 100.0}}, 90.0, {0: {5: 0.1, 20: 0.4}})
    assert points.mean == pytest.approx(0.2)  # halfway in share: halfway in log points
    assert budget_interval({0: {5: 80.0, 20: 100.0}}, 90.0, {0: {5: 0.1}})[0] is None


def test_a_result_file_is_typed_and_written_whole(tmp_path):
    result = _result("al-vcd", 0, 0.5, labelled_share=0.001)
    result.write(tmp_path / "r.json")
    assert RunResult.read(tmp_path / "r.json") == result
    (tmp_path / "bad.json").write_text(json.dumps({**result.to_dict(), "val_miou": "high"}))
    with pytest.raises(BadFileError, match="'val_miou' is 'high'"):
        RunResult.read(tmp_path / "bad.json")


def test_the_report_gives_intervals_shares_pairs_and_budgets(tmp_path):
    rows = [_result("target-only", s, 0.6 + 0.01 * s) for s in range(3)]
    rows += [_result("al-vcd", s, 0.5 + 0.01 * s, labelled_share=0.002) for s in range(3)]
    rows += [_result("al-random", s, 0.4) for s in range(3)]
    rows += [_result("al-vcd@20", s, 0.6 + 0.01 * s, labelled_share=0.008) for s in range(3)]
    rows += [_result("source-only", s, 0.3) for s in range(3)]  # made again since:
    rows += [_result("asfda-vcd", s, 0.55, start_miou=0.25) for s in range(3)]  # from 0.25
    write_report(tmp_path, "made up", rows)
    text = (tmp_path / "report.md").read_text()
    assert "| ASFDA-vcd - Source-only | 3 | 30.0 [30.0, 30.0] | yes |" in text
    assert "| AL-vcd | 3 | 51.0 [48.5, 53.5] | 84 [" in text
    assert "| AL-vcd - AL-random | 3 | 11.0 [8.5, 13.5] | yes |" in text
    assert "| AL-vcd | 3 | 5 [5, 5] | 0.200 [0.200, 0.200] | 9 [8, 9] | 0.343 [" in text
    # 80% at 5 voxels per scan, 0.2% of the points; 90% between 5 and 20, its points
    # interpolated as its budget is (between 0.2% and 0.8%)
    doc = json.loads((tmp_path / "results.json").read_text(), parse_constant=_strict)
    assert {c["cell"] for c in doc["cells"]} == {"target-only", "al-vcd", "al-random",
                                                  "al-vcd@20", "source-only", "asfda-vcd"}
    (curve,) = doc["budgets"]
    assert curve["cell"] == "AL-vcd" and curve["levels"]["80"]["points_percent"]["mean"] == \
        pytest.approx(0.2)
    assert (tmp_path / "cells.png").stat().st_size > 1000
    assert by_cell(rows)["al-vcd"][2].val_miou == 0.52


def _strict(constant):
    raise AssertionError(f"{constant} is not JSON")


@pytest.mark.parametrize("task", ["kitti64->poss40", "x"])
def test_an_unknown_simulated_task_is_one_error(task):
    with pytest.raises(OptionError, match="unknown task"):
        get_task(task)


def test_real_target_only_for_kitti64_targets(tmp_path, real):
    assert convert_real_target(None, "synthetic->kitti64", tmp_path / "a") is None
    assert convert_real_target(real, "kitti64->nuscenes32", tmp_path / "b") is None
    assert convert_real_target(real, "synthetic->kitti64", tmp_path / "c") == tmp_path / "c"


# ---------------------------------------------------------------- pcal experiment

EXPERIMENT_YAML = """
options: {width: 0.25, voxel_size: 0.4, batch_size: 1, augment: false}
settings:
  source-only: {epochs: 2}
  target-only: {epochs: 5}
  al: {epochs: 5, rounds_every: 1}
  asfda: {epochs: 5, rounds_every: 1, finetune_lr_factor: 0.1}
"""


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    """The synthetic and kitti64 samples converted as syn2kitti's source and target, and an
    experiment config at their scale."""
    root = tmp_path_factory.mktemp("experiment")
    convert(REPO / "data_samples" / "synthetic", root / "syn_u", "synlidar", TASKS["syn2kitti"])
    convert(REPO / "data_samples" / "kitti64", root / "kitti_u", "semantickitti",
            TASKS["syn2kitti"])
    (root / "exp.yaml").write_text(EXPERIMENT_YAML)
    return root


def _command(samples, out):
    return ["experiment", "--target", samples / "kitti_u", "--source", samples / "syn_u",
            "--cells", "al-vcd,asfda-vcd,target-only", "--seeds", "0", "--config",
            samples / "exp.yaml", "--out", out]


@pytest.mark.slow
def test_pcal_experiment_plans_runs_and_reports(samples, tmp_path, run_cli):
    planned = run_cli(*_command(samples, tmp_path / "exp"), "--plan")
    assert planned.exit_code == 0, planned.output
    assert "4 of 4 runs to do" in planned.stdout and "Source-only seed 0" in planned.stdout
    assert not (tmp_path / "exp" / "runs").exists()  # --plan starts nothing
    done = run_cli("--threads", "1", *_command(samples, tmp_path / "exp"))
    assert done.exit_code == 0, done.output
    report = (tmp_path / "exp" / "report.md").read_text()
    for cell in ("Source-only", "Target-only", "AL-vcd", "ASFDA-vcd"):
        assert f"| {cell} | 1 |" in report
    assert "ASFDA-vcd - Source-only" in report
    result = RunResult.read(tmp_path / "exp" / "results" / "al-vcd" / "seed0.json")
    assert list(result.class_iou) == UnifiedDataset(samples / "kitti_u").manifest.class_names
    assert all(v is None or 0 <= v <= 1 for v in result.class_iou.values())
    again = run_cli(*_command(samples, tmp_path / "exp"), "--plan")
    assert "0 of 4 runs to do" in again.stdout
    (samples / "changed.yaml").write_text(EXPERIMENT_YAML.replace("target-only: {epochs: 5}",
                                                                  "target-only: {epochs: 6}"))
    changed = [*_command(samples, tmp_path / "exp")]
    changed[changed.index(samples / "exp.yaml")] = samples / "changed.yaml"
    assert_one_line_error(run_cli(*changed, "--plan"), "target-only/seed0.json",
                          "was made with other options (epochs)")
    assert_one_line_error(run_cli(*_command(samples, tmp_path / "e2")[:-2], "--cells",
                                  "ada-vcd+fast", "--out", tmp_path / "e2"), "no variant 'fast'")


@pytest.mark.slow
def test_a_killed_experiment_resumes_to_the_same_results(samples, tmp_path):
    """Killed while its second run trains, the experiment goes on where it stopped and ends
    with the results of an experiment that was never killed (same machine, one thread)."""
    env = {**os.environ, "PCAL_THREADS": "1"}
    command = [sys.executable, "-m", "cli.main", *map(str, _command(samples, tmp_path / "k"))]
    process = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    for line in process.stdout:
        if line.startswith("Source-only seed 0 ..."):
            break
    metrics = tmp_path / "k" / "runs" / "seed0" / "source-only" / "metrics.jsonl"
    while not metrics.is_file():  # killed once its first epoch is written
        assert process.poll() is None
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert (tmp_path / "k" / "results" / "al-vcd" / "seed0.json").is_file()
    assert not (tmp_path / "k" / "results" / "source-only").exists()
    for out in ("k", "unkilled"):
        finished = subprocess.run([*command[:-1], str(tmp_path / out)], cwd=REPO, env=env,
                                  capture_output=True, text=True)
        assert finished.returncode == 0, finished.stdout + finished.stderr
    for cell in ("source-only", "al-vcd", "asfda-vcd", "target-only"):
        killed, unkilled = (RunResult.read(tmp_path / out / "results" / cell / "seed0.json")
                            for out in ("k", "unkilled"))
        assert (killed.val_miou, killed.steps) == (unkilled.val_miou, unkilled.steps), cell


def test_run_titles_name_cell_and_seed():
    assert Run(2, Cell.parse("ada-vcd@20")).title == "ADA-vcd@20 seed 2"

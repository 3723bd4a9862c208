"""The pcal command line: every bad input gives one line on stderr and exit code 2."""

import json
import subprocess
import sys

import numpy as np
import pytest
import typer

from cli.main import app
from pcal.datasets import kitti
from pcal.datasets.classmaps import TASKS
from pcal.datasets.formats import FORMATS
from pcal.nn import MODELS
from pcal.render.scans import VIEWS
from pcal.select.strategies import REDUCTIONS, STRATEGIES
from pcal.sim.domains import DOMAINS
from pcal.train.config import LOSSES, SCHEDULES, SETTINGS
from pcal.voxel import ROUNDINGS
from tests.helpers import assert_one_line_error, make_kitti, make_nuscenes

CONVERT = ("convert", "--format", "semantickitti", "--task", "syn2kitti")


def test_convert_and_info(tmp_path, run_cli):
    src = make_kitti(tmp_path / "src", {"00": 2, "08": 1})
    result = run_cli(*CONVERT, "--data", src, "--out", tmp_path / "out")
    assert result.exit_code == 0, result.output
    assert "Converted 3 scans, 600 points" in result.stdout
    info = run_cli("info", "--data", tmp_path / "out", "--json", tmp_path / "m.json")
    assert info.exit_code == 0
    for text in ("syn2kitti", "split train", "2 scans", "traffic-sign"):
        assert text in info.stdout
    assert json.loads((tmp_path / "m.json").read_text())["task"] == "syn2kitti"


def test_convert_nuscenes_and_map_file(tmp_path, run_cli):
    src = make_nuscenes(tmp_path / "src", {"scene-0001": 2})
    yaml_text = run_cli("classmap", "nus2kitti", "--yaml").stdout
    (tmp_path / "map.yaml").write_text(yaml_text)
    result = run_cli("convert", "--data", src, "--out", tmp_path / "out", "-f", "nuscenes", "--map",
                     tmp_path / "map.yaml")
    assert result.exit_code == 0, result.output
    assert "manmade" in run_cli("info", "--data", tmp_path / "out").stdout


def _write_bad(src, kind):
    velodyne, labels = src / "sequences/00/velodyne", src / "sequences/00/labels"
    if kind == "bin size":
        (velodyne / "000001.bin").write_bytes(b"\0" * 18)
    elif kind == "label count":
        kitti.write_labels(labels / "000001.label", np.zeros(3, np.uint32))
    elif kind == "nan":
        pts = kitti.read_points(velodyne / "000001.bin").copy()
        pts[5, 1] = np.inf
        kitti.write_points(velodyne / "000001.bin", pts)
    elif kind == "empty":
        (velodyne / "000001.bin").write_bytes(b"")
        (labels / "000001.label").write_bytes(b"")
    elif kind == "missing label":
        (labels / "000001.label").unlink()


@pytest.mark.parametrize("kind, fragments", [
    ("bin size", ["000001.bin", "not a multiple of the 16-byte record"]),
    ("label count", ["000001.label", "has 3 labels but its scan has 200 points"]),
    ("nan", ["000001.bin", "NaN or inf coordinates (first at point 5)"]),
    ("empty", ["000001.bin", "empty scan"]),
    ("missing label", ["000001.label", "missing label file"]),
])
def test_convert_bad_files(tmp_path, run_cli, kind, fragments):
    src = make_kitti(tmp_path / "src", {"00": 2})
    _write_bad(src, kind)
    assert_one_line_error(run_cli(*CONVERT, "--data", src, "--out", tmp_path / "out"), *fragments)
    assert not (tmp_path / "out").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]


@pytest.mark.parametrize("args, fragments", [
    (("--format", "kitti", "--task", "syn2kitti"), ["--format", "unknown format 'kitti'"]),
    (("--format", "semantickitti", "--task", "k2n"), ["--task", "unknown task 'k2n'"]),
    (("--format", "semantickitti"), ["--task", "give either --task TASK or --map FILE"]),
    (("--format", "semantickitti", "--task", "syn2kitti", "--side", "up"), ["unknown side"]),
])
def test_convert_bad_options(tmp_path, run_cli, args, fragments):
    src = make_kitti(tmp_path / "src", {"00": 1})
    assert_one_line_error(run_cli("convert", "--data", src, "--out", tmp_path / "out", *args),
                          *fragments)


def test_convert_missing_source(tmp_path, run_cli):
    assert_one_line_error(run_cli(*CONVERT, "--data", tmp_path / "nope", "--out", tmp_path / "out"),
                          "nope", "no such folder")


def test_info_unreadable_manifest(tmp_path, run_cli):
    (tmp_path / "pcal.yaml").write_text("classes: [")
    assert_one_line_error(run_cli("info", "--data", tmp_path), "pcal.yaml", "not valid YAML")
    assert_one_line_error(run_cli("info", "--data", tmp_path / "none"), "pcal.yaml",
                          "no such file")


COMMANDS = typer.main.get_command(app).commands


def test_every_command_documents_its_options(run_cli):
    assert len(COMMANDS) >= 15
    for name, command in COMMANDS.items():
        result = run_cli(name, "--help")
        assert result.exit_code == 0
        text = " ".join(result.stdout.split())
        assert "Example" in text and "pcal " + name in text, name
        for param in command.params:
            assert param.name == "help" or getattr(param, "help", None), (name, param.name)


@pytest.mark.parametrize("command, option, registry", [
    ("train", "strategy", STRATEGIES), ("select", "strategy", STRATEGIES),
    ("train", "model", MODELS), ("train", "loss", LOSSES), ("train", "setting", SETTINGS),
    ("train", "reduce", REDUCTIONS), ("select", "reduce", REDUCTIONS),
    ("render-errors", "view", VIEWS), ("render-scan", "view", VIEWS),
    ("convert", "format", FORMATS), ("convert", "task", TASKS), ("simulate", "sensor", DOMAINS),
    ("select", "select_rounding", ROUNDINGS), ("train", "select_rounding", ROUNDINGS),
    ("train", "schedule", SCHEDULES),
])
def test_choice_lists_in_help_come_from_the_registries(command, option, registry):
    (param,) = [p for p in COMMANDS[command].params if p.name == option]
    for name in registry:
        assert name in param.help, (command, option, name)


def test_console_script_runs():
    result = subprocess.run([sys.executable, "-m", "cli.main", "--help"], capture_output=True,
                            text=True, check=True)
    assert "convert" in result.stdout and "info" in result.stdout


def test_version_and_help_without_bool_types(run_cli):
    import pcal

    result = run_cli("--version")
    assert result.exit_code == 0 and result.stdout.startswith(f"pcal {pcal.__version__}; ")
    assert "sparse convolution: " in result.stdout
    for command in ([], ["train"], ["demo"], ["render-scan"]):
        text = run_cli(*command, "--help").stdout
        assert "--help" in text and "<bool>" not in text


def test_counts_take_singular_nouns():
    from cli.common import counted

    assert counted(1, "scan") == "1 scan" and counted(0, "file") == "0 files"
    assert counted(12000, "scan") == "12,000 scans"


def test_stage_lines_off_a_terminal(capsys):
    from cli.common import counting_progress

    progress, advance = counting_progress("simulating kitti64", 8)
    with progress:
        advance()
    assert "simulating kitti64 (8) ..." in capsys.readouterr().out


def test_the_run_summary_is_a_short_table():
    from rich.console import Console

    from cli.train import run_summary

    metrics = {"epoch": 5, "loss": 0.51234, "val_miou": 0.1234,
               "round": {"round": 5, "strategy": "vcd", "reduce": "max", "mode": "online",
                         "annotated_voxels": 1234, "labelled_share": 0.00031}}
    console = Console(width=100, record=True)
    console.print(run_summary("runs/asfda", metrics))
    text = console.export_text()
    assert "12.3%" in text and "5 (vcd, online)" in text and "1,234 voxels, 0.031%" in text
    assert "{" not in text and "(max" not in text


def test_device_auto_is_the_cpu_without_cuda():
    import torch

    from pcal.train.predictor import device_name, resolve_device

    assert device_name("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    assert device_name("cpu") == "cpu" and resolve_device("auto").type in ("cpu", "cuda")


def test_a_conversion_that_ignores_most_points_warns_once(tmp_path, run_cli):
    src = make_kitti(tmp_path / "src", {"00": 2})  # SemanticKITTI ids, converted as POSS
    result = run_cli("convert", "--format", "semanticposs", "--task", "syn2poss", "--data", src,
                     "--out", tmp_path / "out")
    assert result.exit_code == 0, result.output
    lines = [x for x in result.stderr.splitlines() if x.startswith("pcal: warning:")]
    assert len(lines) == 1, result.stderr
    assert "of the 400 points are ignored or of raw ids semanticposs does not define: is " \
           "--format semanticposs right?" in lines[0]
    ok = run_cli(*CONVERT, "--data", src, "--out", tmp_path / "ok")
    assert ok.exit_code == 0 and "warning" not in ok.stderr

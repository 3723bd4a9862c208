"""pcal train / evaluate / predict through the CLI, and their one-line errors."""

import pytest
import torch

from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from tests.helpers import assert_one_line_error, make_kitti, small_dataset

TRAIN = ("train", "--setting", "target-only", "--width", "0.25", "--epochs", "1",
         "--batch-size", "1", "--voxel-size", "0.1")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("trained")
    data = small_dataset(root, 2_000, sequences=("00", "08"))
    from typer.testing import CliRunner

    from cli.main import app
    result = CliRunner().invoke(app, [*TRAIN, "--data", str(data), "--out", str(root / "run")])
    assert result.exit_code == 0, result.output
    return data, root / "run"


def test_train_evaluate_predict(trained, tmp_path, run_cli):
    data, run = trained
    assert (run / "best.pt").is_file() and (run / "metrics.jsonl").is_file()
    result = run_cli("evaluate", "--checkpoint", run / "best.pt", "--data", data,
                     "--json", tmp_path / "e.json")
    assert result.exit_code == 0, result.output
    assert "mIoU" in result.stdout and (tmp_path / "e.json").is_file()
    scan = data / "sequences/08/velodyne/000000.bin"
    result = run_cli("predict", scan, "--checkpoint", run / "last.pt", "--out", tmp_path / "p")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "p/08/000000.label").stat().st_size == 4 * 2_000  # the scan's id


def test_predict_a_dataset_folder_for_select(trained, tmp_path, run_cli):
    import numpy as np

    data, run = trained
    result = run_cli("predict", data / "sequences", "--checkpoint", run / "last.pt", "--out",
                     tmp_path / "p", "--save-probs")
    assert result.exit_code == 0, result.output
    assert "Wrote 4 files" in result.stdout  # 2 scans (00 and 08): labels + probabilities
    probs = np.load(tmp_path / "p/00/000000.probs.npy")
    assert probs.shape == (2_000, 19) and np.allclose(probs.sum(1), 1, atol=1e-4)
    result = run_cli("select", "--data", data, "--store", tmp_path / "s", "--strategy", "vcd",
                     "--probs", tmp_path / "p", "--split", "val")
    assert result.exit_code == 0, result.output  # predict's layout is the one select reads


def test_predict_refuses_two_scans_with_one_output(trained, tmp_path, run_cli):
    import shutil

    data, run = trained
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        shutil.copy(data / "sequences/00/velodyne/000000.bin", tmp_path / folder / "x.bin")
    assert_one_line_error(run_cli("predict", tmp_path / "a/x.bin", tmp_path / "b/x.bin",
                                  "--checkpoint", run / "last.pt", "--out", tmp_path / "o"),
                          "b/x.bin", "same outputs (x.label) as")
    assert not (tmp_path / "o").exists()
    nested = tmp_path / "drive"
    (nested / "left").mkdir(parents=True)
    (nested / "right").mkdir()
    for side in ("left", "right"):
        shutil.copy(data / "sequences/00/velodyne/000000.bin", nested / side / "x.bin")
    (nested / "notes.txt").write_text("not a scan")
    result = run_cli("predict", nested, "--checkpoint", run / "last.pt", "--out", tmp_path / "o")
    assert result.exit_code == 0, result.output  # one folder: the relative paths differ
    assert sorted(p.relative_to(tmp_path / "o").as_posix()
                  for p in (tmp_path / "o").rglob("*.label")) == ["left/x.label", "right/x.label"]
    assert_one_line_error(run_cli("predict", nested, "--pattern", "*.ply", "--checkpoint",
                                  run / "last.pt", "--out", tmp_path / "o2"),
                          "drive", "holds no point files matching '*.ply'")


def test_checkpoint_of_another_task(trained, tmp_path, run_cli):
    _, run = trained
    other = make_kitti(tmp_path / "src", {"08": 1})
    convert(other, tmp_path / "nus7", "semantickitti", TASKS["kitti2nus"])
    assert_one_line_error(run_cli("evaluate", "--checkpoint", run / "best.pt", "--data",
                                  tmp_path / "nus7"),
                          "best.pt", "trained for task syn2kitti with 19 classes", "has 7")


def test_missing_and_corrupt_checkpoints(trained, tmp_path, run_cli):
    data, _ = trained
    assert_one_line_error(run_cli("evaluate", "--checkpoint", tmp_path / "none.pt", "--data",
                                  data), "none.pt", "no such checkpoint")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    assert_one_line_error(run_cli("predict", data / "sequences/00/velodyne/000000.bin",
                                  "--checkpoint", tmp_path / "bad.pt", "--out", tmp_path / "o"),
                          "bad.pt", "not a readable checkpoint")
    assert not (tmp_path / "o").exists()


def test_cuda_asked_for_where_there_is_none(trained, tmp_path, run_cli):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    data, run = trained
    assert_one_line_error(run_cli(*TRAIN, "--data", data, "--out", tmp_path / "r2",
                                  "--device", "cuda"), "--device", "no CUDA device")
    assert_one_line_error(run_cli("evaluate", "--checkpoint", run / "best.pt", "--data", data,
                                  "--device", "cuda"), "--device", "no CUDA device")


def test_empty_split_and_bad_options(trained, tmp_path, run_cli):
    data, run = trained
    assert_one_line_error(run_cli("evaluate", "--checkpoint", run / "best.pt", "--data", data,
                                  "--split", "test"), "no split 'test'")
    only_val = make_kitti(tmp_path / "src", {"08": 1})
    convert(only_val, tmp_path / "v", "semantickitti", TASKS["syn2kitti"])
    assert_one_line_error(run_cli(*TRAIN, "--data", tmp_path / "v", "--out", tmp_path / "r"),
                          "no scans in split 'train'")
    assert_one_line_error(run_cli(*TRAIN, "--data", data, "--out", tmp_path / "r3",
                                  "--model", "pointnet"), "--model", "unknown value")


def test_evaluate_saved_predictions(trained, tmp_path, run_cli):
    import json

    import numpy as np

    data, run = trained
    by_model = run_cli("evaluate", "--checkpoint", run / "last.pt", "--data", data, "--out",
                       tmp_path / "native", "--json", tmp_path / "a.json")
    assert by_model.exit_code == 0, by_model.output
    assert run_cli("predict", data / "sequences", "--checkpoint", run / "last.pt", "--out",
                   tmp_path / "unified").exit_code == 0
    for pred, extra in ((tmp_path / "native", ["--native"]), (tmp_path / "unified", [])):
        result = run_cli("evaluate", "--pred", pred, *extra, "--data", data, "--json",
                         tmp_path / "b.json")
        assert result.exit_code == 0, result.output
        a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
        assert a["confusion"] == b["confusion"]  # the same labels, read back
    label = tmp_path / "unified/08/000000.label"
    np.zeros(5, np.uint32).tofile(label)
    assert_one_line_error(run_cli("evaluate", "--pred", tmp_path / "unified", "--data", data),
                          "000000.label", "holds 5 labels; scan 08/000000 has 2,000 points")
    np.zeros(2_000, np.uint32).tofile(label)
    assert_one_line_error(run_cli("evaluate", "--pred", tmp_path / "unified", "--data", data),
                          "000000.label", "label 0 at point 0 is not one of the unified ids")
    assert_one_line_error(run_cli("evaluate", "--data", data), "give --checkpoint or --pred")
    native = tmp_path / "native/sequences/08/predictions/000000.label"
    raw = np.fromfile(native, np.uint32)
    raw[:500] = 0  # SemanticKITTI's "unlabeled": false negatives of their true class
    raw.tofile(native)
    result = run_cli("evaluate", "--pred", tmp_path / "native", "--native", "--data", data,
                     "--json", tmp_path / "c.json")
    assert result.exit_code == 0, result.output
    c = json.loads((tmp_path / "c.json").read_text())
    truth = UnifiedDataset(data).load("08/000000").labels
    assert sum(c["predicted_ignored"].values()) == int((truth[:500] > 0).sum())
    assert c["miou"] < a["miou"]


def test_a_finished_run_is_extended_by_resume_with_more_epochs(tmp_path, run_cli):
    import json

    data = small_dataset(tmp_path, 1_000)
    out = tmp_path / "run"
    assert run_cli(*TRAIN, "--data", data, "--out", out).exit_code == 0
    result = run_cli("train", "--out", out, "--resume", "--epochs", "3")  # no other option
    assert result.exit_code == 0, result.output
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["epoch"] for m in lines] == [1, 2, 3]
    assert json.loads((out / "config.json").read_text())["schedule"]["epochs"] == 3
    assert_one_line_error(run_cli("train", "--out", out, "--resume", "--epochs", "2"),
                          "--epochs", "has done 3 epochs already; give at least 3")
    assert_one_line_error(run_cli("train", "--out", out, "--resume", "--lr", "0.5"),
                          "last.pt", "other options (schedule.lr)")
    assert_one_line_error(run_cli("train", "--out", tmp_path / "none", "--resume"),
                          "none", "holds no run to resume (no config.json)")

"""The Predictor: a checkpoint loaded once, its task and grid, logits / probabilities / labels."""

import numpy as np
import pytest
import torch

from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError
from pcal.train.checkpoint import LAST, Task
from pcal.train.config import TrainConfig
from pcal.train.evaluation import evaluate_checkpoint, evaluate_split
from pcal.train.loop import fit
from pcal.train.predictor import Predictor, predicted_ids, resolve_device
from tests.helpers import small_dataset


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("predictor")
    data = small_dataset(root, 2_000)
    fit(TrainConfig.of("target-only", data, str(root / "run"), width=0.25, epochs=1,
                    batch_size=1, voxel_size=0.15, augment=False))
    return data, root / "run" / LAST


def test_predictor_knows_its_task_and_grid(run):
    data, checkpoint = run
    predictor = Predictor.load(checkpoint)
    manifest = UnifiedDataset(data).manifest
    assert predictor.voxel_size == 0.15 and predictor.device == torch.device("cpu")
    assert predictor.task == Task.of(manifest)
    assert predictor.task.raw_ids.tolist() == manifest.raw_ids.tolist()
    assert predictor.task.raw_ids[1] == 10 and predictor.task.raw_ids[0] == 0  # car, ignored


def test_logits_probabilities_and_labels_agree_for_a_scan_and_raw_points(run):
    data, checkpoint = run
    predictor = Predictor.load(checkpoint)
    scan = UnifiedDataset(data).load("00/000000")
    logits = predictor.logits(scan)
    assert logits.shape == (scan.num_points, 19) and logits.dtype == torch.float32
    probs = predictor.probabilities(np.asarray(scan.points))
    assert probs.shape == (scan.num_points, 19) and np.allclose(probs.sum(1), 1, atol=1e-5)
    labels = predictor.labels(scan)
    assert np.array_equal(labels, logits.argmax(1).numpy() + 1)
    assert labels.min() >= 1 and labels.max() <= 19
    assert np.array_equal(predictor.raw_labels(scan), predictor.task.raw_ids[labels])
    assert np.array_equal(predicted_ids(probs), labels)  # probabilities rank as the logits


def test_predicted_ids_are_the_best_column_plus_one_for_tensors_and_arrays():
    scores = np.array([[0.1, 0.7, 0.2], [0.9, 0.05, 0.05], [0.2, 0.3, 0.5]], np.float32)
    assert predicted_ids(scores).tolist() == [2, 1, 3]
    assert predicted_ids(torch.from_numpy(scores)).tolist() == [2, 1, 3]
    assert predicted_ids(scores).dtype == np.int64


def test_load_refuses_other_classes_and_an_absent_device(run):
    _, checkpoint = run
    with pytest.raises(OptionError, match="trained for task syn2kitti with 19 classes"):
        Predictor.load(checkpoint, class_names=["car", "road"])
    with pytest.raises(OptionError, match="unknown device 'tpu'"):
        resolve_device("tpu")


def test_evaluate_checkpoint_is_evaluate_split_of_the_loaded_predictor(run, tmp_path):
    data, checkpoint = run
    direct = evaluate_split(Predictor.load(checkpoint), UnifiedDataset(data), "train")
    scans = []
    one_call = evaluate_checkpoint(checkpoint, data, "train", out=tmp_path / "preds",
                                   on_scan=lambda: scans.append(1))
    assert np.array_equal(direct.confusion, one_call.confusion) and scans == [1]
    assert (tmp_path / "preds/sequences/00/predictions/000000.label").stat().st_size == 8_000

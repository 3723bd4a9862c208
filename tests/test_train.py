"""Supervised training, checkpoints, evaluation and prediction."""

import itertools
import json

import numpy as np
import pytest
import torch

from pcal.datasets import kitti
from pcal.datasets.classmaps import TASKS
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError
from pcal.nn import build_network
from pcal.nn.models import SPVCNN, VoxelInput
from pcal.train.checkpoint import Task
from pcal.train.config import TrainConfig
from pcal.train.data import ScanDataset, augment, collate
from pcal.train.evaluation import evaluate_split
from pcal.train.loop import fit
from pcal.train.losses import lovasz_softmax, segmentation_loss
from pcal.train.metrics import confusion_matrix, iou_per_class, mean_iou
from pcal.train.predictor import Predictor
from tests.helpers import small_dataset


def config(data, out, **kw):
    base = dict(setting="target-only", data=str(data), out=str(out), width=0.25, epochs=4,
                batch_size=1, lr=0.1, voxel_size=0.1, augment=False)
    return TrainConfig.of(**{**base, **kw})


@pytest.mark.slow
def test_training_overfits_one_scan(tmp_path):
    data = small_dataset(tmp_path, 10_000)
    losses = []
    fit(config(data, tmp_path / "run", epochs=40, loss="ce", label_smoothing=0.0),
        on_epoch=lambda m: losses.append(m["loss"]))
    assert losses[0] / losses[-1] > 5, losses  # plain cross-entropy falls by more than 5x
    result = evaluate_split(Predictor.load(tmp_path / "run/last.pt"), UnifiedDataset(data),
                            "train")
    assert result.miou > 0.3, result.to_dict()["iou"]
    lines = (tmp_path / "run/metrics.jsonl").read_text().splitlines()
    assert len(lines) == 40 and json.loads(lines[-1])["epoch"] == 40
    assert (tmp_path / "run/best.pt").is_file() and (tmp_path / "run/config.json").is_file()


def test_resume_continues_the_same_loss_curve(tmp_path):
    data = small_dataset(tmp_path, 3_000, sequences=("00", "01"))
    straight, resumed = [], []
    fit(config(data, tmp_path / "a", augment=True), on_epoch=lambda m: straight.append(m))
    with pytest.raises(KeyboardInterrupt):
        fit(config(data, tmp_path / "b", augment=True), on_step=_stop_after(5))
    fit(config(data, tmp_path / "b", augment=True), resume=True,
        on_epoch=lambda m: resumed.append(m))
    a = [json.loads(x) for x in (tmp_path / "a/metrics.jsonl").read_text().splitlines()]
    b = [json.loads(x) for x in (tmp_path / "b/metrics.jsonl").read_text().splitlines()]
    assert [m["epoch"] for m in b] == [1, 2, 3, 4] and len(resumed) == 2
    assert np.allclose([m["loss"] for m in a], [m["loss"] for m in b], rtol=1e-5)


def _stop_after(steps):
    def on_step(s):
        if s["step"] == steps:
            raise KeyboardInterrupt

    return on_step


def test_resume_refuses_other_options(tmp_path):
    data = small_dataset(tmp_path, 2_000)
    fit(config(data, tmp_path / "run", epochs=1))
    with pytest.raises(OptionError, match="other options"):
        fit(config(data, tmp_path / "run", epochs=1, lr=0.5), resume=True)


def test_confusion_and_miou_by_hand():
    truth = np.array([1, 1, 1, 2, 2, 3, 0, 0])
    pred = np.array([1, 1, 2, 2, 3, 3, 1, 2])
    cm = confusion_matrix(truth, pred, 4)
    assert cm[:3, :3].tolist() == [[2, 1, 0], [0, 1, 1], [0, 0, 1]]
    # IoU: car 2/(2+0+1), class 2 1/(1+1+1), class 3 1/(1+1+0); class 4 n/a
    ious = iou_per_class(cm)
    assert np.allclose(ious[:3], [2 / 3, 1 / 3, 1 / 2]) and np.isnan(ious[3])
    assert mean_iou(cm) == pytest.approx((2 / 3 + 1 / 3 + 1 / 2) / 3)


class _ByHeight(torch.nn.Module):
    """Predicts class 9 (road) for points below z = -1.5 m, else class 13 (building)."""

    def forward(self, batch: VoxelInput) -> torch.Tensor:
        logits = torch.zeros(len(batch.point_feats), 19)
        low = batch.point_feats[:, 2] < -1.5
        logits[low, 8] = 1.0
        logits[~low, 12] = 1.0
        return logits


def test_evaluate_split_matches_a_hand_computed_miou(tmp_path):
    data = small_dataset(tmp_path, 2_000)
    ds = UnifiedDataset(data)
    scan = ds.load("00/000000")
    pred = np.where(scan.points[:, 2] < -1.5, 9, 13)
    expected = mean_iou(confusion_matrix(scan.labels, pred, 19))
    predictor = Predictor(_ByHeight(), Task.of(ds.manifest), 0.1, torch.device("cpu"))
    result = evaluate_split(predictor, ds, "train", out=tmp_path / "preds")
    assert result.miou == pytest.approx(expected)
    native = kitti.read_labels(tmp_path / "preds/sequences/00/predictions/000000.label")
    assert set(np.unique(native).tolist()) <= {40, 50}  # road, building in SemanticKITTI ids


def test_spvcnn_and_lovasz_train_a_step(tmp_path):
    data = small_dataset(tmp_path, 3_000)
    metrics = fit(config(data, tmp_path / "run", model="spvcnn", loss="ce+lovasz", epochs=2))
    assert np.isfinite(metrics["loss"])
    batch = collate([ScanDataset(UnifiedDataset(data), ["00/000000"], 0.1)[0]])
    logits = SPVCNN(4, 19, 0.25)(batch.inputs)
    assert logits.shape == (3_000, 19)


@pytest.mark.parametrize("model", ["minkunet", "spvcnn"])
def test_a_training_step_is_the_same_bit_for_bit(tmp_path, model, torch_threads):
    """The gradients of one batch, twice, on two threads: a coarse grid and the points in
    random order, so that both threads add into the same voxels at once."""
    data = small_dataset(tmp_path, 60_000)
    batch = collate([ScanDataset(UnifiedDataset(data), ["00/000000"], 0.4)[0]])
    order = torch.randperm(len(batch.labels), generator=torch.Generator().manual_seed(0))
    x = batch.inputs
    inputs = VoxelInput(x.coords, x.feats, x.inverse[order], x.point_feats[order])
    torch.manual_seed(0)
    net = build_network(model, 4, 19, 0.25)
    torch.set_num_threads(2)
    grads = []
    for _ in range(2):
        net.zero_grad()
        segmentation_loss(net(inputs), batch.labels[order]).backward()
        grads.append([p.grad.clone() for p in net.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(*grads))


def test_losses_ignore_unlabelled_points():
    logits = torch.randn(6, 3, requires_grad=True)
    labels = torch.tensor([1, 2, 0, 0, 3, 1])
    loss = segmentation_loss(logits, labels, "ce+lovasz")
    loss.backward()
    assert torch.all(logits.grad[2:4] == 0)
    assert segmentation_loss(logits, torch.zeros(6, dtype=torch.int64)).item() == 0
    perfect = torch.tensor([[10.0, -10], [-10, 10]])
    assert lovasz_softmax(perfect, torch.tensor([0, 1])).item() < 1e-6


def test_augment_and_collate():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(50, 4)).astype(np.float32)
    a = augment(points, np.random.default_rng(1))
    assert a.shape == points.shape and np.array_equal(a[:, 3], points[:, 3])
    assert np.allclose(np.linalg.norm(a[:, :2] - a[:, :2].mean(0), axis=1).std(),
                       np.linalg.norm(points[:, :2] - points[:, :2].mean(0), axis=1).std(),
                       rtol=0.15)
    assert np.array_equal(a, augment(points, np.random.default_rng(1)))


def test_collate_offsets(tmp_path):
    data = small_dataset(tmp_path, 1_000, sequences=("00", "01"))
    ds = ScanDataset(UnifiedDataset(data), ["00/000000", "01/000000"], 0.1)
    batch = collate([ds[0], ds[1]])
    assert batch.point_offsets == [0, 1000, 2000]
    assert set(batch.inputs.coords[:, 0].tolist()) == {0, 1}
    n0 = len(ds[0].coords)
    assert batch.inputs.inverse[1000:].min() >= n0


def test_predict_on_the_real_unlabelled_sweep(real, tmp_path):
    from pcal.train.predict import find_inputs, predict_files

    data = small_dataset(tmp_path, 2_000)
    fit(config(data, tmp_path / "run", epochs=1))
    sweep = next((real / "nuscenes/sweeps_unlabeled").glob("*.pcd.bin"))
    written = predict_files(tmp_path / "run/last.pt", find_inputs([sweep]), tmp_path / "out",
                            native=True, save_probs=True)
    labels = kitti.read_labels(written[0])
    assert len(labels) == 34_688
    assert set(np.unique(labels).tolist()) <= set(TASKS["syn2kitti"].inverse("target").values())
    probs = np.load(written[1])
    assert probs.shape == (34_688, 19) and np.allclose(probs.sum(1), 1, atol=1e-4)


@pytest.mark.cuda
def test_cuda_training_step_matches_cpu(tmp_path):
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device: torch.cuda.is_available() is False")
    data = small_dataset(tmp_path, 3_000)
    cpu = fit(config(data, tmp_path / "cpu", epochs=1))
    gpu = fit(config(data, tmp_path / "gpu", epochs=1, device="cuda"))
    assert gpu["loss"] == pytest.approx(cpu["loss"], rel=1e-3)


def test_mixed_precision_on_cpu_trains(tmp_path):
    data = small_dataset(tmp_path, 2_000)
    metrics = fit(config(data, tmp_path / "run", epochs=1, amp=True))
    assert np.isfinite(metrics["loss"])


def test_the_official_recipe_is_the_default():
    cfg = TrainConfig.of("al", "d", "o")
    assert (cfg.num_epochs, cfg.scans_per_step, cfg.peak_lr()) == (50, 16, 0.16)
    assert TrainConfig.of("source-only", "d", "o").num_epochs == 10
    ada = TrainConfig.of("ada", "d", "o", init="i", source="s")
    assert (ada.scans_per_step, ada.peak_lr(), ada.ada.epochs) == (8, 0.08, 30)
    assert TrainConfig.of("al", "d", "o").peak_lr(processes=2) == 0.32
    assert TrainConfig.of("al", "d", "o", lr=0.05).peak_lr(processes=2) == 0.05
    assert (cfg.loss.name, cfg.loss.label_smoothing, cfg.loss.clip_grad_norm,
            cfg.schedule.name) == ("ce+lovasz", 0.1, 10.0, "official")


def test_official_schedule_warms_up_from_and_decays_to_the_floor():
    from pcal.train.loop import learning_rate

    lrs = [learning_rate(s, 10, 5, 0.16) for s in range(50)]
    assert lrs[0] == pytest.approx(0.16 * 0.001) and lrs[10] == pytest.approx(0.16)
    assert all(a < b for a, b in itertools.pairwise(lrs[:11]))  # warm-up rises
    assert all(a > b for a, b in itertools.pairwise(lrs[10:]))  # then decays
    assert min(lrs) >= 0.16 * 0.001  # never below the floor


def test_label_smoothing_raises_the_loss_of_confident_right_answers():
    logits = torch.full((4, 19), -10.0)
    logits[torch.arange(4), torch.tensor([0, 1, 2, 3])] = 10.0
    labels = torch.tensor([1, 2, 3, 4])
    plain = segmentation_loss(logits, labels)
    smoothed = segmentation_loss(logits, labels, label_smoothing=0.1)
    assert plain < 1e-6 < smoothed


def test_gradients_are_clipped_to_the_norm(tmp_path, monkeypatch):
    data = small_dataset(tmp_path, 1_000)
    norms = []
    real = torch.nn.utils.clip_grad_norm_

    def recording(parameters, max_norm):
        parameters = list(parameters)
        real(parameters, max_norm)
        norms.append(float(torch.norm(torch.stack([p.grad.norm() for p in parameters]))))
        return norms[-1]

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", recording)
    fit(config(data, tmp_path / "run", epochs=1, lr=5.0, clip_grad_norm=0.5))
    assert norms and max(norms) <= 0.5 + 1e-4


def test_evaluation_reports_both_miou_conventions():
    from pcal.train.evaluation import Evaluation

    confusion = np.zeros((3, 3), np.int64)
    confusion[0, 0], confusion[1, 1], confusion[1, 0] = 4, 2, 2  # class 3 absent everywhere
    result = Evaluation(["a", "b", "c"], confusion, 1).to_dict()
    assert result["iou"]["c"] is None
    assert result["miou"] == pytest.approx((4 / 6 + 2 / 4) / 2)
    assert result["miou_absent_as_zero"] == pytest.approx((4 / 6 + 2 / 4) / 3)


def test_salsanexts_weighted_cross_entropy_weighs_the_rare_classes_of_the_batch():
    logits = torch.randn(8, 3, generator=torch.Generator().manual_seed(0))
    labels = torch.tensor([1, 1, 1, 1, 1, 1, 2, 0])  # six of class 1, one of class 2, ignored
    target = torch.tensor([0, 0, 0, 0, 0, 0, 1])
    weight = 1 / (torch.tensor([6 / 7, 1 / 7, 0]) + 0.001)
    expected = torch.nn.functional.cross_entropy(logits[:7], target, weight=weight)
    plain = segmentation_loss(logits, labels, "ce")
    assert torch.allclose(segmentation_loss(logits, labels, "wce+lovasz"),
                          expected + lovasz_softmax(logits[:7], target))
    assert not torch.allclose(expected, plain)

"""The official recipe's switches: run configs, configs/, K + 1 outputs, the loss on voxels,
the official SPVCNN, and the per-voxel point cap."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pcal.datasets.classmaps import TASKS
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import BadFileError, OptionError
from pcal.nn.models import SPVCNN
from pcal.nn.sparse import SparseTensor
from pcal.train.checkpoint import build_model
from pcal.train.config import OPTIONS, TrainConfig, load_config
from pcal.train.data import ScanDataset, collate
from pcal.train.loop import CONFIG_NAME, METRICS_NAME, _loss, fit
from pcal.train.losses import segmentation_loss
from pcal.train.predictor import Predictor
from pcal.voxel import first_points, point_cap, voxelize
from tests.helpers import REPO, small_dataset

#: The official code's recipes (its two voxel networks), and pcal's for the paper's range-view
#: and BEV backbones (no official config).
CONFIGS = sorted(p for m in ("minkunet", "spvcnn") for p in (REPO / "configs" / m).rglob("*.yaml"))
BACKBONE_CONFIGS = sorted(p for m in ("salsanext", "polarnet")
                          for p in (REPO / "configs" / m).rglob("*.yaml"))


def tiny(data, out, **kw):
    return TrainConfig.of("target-only", data, out, **{
        **dict(width=0.25, epochs=2, batch_size=1, voxel_size=0.1, augment=True), **kw})


def metrics_of(run: Path) -> list[dict]:
    lines = [json.loads(x) for x in (run / METRICS_NAME).read_text().splitlines()]
    return [{k: v for k, v in m.items() if k != "scans_per_s"} for m in lines]


def test_every_recipe_in_configs_loads_and_builds_its_model():
    assert len(CONFIGS) == 4 * 5 * 2
    for path in CONFIGS:
        model, task, setting = path.parts[-3], path.parts[-2], path.stem
        assert "BIT-DA/Annotator configs/" in path.read_text().splitlines()[1], path
        cfg = load_config(path, data="target_u", out="run", init="src/last.pt",
                          source="source_u").check()
        assert (cfg.setting, cfg.model.name, cfg.model.outputs) == (setting, model, "k+1")
        net = build_model(cfg, len(TASKS[task].classes))
        assert net.classifier.out_features == len(TASKS[task].classes) + 1
        if cfg.active:
            s = cfg.selection
            assert (s.mode, s.point_cap, s.rounding, cfg.rounds, cfg.num_epochs) == (
                "online", "auto", "trunc", 5, 50)
            assert [cfg.round_at(e) for e in (0, 3, 6, 9, 12, 15)] == [1, 2, 3, 4, 5, None]
        assert cfg.peak_lr() == (0.08 if setting == "ada" else 0.16)
        assert cfg.num_epochs == (10 if setting in ("source-only", "target-only") else 50)
        assert cfg.data.voxel_features == "first"
        assert cfg.ada.keep_source_forward == (setting == "ada")


def test_the_backbones_recipes_take_the_official_training_recipe_and_table_4s_budget():
    assert len(BACKBONE_CONFIGS) == 2 * 5
    for path in BACKBONE_CONFIGS:
        model, setting = path.parts[-3], path.stem
        assert "No official config" in path.read_text().splitlines()[1], path
        cfg = load_config(path, data="target_u", out="run", init="src/last.pt",
                          source="source_u").check()
        assert (cfg.setting, cfg.model.name, cfg.model.outputs) == (setting, model, "k+1")
        assert cfg.peak_lr() == (0.08 if setting == "ada" else 0.16)
        assert cfg.loss.over == "points"
        assert cfg.num_epochs == (10 if setting in ("source-only", "target-only") else 50)
        assert cfg.ada.keep_source_forward == (setting == "ada")
        if cfg.active:
            assert (cfg.selection.budget, cfg.rounds) == (10, 5)
    salsanext = load_config(REPO / "configs/salsanext/syn2poss/al.yaml", data="d", out="r")
    assert (salsanext.model.range_rows, salsanext.model.fov_up) == (40, 7.0)  # Pandora 40
    polarnet = load_config(REPO / "configs/polarnet/syn2poss/al.yaml", data="d", out="r")
    assert (polarnet.model.polar_rho_cells, polarnet.model.polar_phi_cells,
            polarnet.model.polar_z_cells) == (480, 360, 32)


def test_a_config_file_and_the_command_line_combine(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("setting: al\nmodel: {name: spvcnn, width: 0.5}\n"
                    "selection: {strategy: margin, point_cap: 40}\n")
    cfg = load_config(path, data="kitti_u", out="runs/a", width=0.25, select_rounding="trunc")
    assert (cfg.model.name, cfg.model.width, cfg.selection.strategy) == ("spvcnn", 0.25, "margin")
    assert (cfg.selection.point_cap, cfg.selection.rounding, cfg.data.root) == (
        40, "trunc", "kitti_u")
    assert load_config(path, setting="ada", out="o", data="d").setting == "ada"
    assert TrainConfig.from_dict(cfg.to_dict(), "x") == cfg


@pytest.mark.parametrize("text, message", [
    ("setting: al\nmodel: {nme: spvcnn}\n", "section 'model': unknown key 'nme'"),
    ("setting: al\nschedule: {epochs: ten}\n", "'epochs' is 'ten', not int"),
    ("setting: al\noptimizer: {}\n", "unknown key 'optimizer'"),
    ("setting: [al\n", "not a readable run config"),
    ("- al\n", "expected a mapping"),
])
def test_bad_config_files_name_the_file_and_the_key(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(BadFileError, match=message) as e:
        load_config(path, data="d", out="o")
    assert str(e.value).startswith(str(path))


def test_a_config_without_a_setting_or_folder_says_so(tmp_path):
    (tmp_path / "c.yaml").write_text("model: {width: 0.5}\n")
    with pytest.raises(OptionError, match="--setting: is given neither"):
        load_config(tmp_path / "c.yaml", data="d", out="o")
    with pytest.raises(OptionError, match="--outputs"):
        TrainConfig.of("al", "d", "o", outputs="k+2").check()
    with pytest.raises(OptionError, match="--flavour"):
        TrainConfig.of("al", "d", "o", flavour="x")


def test_every_option_names_one_field():
    fields = list(OPTIONS.values())
    assert len(fields) == len(set(fields))
    cfg = TrainConfig.of("al", "d", "o", point_cap="auto", select_mode="online")
    assert cfg.with_options(**{k: getattr(getattr(cfg, s) if s else cfg, f)
                               for k, (s, f) in OPTIONS.items()}) == cfg


def test_a_runs_config_json_repeats_the_run(tmp_path):
    data = small_dataset(tmp_path, 2_000)
    fit(tiny(data, tmp_path / "a", loss_on="voxels", outputs="k+1"))
    again = load_config(tmp_path / "a" / CONFIG_NAME, out=str(tmp_path / "b"))
    assert again == tiny(data, tmp_path / "b", loss_on="voxels", outputs="k+1")
    fit(again)
    assert metrics_of(tmp_path / "a") == metrics_of(tmp_path / "b")


def test_train_cli_takes_a_config_and_overrides(tmp_path, run_cli):
    data = small_dataset(tmp_path, 1_500)
    path = tmp_path / "recipe.yaml"
    path.write_text("# a recipe\nsetting: target-only\nmodel: {width: 0.25}\n"
                    "schedule: {epochs: 3, batch_size: 1, lr: 0.05}\ndata: {voxel_size: 0.1}\n")
    result = run_cli("train", "--config", path, "--target", data, "--out", tmp_path / "run",
                     "--epochs", "1")
    assert result.exit_code == 0, result.output
    written = json.loads((tmp_path / "run" / CONFIG_NAME).read_text())
    assert written["schedule"] == {"epochs": 1, "batch_size": 1, "lr": 0.05,
                                   "lr_per_sample": 0.01, "name": "official",
                                   "finetune_lr_factor": 1.0}
    assert written["data"]["root"] == str(data) and written["model"]["width"] == 0.25
    result = run_cli("train", "--config", tmp_path / "nope.yaml", "--out", tmp_path / "x")
    assert result.exit_code == 2 and "nope.yaml: no such run config" in result.output


def test_k_plus_1_outputs_keep_class_0_out_of_every_target_and_prediction(tmp_path):
    data = small_dataset(tmp_path, 1_500)
    fit(tiny(data, tmp_path / "run", outputs="k+1", epochs=1))
    predictor = Predictor.load(tmp_path / "run" / "last.pt")
    scan = UnifiedDataset(data).load("00/000000")
    assert predictor.model.classifier.out_features == 20
    assert predictor.probabilities(scan).shape == (1_500, 19)
    assert predictor.labels(scan).min() >= 1
    logits = torch.randn(5, 4, requires_grad=True)
    labels = torch.tensor([1, 3, 0, 2, 3])
    expected = torch.nn.functional.cross_entropy(logits[[0, 1, 3, 4]],
                                                 torch.tensor([1, 3, 2, 3]))
    assert segmentation_loss(logits, labels, class_zero=True).item() == pytest.approx(
        expected.item())


def test_the_loss_on_voxels_reads_each_training_voxels_first_point(tmp_path):
    data = small_dataset(tmp_path, 2_000)
    sample = ScanDataset(UnifiedDataset(data), ["00/000000"], 0.1)[0]
    batch = collate([sample])
    first = np.flatnonzero(first_points(voxelize(sample.point_feats[:, :3], 0.1), 1))
    assert np.array_equal(np.sort(batch.representatives.numpy()), first)
    assert len(first) == len(sample.coords) < 2_000
    logits = torch.randn(2_000, 19)
    on_voxels = _loss(tiny(data, "o", loss_on="voxels"), logits, batch, "cpu")
    expected = segmentation_loss(logits[first], batch.labels[first], "ce+lovasz", 0.1)
    assert on_voxels.item() == pytest.approx(expected.item())
    assert _loss(tiny(data, "o"), logits, batch, "cpu").item() != pytest.approx(
        on_voxels.item())


def test_spvcnn_is_the_official_one(tmp_path):
    net = SPVCNN(4, 19, 1.0)
    assert net.classifier.in_features == 480  # z1 (256) + z2 (128) + z3 (96)
    x = SparseTensor(torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0]]), torch.randn(2, 3))
    z = torch.randn(5, 3)
    index = torch.tensor([0, 0, 1, 1, 1])
    fused = net._to_voxels(x, z, index).feats  # the voxel features are replaced, not added to
    assert torch.allclose(fused, torch.stack([z[:2].mean(0), z[2:].mean(0)]))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, 6), min_size=1, max_size=80), st.integers(1, 5))
def test_the_point_cap_keeps_each_voxels_first_points(voxel_of_point, cap):
    xyz = np.zeros((len(voxel_of_point), 3))
    xyz[:, 0] = np.array(voxel_of_point) + 0.5
    voxels = voxelize(xyz, 1.0)
    kept = first_points(voxels, cap)
    assert np.array_equal(np.bincount(voxels.inverse[kept], minlength=voxels.num_voxels),
                          np.minimum(voxels.counts, cap))
    for v in range(voxels.num_voxels):  # the lowest indices of the voxel
        members = np.flatnonzero(voxels.inverse == v)
        assert np.array_equal(np.flatnonzero(kept & (voxels.inverse == v)), members[:cap])
    assert first_points(voxels, None).all()
    assert point_cap(voxels, "auto") == min(np.sort(voxels.counts)[::-1][
        max(1, int(0.01 * voxels.num_voxels)) - 1], 100)


def test_first_point_features_train_and_predict_alike(tmp_path):
    """A model trained on its voxels' first points' features is evaluated on them too."""
    from pcal.train.checkpoint import LAST
    from pcal.train.predictor import Predictor

    data = small_dataset(tmp_path, 2_000)
    fit(tiny(data, tmp_path / "first", voxel_features="first", epochs=1))
    predictor = Predictor.load(tmp_path / "first" / LAST, "cpu")
    assert predictor.voxel_features == "first"
    sample = ScanDataset(UnifiedDataset(data), ["00/000000"], 0.1, voxel_features="first")[0]
    firsts = np.unique(sample.inverse, return_index=True)[1]
    assert np.array_equal(sample.feats, sample.point_feats[firsts])
    with pytest.raises(OptionError, match="--voxel-features: unknown value 'median'"):
        tiny(data, tmp_path / "x", voxel_features="median").check()


def test_ada_can_keep_the_source_forward_after_its_source_epochs(tmp_path):
    """After the source epochs the source batch still moves the batch-norm statistics (as the
    official code), or does not reach the network at all."""
    data = small_dataset(tmp_path, 1_500, sequences=("00", "08"))
    fit(TrainConfig.of("source-only", data, tmp_path / "src", width=0.25, epochs=1,
                       batch_size=1, voxel_size=0.2, augment=False))
    stats = {}
    for keep in (True, False):
        out = tmp_path / f"ada-{keep}"
        fit(TrainConfig.of("ada", data, out, width=0.25, epochs=2, batch_size=1,
                           voxel_size=0.2, augment=False, source=str(data),
                           init=str(tmp_path / "src" / "last.pt"), source_epochs=0,
                           keep_source_forward=keep, budget=1, strategy="random"))
        model = torch.load(out / "last.pt", weights_only=True)["model"]
        stats[keep] = {k: v for k, v in model.items() if k.endswith("running_mean")}
    assert any(not torch.equal(stats[True][k], stats[False][k]) for k in stats[True])

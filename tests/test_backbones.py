"""The range-view and BEV backbones through pcal's seam: points in, per-point logits out,
trained, recorded in their runs and used by an active round like the voxel networks."""

import importlib
import inspect
import json

import pytest
import torch

from pcal.datasets.unified import UnifiedDataset
from pcal.nn import MODELS, build_network
from pcal.train.config import ModelOptions, TrainConfig
from pcal.train.data import ScanDataset, collate
from pcal.train.loop import fit
from pcal.train.losses import segmentation_loss
from tests.helpers import SAMPLE_DATA, small_dataset

#: Each backbone at a size a test trains in seconds (the range image keeps two rows and the
#: polar grid two distance cells after four poolings).
SMALL = {"salsanext": {"range_rows": 32, "range_cols": 128},
         "polarnet": {"polar_rho_cells": 32, "polar_phi_cells": 48, "polar_z_cells": 8,
                      "polar_rho_max": 30.0}}


@pytest.mark.parametrize("model", SMALL)
def test_the_backbone_overfits_one_scan_and_every_parameter_learns(tmp_path, model):
    data = small_dataset(tmp_path, 4_000)
    batch = collate([ScanDataset(UnifiedDataset(data), ["00/000000"], 0.1)[0]])
    torch.manual_seed(0)
    net = build_network(model, 4, 19, 0.25, **SMALL[model])
    optimizer = torch.optim.Adam(net.parameters(), lr=0.01)
    for step in range(40):
        optimizer.zero_grad()
        loss = segmentation_loss(net(batch.inputs), batch.labels)
        loss.backward()
        if step == 0:
            first = loss.item()
            silent = [n for n, p in net.named_parameters()
                      if p.grad is None or not torch.any(p.grad != 0)]
            assert silent == []
        optimizer.step()
    assert loss.item() < 0.5 * first


@pytest.mark.parametrize("model", SMALL)
def test_a_run_records_its_projection_and_repeats(tmp_path, model):
    data = small_dataset(tmp_path, 3_000)
    results = []
    for name in ("a", "b"):
        config = TrainConfig.of("target-only", data, tmp_path / name, model=model, width=0.25,
                                epochs=2, batch_size=1, device="cpu", **SMALL[model])
        results.append(fit(config)["loss"])
    path = tmp_path / "a" / "config.json"
    again = TrainConfig.from_dict(json.loads(path.read_text()), path)
    assert again.model.name == model
    assert all(getattr(again.model, k) == v for k, v in SMALL[model].items())
    assert results[0] == results[1]


@pytest.mark.parametrize("model", SMALL)
def test_an_active_round_on_the_sample(tmp_path, run_cli, model):
    """convert -> train -> select --checkpoint -> annotate -> train ASFDA and ADA from the
    model, the backbone and its projection from a config file."""
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(json.dumps({"model": {"name": model, "width": 0.25, **SMALL[model]},
                                  "schedule": {"batch_size": 2}, "device": "cpu"}))
    data = tmp_path / "k_u"
    assert run_cli("convert", "--data", SAMPLE_DATA / "kitti64", "--out", data, "--format",
                   "semantickitti", "--task", "syn2kitti").exit_code == 0
    source = tmp_path / "source"
    result = run_cli("train", "--config", recipe, "--setting", "target-only", "--data", data,
                     "--out", source, "--epochs", "1")
    assert result.exit_code == 0, result.output
    store = tmp_path / "labels"
    result = run_cli("select", "--checkpoint", source / "best.pt", "--data", data, "--store",
                     store, "--strategy", "vcd", "--per-round", "2", "--device", "cpu")
    assert result.exit_code == 0, result.output
    assert run_cli("annotate", "--data", data, "--store", store, "--oracle").exit_code == 0
    result = run_cli("train", "--config", recipe, "--setting", "asfda", "--data", data,
                     "--out", tmp_path / "asfda", "--init", source / "best.pt", "--epochs", "1",
                     "--budget", "1", "--per-round", "1")
    assert result.exit_code == 0, result.output
    result = run_cli("train", "--config", recipe, "--setting", "ada", "--data", data,
                     "--source", data, "--out", tmp_path / "ada", "--init", source / "best.pt",
                     "--epochs", "1", "--budget", "1", "--per-round", "1")
    assert result.exit_code == 0, result.output
    for run in ("asfda", "ada"):
        config = json.loads((tmp_path / run / "config.json").read_text())
        assert config["model"]["name"] == model
        assert all(config["model"][k] == v for k, v in SMALL[model].items())


@pytest.mark.parametrize("model", SMALL)
def test_the_run_configs_defaults_are_the_networks_own(model):
    """``ModelOptions`` (imported without torch's networks) repeats each backbone's defaults:
    a run config that leaves an option out builds the network its authors' defaults give."""
    module, cls = MODELS[model]
    network = getattr(importlib.import_module(f"pcal.nn.{module}"), cls)
    defaults = {name: p.default for name, p in inspect.signature(network).parameters.items()
                if name not in ("in_channels", "num_classes", "width")}
    options = ModelOptions()
    assert defaults == {name: getattr(options, name) for name in defaults}

"""The active settings (AL, ASFDA, ADA): budgets, rounds, resuming, pausing for annotation."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from pcal.datasets import kitti
from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError
from pcal.select.store import LabelStore, voxels_of_queries
from pcal.select.strategies import STRATEGIES
from pcal.sim.simulate import simulate
from pcal.train import loop
from pcal.train.checkpoint import Task
from pcal.train.config import TrainConfig
from pcal.train.data import ScanDataset
from pcal.train.distributed import ALONE, Ranks
from pcal.train.loop import fit
from pcal.train.predictor import Predictor
from pcal.voxel import voxelize
from tests.helpers import REPO


def cropped(root, sensor, fmt, task, scans=4, radius=10.0, seed=0):
    """A small simulated dataset: scans cropped to ``radius`` metres, converted."""
    simulate(root / "sim", sensor, scans, sequences=2, seed=seed)
    for path in sorted((root / "sim").rglob("velodyne/*.bin")):
        label = kitti.find_label(path)
        points, labels = kitti.read_points(path), kitti.read_labels(label)
        keep = np.linalg.norm(points[:, :2], axis=1) < radius
        kitti.write_points(path, points[keep])
        kitti.write_labels(label, labels[keep])
    convert(root / "sim", root / "u", fmt, TASKS[task])
    return root / "u"


@pytest.fixture(scope="module")
def domains(tmp_path_factory):
    """A kitti64 target (2 train, 2 val scans), a synthetic source, a source checkpoint."""
    root = tmp_path_factory.mktemp("domains")
    target = cropped(root / "t", "kitti64", "semantickitti", "syn2kitti")
    source = cropped(root / "s", "synthetic", "synlidar", "syn2kitti", seed=1)
    fit(config(source, root / "src", "source-only", lr=0.05))
    return target, source, root / "src" / "last.pt"


def config(data, out, setting, **kw):
    base = dict(setting=setting, data=str(data), out=str(out), width=0.25, epochs=6,
                batch_size=1, lr=0.02, voxel_size=0.1, augment=False, budget=40,
                per_round=20, rounds_every=1, strategy="vcd")
    return TrainConfig.of(**{**base, **kw})


def check_budget(target, out, budget):
    dataset = UnifiedDataset(target)
    store = LabelStore(out / "labels")
    for scan_id in dataset.scan_ids("train"):
        scan = dataset.load(scan_id)
        record = store.load_scan(scan_id, scan.num_points)
        keys = {tuple(q) for q in record.queries[:, 1:4]}
        assert len(record.queries) == len(keys) == budget  # exactly, and never twice
        assert (record.queries[:, 4] == 1).all()
        vm = voxelize(scan.points[:, :3], 0.25)
        assert np.array_equal(record.labelled,
                              np.isin(vm.inverse, voxels_of_queries(vm, record.queries)))


@pytest.mark.slow
@pytest.mark.parametrize("setting", ["al", "asfda", "ada"])
def test_setting_spends_the_budget_and_beats_its_round_0_model(domains, tmp_path, setting):
    target, source, init = domains
    extra = {"al": {}, "asfda": {"init": str(init)},
             "ada": {"init": str(init), "source": str(source)}}[setting]
    # 8 of the 10 epochs after the last round, like the official schedule's 76%: fine-tuning
    # a source model at the from-scratch rate first drops below it and climbs back later
    metrics = fit(config(target, tmp_path / "run", setting, epochs=10, **extra))
    check_budget(target, tmp_path / "run", 40)
    assert metrics["val_miou"] > metrics["initial_val_miou"], metrics
    lines = [json.loads(x) for x in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    assert [line.get("round", {}).get("round") for line in lines] == [1, 2] + [None] * 8
    assert lines[1]["round"]["annotated_voxels"] == 80 and lines[1]["round"]["labelled_share"] > 0


def test_active_options_are_checked(domains, tmp_path):
    target, _, _ = domains
    with pytest.raises(OptionError, match="--init SOURCE_CKPT"):
        fit(config(target, tmp_path / "a", "asfda"))
    with pytest.raises(OptionError, match="the budget would not be spent"):
        fit(config(target, tmp_path / "b", "al", epochs=2, rounds_every=2))
    with pytest.raises(OptionError, match="labelled --source"):
        fit(config(target, tmp_path / "c", "ada", init="x.pt"))


@pytest.mark.slow
@pytest.mark.parametrize("mode, stop_at", [("eval", 3), ("online", 1), ("online", 3)])
def test_interrupted_active_run_resumes_to_the_same_result(domains, tmp_path, mode, stop_at):
    target, _, _ = domains
    full = fit(config(target, tmp_path / "full", "al", augment=True, select_mode=mode))

    def stop(s):  # step 3: in epoch 1, after its round; 1: inside the online round
        if s["step"] == stop_at:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(config(target, tmp_path / "part", "al", augment=True, select_mode=mode),
            on_step=stop)
    resumed = fit(config(target, tmp_path / "part", "al", augment=True, select_mode=mode),
                  resume=True)
    assert resumed["val_miou"] == pytest.approx(full["val_miou"])
    assert resumed["loss"] == pytest.approx(full["loss"], rel=1e-5)
    a = (tmp_path / "full/labels/store.json").read_text()
    b = (tmp_path / "part/labels/store.json").read_text()
    strip = [{k: v for k, v in r.items() if k != "seconds"} for r in json.loads(a)["rounds"]]
    assert strip == [{k: v for k, v in r.items() if k != "seconds"}
                     for r in json.loads(b)["rounds"]]


@pytest.mark.slow
def test_pause_for_annotation_then_resume(domains, tmp_path, run_cli):
    target, _, _ = domains
    cfg = config(target, tmp_path / "run", "al", pause_for_annotation=True)
    paused = fit(cfg)
    assert paused["paused"] == 1 and (tmp_path / "run/queries/round_1").is_dir()
    dataset = UnifiedDataset(target)
    for scan_id in dataset.scan_ids("train"):  # a "person" answers with the ground truth
        doc = json.loads((tmp_path / f"run/queries/round_1/{scan_id}.json").read_text())
        scan = dataset.load(scan_id)
        answer = np.zeros(scan.num_points, np.uint32)
        for q in doc["queries"]:
            answer[q["point_indices"]] = scan.labels[q["point_indices"]]
        kitti.write_labels(tmp_path / "answers" / f"{scan_id}.label", answer)
    assert fit(cfg, resume=True)["paused"] == 1  # not annotated yet: still paused
    result = run_cli("annotate", "--data", target, "--store", tmp_path / "run/labels",
                     "--import", tmp_path / "answers")
    assert result.exit_code == 0, result.output
    again = fit(cfg, resume=True)
    assert again["paused"] == 2  # trained epoch 0, paused before round 2


@pytest.mark.slow
def test_a_round_labelled_on_the_page_lets_the_paused_run_resume(domains, tmp_path):
    from pcal.select.labelling import LabellingSession

    target, _, _ = domains
    cfg = config(target, tmp_path / "run", "al", pause_for_annotation=True)
    assert fit(cfg)["paused"] == 1
    dataset = UnifiedDataset(target)
    store = LabelStore(tmp_path / "run/labels")
    with store.locked():  # as annotate --serve holds it
        session = LabellingSession(dataset, store)
        for scan_id in session.scan_ids:  # a person who answers with the ground truth
            work = session.work(scan_id)
            for v, query in enumerate(work.voxels):
                truth = dataset.load(scan_id).labels[query.points]
                for class_id in np.unique(truth):  # 0: ignored (the page's X key)
                    session.label(scan_id, v, int(class_id), points=truth == class_id)
                session.save(scan_id, v)
        assert session.done
    assert store.reload().open_round() is None
    assert fit(cfg, resume=True)["paused"] == 2  # trained on, paused before round 2


@pytest.mark.slow
def test_sigkill_during_training_then_resume(domains, tmp_path):
    target, _, _ = domains
    args = [sys.executable, "-m", "cli.main", "train", "--setting", "al", "--data",
            str(target), "--width", "0.25", "--epochs", "6", "--batch-size", "1",
            "--voxel-size", "0.1", "--budget", "2", "--per-round", "1", "--rounds-every", "1",
            "--strategy", "entropy", "--lr", "0.05", "--no-augment"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run([*args, "--out", str(tmp_path / "full")], check=True, env=env,
                   capture_output=True)
    proc = subprocess.Popen([*args, "--out", str(tmp_path / "part")], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics = tmp_path / "part/metrics.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and (not metrics.exists() or
                                      len(metrics.read_text().splitlines()) < 3):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)  # somewhere in epoch 4
    proc.wait()
    subprocess.run([*args, "--out", str(tmp_path / "part"), "--resume"], check=True, env=env,
                   capture_output=True)
    full = [json.loads(x) for x in (tmp_path / "full/metrics.jsonl").read_text().splitlines()]
    part = [json.loads(x) for x in (tmp_path / "part/metrics.jsonl").read_text().splitlines()]
    assert [m["epoch"] for m in part] == list(range(1, 7))
    assert np.allclose([m["loss"] for m in full], [m["loss"] for m in part], rtol=1e-5)
    assert full[-1]["val_miou"] == pytest.approx(part[-1]["val_miou"])


@pytest.mark.slow
def test_two_processes_select_what_one_selects_and_train(domains, tmp_path):
    target, _, _ = domains
    args = ["train", "--setting", "al", "--data", str(target), "--width", "0.25",
            "--epochs", "3", "--batch-size", "1", "--voxel-size", "0.1", "--budget", "3",
            "--per-round", "3", "--strategy", "vcd", "--lr", "0.05", "--no-augment"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for name, extra in (("one", []), ("two", ["--nproc", "2"])):
        subprocess.run([sys.executable, "-m", "cli.main", *args, "--out", str(tmp_path / name),
                        *extra], check=True, env=env, capture_output=True, timeout=300)
    dataset = UnifiedDataset(target)
    one, two = LabelStore(tmp_path / "one/labels"), LabelStore(tmp_path / "two/labels")
    for scan_id in dataset.scan_ids("train"):  # round 1: chosen by the same initial model
        n = dataset.load(scan_id).num_points
        assert np.array_equal(one.load_scan(scan_id, n).queries, two.load_scan(scan_id, n).queries)
    lines = [json.loads(x) for x in (tmp_path / "two/metrics.jsonl").read_text().splitlines()]
    assert len(lines) == 3 and lines[-1]["loss"] < lines[0]["loss"]


_SLOW_SELECTION = """
import sys, time
from pathlib import Path
import numpy as np
from pcal.datasets.unified import UnifiedDataset
from pcal.select.options import RoundOptions
from pcal.select.rounds import select_round
from pcal.select.store import LabelStore

target, store, marks = sys.argv[1:4]
def slow(scan):  # a model pass that takes a while, marking each scan it starts
    Path(marks, scan.scan_id.replace("/", "_")).touch()
    time.sleep(float(sys.argv[4]))
    rng = np.random.default_rng(len(scan.points))
    p = rng.random((scan.num_points, 19)).astype(np.float32)
    return p / p.sum(1, keepdims=True)
select_round(UnifiedDataset(target), LabelStore(store), RoundOptions("entropy", per_round=2), slow)
"""


@pytest.mark.slow
def test_sigkill_during_a_selection_round(domains, tmp_path):
    target, _, _ = domains
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    run = [sys.executable, "-c", _SLOW_SELECTION, str(target)]
    (tmp_path / "marks").mkdir()
    subprocess.run([*run, str(tmp_path / "full"), str(tmp_path / "marks"), "0"], check=True,
                   env=env, capture_output=True)
    for mark in (tmp_path / "marks").iterdir():
        mark.unlink()
    proc = subprocess.Popen([*run, str(tmp_path / "part"), str(tmp_path / "marks"), "2"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and len(list((tmp_path / "marks").iterdir())) < 2:
        time.sleep(0.02)  # the second scan has started: the first one's record is written
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    part = LabelStore(tmp_path / "part")
    assert part.rounds == [] and any((tmp_path / "part/scans").rglob("*.npz"))
    subprocess.run([*run, str(tmp_path / "part"), str(tmp_path / "marks"), "0"], check=True,
                   env=env, capture_output=True)
    dataset = UnifiedDataset(target)
    full, part = LabelStore(tmp_path / "full"), LabelStore(tmp_path / "part")
    assert len(part.rounds) == 1
    for scan_id in dataset.scan_ids("train"):
        n = dataset.load(scan_id).num_points
        assert np.array_equal(full.load_scan(scan_id, n).queries,
                              part.load_scan(scan_id, n).queries)


def test_online_selection_scores_each_scan_with_its_own_training_forward(domains, tmp_path,
                                                                        monkeypatch):
    target, _, _ = domains
    forwards = []  # (train mode?, outputs) of every forward pass of the run's network
    build = loop.build_model

    def hooked(cfg, num_classes):
        net = build(cfg, num_classes)
        net.register_forward_hook(lambda m, i, o: forwards.append((m.training, o.detach())))
        return net

    scored = []
    vcd = STRATEGIES["vcd"]
    monkeypatch.setattr(loop, "build_model", hooked)
    monkeypatch.setitem(STRATEGIES, "vcd", lambda v, probs, *a: scored.append(probs) or
                        vcd(v, probs, *a))
    cfg = config(target, tmp_path / "run", "al", augment=True, select_mode="online", epochs=1,
                 budget=20)
    fit(cfg)
    steps = [out for training, out in forwards if training]
    assert len(steps) == len(scored) == 2  # one training forward per scan, each scores it
    for out, probs in zip(steps, scored):
        assert np.allclose(torch.softmax(out, 1).numpy(), probs, atol=1e-6)
    dataset = UnifiedDataset(target)
    first = dataset.load(dataset.scan_ids("train")[loop._order(cfg, 0, 2)[0]])
    torch.manual_seed(cfg.seed)  # the network before its first step, in eval mode
    initial = Predictor(build(cfg, 19), Task.of(dataset.manifest), 0.1, torch.device("cpu"))
    assert not np.allclose(initial.probabilities(first), scored[0], atol=1e-3)
    store = LabelStore(tmp_path / "run/labels")
    assert [(r.mode, r.annotated, r.queried_voxels) for r in store.rounds] == [
        ("online", True, 40)]
    check_budget(target, tmp_path / "run", 20)


def test_each_scan_is_selected_online_by_exactly_one_process(domains, tmp_path):
    target, _, _ = domains
    scans = ScanDataset(UnifiedDataset(target), [f"s{i}" for i in range(7)], 0.1)
    cfg = config(target, tmp_path, "al")
    shares = [loop._first_visits(scans, cfg, 3, Ranks(r, 3)) for r in range(3)]
    assert sorted(s for share in shares for s in share) == scans.scan_ids
    assert loop._first_visits(scans, cfg, 3, ALONE) == set(scans.scan_ids)

"""Trust boundaries: a checkpoint cannot run code, a store cannot lose labels silently, and one
lock guards a store whatever path names it."""

from __future__ import annotations

import errno
import json
import os
import random
import shutil

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pcal.datasets.unified import UnifiedDataset
from pcal.errors import BadFileError, BusyError, PcalError, WriteError
from pcal.fileio import exclusive, lock_path
from pcal.select import rounds
from pcal.select.options import RoundOptions, SelectionGrid
from pcal.select.store import LabelStore
from pcal.train.checkpoint import LAST, convert_legacy, load_checkpoint
from pcal.train.config import TrainConfig
from pcal.train.loop import fit
from tests.helpers import assert_one_line_error, small_dataset


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A converted dataset (2 train scans, 1 val scan), a second one of other scans, and an AL
    run on the first that spent its budget (2 rounds of 1 voxel)."""
    root = tmp_path_factory.mktemp("trust")
    data = small_dataset(root / "a", 1_500, sequences=("00", "01", "08"))
    other = small_dataset(root / "b", 1_000, sequences=("00", "01", "02", "08"))
    fit(_al(data, root / "run"))
    return data, other, root / "run"


def _al(data, out, epochs=2):
    return TrainConfig.of("al", data, str(out), width=0.25, epochs=epochs, batch_size=1,
                          voxel_size=0.2, budget=2, per_round=1, rounds_every=1,
                          strategy="random", augment=False)


class _Payload:
    """A pickle that, when loaded, writes ``marker``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('ran')",)


def test_a_pickle_payload_in_a_checkpoint_never_runs(made, tmp_path, run_cli):
    data, _, run = made
    marker = tmp_path / "ran"
    checkpoint = torch.load(run / LAST, weights_only=True)
    checkpoint["metrics"] = {"note": _Payload(marker)}
    torch.save(checkpoint, tmp_path / "evil.pt")
    for args in (["evaluate", "--checkpoint", tmp_path / "evil.pt", "--data", data],
                 ["train", "--setting", "asfda", "--data", data, "--init",
                  tmp_path / "evil.pt", "--out", tmp_path / "o", "--budget", "1"]):
        result = run_cli(*args)
        assert_one_line_error(result, "evil.pt", "holds Python objects",
                              "pcal convert-checkpoint")
        assert not marker.exists(), "the checkpoint's pickle ran"
    assert not (tmp_path / "o").exists()


def test_an_older_checkpoint_is_refused_and_converted_on_request(made, tmp_path, run_cli):
    """Format 1 pickled numpy's RNG state: refused as it stands, read after conversion, and
    the converted run resumes with the same RNG state."""
    _, _, run = made
    checkpoint = torch.load(run / LAST, weights_only=True)
    old = {**checkpoint, "format": 1,
           "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
                   "python": random.getstate()}}
    torch.save(old, tmp_path / "old.pt")
    with pytest.raises(BadFileError, match="pcal convert-checkpoint"):
        load_checkpoint(tmp_path / "old.pt")
    result = run_cli("convert-checkpoint", tmp_path / "old.pt", "--out", tmp_path / "new.pt")
    assert result.exit_code == 0, result.output
    new = load_checkpoint(tmp_path / "new.pt")
    assert new["format"] == 2 and new["epoch"] == checkpoint["epoch"]
    assert np.array_equal(new["rng"]["numpy"]["keys"].numpy(), old["rng"]["numpy"][1])
    assert new["rng"]["python"]["internal"] == list(old["rng"]["python"][1])
    with pytest.raises(BadFileError, match="no such checkpoint"):
        convert_legacy(tmp_path / "absent.pt", tmp_path / "x.pt")


@pytest.mark.parametrize("name, change, fragment", [
    ("epoch -1", lambda c: c.update(epoch=-1), "epoch is -1"),
    ("step a string", lambda c: c.update(step="7"), "step is '7'"),
    ("epoch past the schedule", lambda c: c.update(epoch=99), "epoch is 99"),
    ("an optimizer buffer of another shape",
     lambda c: c["optimizer"]["state"][0].update(momentum_buffer=torch.zeros(3)),
     "its optimizer, scaler or RNG state cannot be restored"),
    ("no numpy RNG keys", lambda c: c["rng"]["numpy"].pop("keys"), "RNG state is not pcal's"),
    ("a torch RNG state of the wrong size", lambda c: c["rng"].update(torch=torch.zeros(
        3, dtype=torch.uint8)), "cannot be restored"),
], ids=lambda v: v if isinstance(v, str) else "")
def test_a_spoiled_checkpoint_is_refused_on_resume_before_anything_changes(
        made, tmp_path, run_cli, name, change, fragment):
    _, _, run = made
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    checkpoint = torch.load(copy / LAST, weights_only=True)
    change(checkpoint)
    torch.save(checkpoint, copy / LAST)
    metrics = (copy / "metrics.jsonl").read_text()
    config = (copy / "config.json").read_text()
    result = run_cli("train", "--config", copy / "config.json", "--out", copy, "--resume")
    assert_one_line_error(result, "last.pt", fragment)
    assert (copy / "metrics.jsonl").read_text() == metrics
    assert (copy / "config.json").read_text() == config


def _store_copy(made, tmp_path):
    data, _, run = made
    shutil.copytree(run / "labels", tmp_path / "s")
    return data, tmp_path / "s"


def _edit(path, change):
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize("change, fragment", [
    (lambda d: d.pop("rounds"), "missing key 'rounds'"),
    (lambda d: d.pop("totals"), "missing key 'totals'"),
    (lambda d: d.pop("rounding"), "missing key 'rounding'"),
    (lambda d: d.pop("run"), "missing key 'run'"),
    (lambda d: d["totals"].pop("open_voxels"),
     "invalid label store totals: missing key 'open_voxels'"),
    (lambda d: d["totals"].update(points="many"),
     "invalid label store totals: 'points' is 'many', not int"),
    (lambda d: d["totals"]["class_counts"].pop("car"), "'totals.class_counts'"),
    (lambda d: d["dataset"].update(scans="2"),
     "invalid label store dataset: 'scans' is '2', not int"),
    (lambda d: d["rounds"][1].update(round=5), "rounds are numbered [1, 5]"),
    (lambda d: d["rounds"][0].pop("mode"), "missing key 'mode'"),
    (lambda d: d["run"].pop("budget"), "missing key 'budget'"),
], ids=["rounds", "totals", "rounding", "run", "open_voxels", "points", "class_counts",
        "scans", "round numbers", "mode", "run budget"])
def test_a_store_index_missing_or_spoiling_a_key_is_refused_naming_it(made, tmp_path, run_cli,
                                                                      change, fragment):
    _, store = _store_copy(made, tmp_path)
    _edit(store / "store.json", change)
    assert_one_line_error(run_cli("store-info", "--store", store), "store.json", fragment)


def _spoil_record(store, change):
    path = next((store / "scans").rglob("*.npz"))
    with np.load(path) as f:
        arrays = dict(f)
    change(arrays)
    np.savez_compressed(path, **arrays)
    return path


@pytest.mark.parametrize("change, fragment", [
    (lambda a: a["labels"].__setitem__(np.flatnonzero(a["labelled_round"])[0], 99),
     "holds label 99 outside the task's 0..19"),
    (lambda a: a["queries"].__setitem__((0, 4), 2), "annotated flag is not 0 or 1"),
    (lambda a: a["queries"].__setitem__((0, 0), 0), "has round 0"),
    (lambda a: a["queries"].__setitem__((0, 1), 200_000), "beyond +-131072"),
    (lambda a: a.update(queries=np.concatenate([a["queries"], a["queries"][:1]])),
     "a voxel is queried twice"),
    (lambda a: a["labels"].__setitem__(np.flatnonzero(a["labelled_round"] == 0)[0], 3),
     "labels on points it records as unlabelled"),
], ids=["label above C", "flag 2", "round 0", "key out of range", "duplicate", "stray label"])
def test_a_spoiled_store_record_is_refused_when_read(made, tmp_path, run_cli, change, fragment):
    data, store = _store_copy(made, tmp_path)
    _edit(store / "store.json", lambda d: d.update(run=None))  # a store of pcal select
    path = _spoil_record(store, change)
    for args in (["select", "--data", data, "--store", store, "--strategy", "random"],
                 ["annotate", "--data", data, "--store", store, "--oracle"]):
        assert_one_line_error(run_cli(*args), path.name, fragment)


def test_export_writes_nothing_where_a_later_record_is_spoiled(made, tmp_path, run_cli):
    data = made[0]
    store = tmp_path / "st"
    selected = run_cli("select", "--data", data, "--store", store, "--strategy", "random")
    assert selected.exit_code == 0
    last = sorted((store / "scans").rglob("*.npz"))[-1]
    with np.load(last) as f:
        arrays = dict(f)
    arrays["queries"][0, 4] = 2
    np.savez_compressed(last, **arrays)
    assert_one_line_error(run_cli("export-queries", "--data", data, "--store", store, "--out",
                                  tmp_path / "q"), last.name, "annotated flag is not 0 or 1")
    assert not any((tmp_path / "q").rglob("*.*"))


def test_render_frequency_counts_the_records_after_a_killed_annotation(made, tmp_path,
                                                                       run_cli, monkeypatch):
    from pcal.render import frequency

    data, store = _store_copy(made, tmp_path)
    labelled = LabelStore(store).totals["class_counts"]
    _edit(store / "store.json", lambda d: d.update(totals={}))  # as a killed annotate leaves
    drawn = []
    monkeypatch.setattr(frequency, "frequency_groups",
                        lambda whole, counts, names: drawn.append(counts) or [])
    monkeypatch.setattr(frequency, "render_frequency", lambda *a, **k: None)
    assert run_cli("render-frequency", "--data", data, "--store", store, "--out",
                   tmp_path / "f.png").exit_code == 0
    assert drawn == [[labelled]] and sum(labelled.values()) > 0
    assert_one_line_error(run_cli("render-frequency", "--data", data, "--store", store,
                                  "--title", "A", "--title", "B", "--out", tmp_path / "f.png"),
                          "--title", "2 titles for 1 --store")


def test_a_format_1_store_reads_as_a_store_of_no_run(made, tmp_path, run_cli):
    _, store = _store_copy(made, tmp_path)
    _edit(store / "store.json", lambda d: (d.pop("run"), d.update(format=1)))
    assert LabelStore(store).index.run is None
    assert run_cli("store-info", "--store", store).exit_code == 0


def test_a_runs_store_is_not_selected_by_hand_nor_past_its_budget(made, tmp_path, run_cli):
    data, _, run = made
    shutil.copytree(run, tmp_path / "run")
    store = tmp_path / "run" / "labels"
    before = (store / "store.json").read_text()
    assert_one_line_error(run_cli("select", "--data", data, "--store", store, "--strategy",
                                  "random"), "belongs to the training run",
                          "budget 2 voxels per scan in 2 rounds", "pcal train --resume")
    assert (store / "store.json").read_text() == before
    # the same folder resumed with a larger budget: refused, the store untouched
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    config["selection"]["budget"] = 3
    (tmp_path / "bigger.json").write_text(json.dumps(config))
    result = run_cli("train", "--config", tmp_path / "bigger.json", "--out", tmp_path / "run",
                     "--resume")
    assert result.exit_code == 2 and "budget" in result.stderr, result.output
    assert (store / "store.json").read_text() == before


def test_a_run_resumed_on_the_store_of_another_dataset_is_refused(made, tmp_path, run_cli):
    _, other, run = made
    shutil.copytree(run, tmp_path / "run")
    shutil.rmtree(tmp_path / "run" / "labels")
    rounds.select_round(UnifiedDataset(other), LabelStore(tmp_path / "run" / "labels"),
                        RoundOptions("random"), None, grid=SelectionGrid(voxel_size=0.25))
    result = run_cli("train", "--config", tmp_path / "run" / "config.json", "--out",
                     tmp_path / "run", "--resume", "--epochs", "3")
    assert_one_line_error(result, "labels", "was made for another dataset")


def test_a_moved_run_resumes_and_its_store_follows(made, tmp_path):
    data, _, run = made
    shutil.copytree(run, tmp_path / "moved")
    fit(_al(data, tmp_path / "moved", epochs=3), resume=True)
    owner = LabelStore(tmp_path / "moved" / "labels").index.run
    assert owner.out == str((tmp_path / "moved").resolve()) and owner.rounds == 2


def test_a_symlink_and_a_dotted_path_take_the_stores_one_lock(made, tmp_path):
    _, store = _store_copy(made, tmp_path)
    (tmp_path / "link").symlink_to(store)
    (tmp_path / "sub").mkdir()
    with exclusive(store):
        for other in (tmp_path / "link", tmp_path / "sub" / ".." / "s"):
            with (pytest.raises(BusyError, match=f"in use by process {os.getpid()}"),
                  LabelStore(other).locked()):
                pass


def test_deleting_the_lock_file_lets_no_second_writer_in(made, tmp_path, run_cli):
    data, store = _store_copy(made, tmp_path)
    _edit(store / "store.json", lambda d: d.update(run=None))
    with LabelStore(store).locked():
        lock_path(store).unlink()
        result = run_cli("select", "--data", data, "--store", store, "--strategy", "random")
        assert result.exit_code == 2 and "in use by another process" in result.stderr
    assert len(LabelStore(store).rounds) == 2


def test_select_and_annotate_beside_a_running_al_training_are_refused(made, tmp_path, run_cli):
    data, _, _ = made
    out = tmp_path / "run"
    results = []

    def beside(metrics):  # inside the run, between epochs
        if metrics["epoch"] == 1:
            results.append(run_cli("select", "--data", data, "--store", out / "labels",
                                   "--strategy", "random"))
            results.append(run_cli("annotate", "--data", data, "--store", out / "labels",
                                   "--oracle"))

    fit(_al(data, out), on_epoch=beside)
    assert len(results) == 2
    for result in results:
        assert result.exit_code == 2 and "in use by process" in result.stderr, result.output
    assert len(LabelStore(out / "labels").rounds) == 2


def test_a_full_disk_while_taking_a_lock_names_the_store(tmp_path, monkeypatch):
    from pcal import fileio

    def full(path, text, **kwargs):
        raise WriteError.of(path, OSError(errno.ENOSPC, "No space left on device"))

    monkeypatch.setattr(fileio, "atomic_write_text", full)
    with (pytest.raises(WriteError, match=r"store: cannot take its lock .*the disk is full"),
          exclusive(tmp_path / "store")):
        pass
    assert not (tmp_path / "store").exists()


def test_a_short_write_of_numpy_is_said_to_be_a_full_disk():
    from pcal.errors import os_reason

    assert os_reason(OSError("115249 requested and 44032 written")) == \
        "no space left on device (the disk is full)"
    assert os_reason(OSError(errno.ENOSPC, "No space left on device")).endswith("disk is full)")
    assert os_reason(OSError(errno.EACCES, "Permission denied")) == "permission denied"


def test_eval_json_of_a_split_without_labels_is_strict_json():
    from pcal.train.evaluation import Evaluation

    result = Evaluation(["a", "b"], np.zeros((2, 2), np.int64), 1).to_dict()
    text = json.dumps(result, allow_nan=False)  # raises on a bare NaN
    assert json.loads(text)["miou"] is None


_JSON = st.recursive(st.none() | st.booleans() | st.integers(-2**40, 2**40) |
                     st.floats(allow_nan=False) | st.text(max_size=8),
                     lambda inner: st.lists(inner, max_size=4) |
                     st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)


def _spoil(doc, choices, value):
    """``doc`` with the node that ``choices`` walk to replaced by ``value`` (or removed)."""
    node = doc
    for choice in choices:
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        if not keys:
            break
        key = keys[choice % len(keys)]
        if not isinstance(node[key], dict | list) or choice % 7 == 0:
            if value is _REMOVE and isinstance(node, dict):
                del node[key]
            else:
                node[key] = None if value is _REMOVE else value
            return doc
        node = node[key]
    return doc


_REMOVE = object()


@settings(max_examples=int(os.environ.get("PCAL_FUZZ_EXAMPLES", "25")), deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(choices=st.lists(st.integers(0, 100), min_size=1, max_size=6),
       value=_JSON | st.just(_REMOVE))
def test_a_spoiled_store_index_fails_only_with_pcal_errors(made, tmp_path_factory, choices,
                                                           value):
    data, _, run = made
    store = tmp_path_factory.mktemp("fuzz") / "s"
    shutil.copytree(run / "labels", store)
    doc = json.loads((store / "store.json").read_text())
    (store / "store.json").write_text(json.dumps(_spoil(doc, choices, value)))
    dataset = UnifiedDataset(data)
    try:
        label_store = LabelStore(store)
        label_store.check(dataset)
        label_store.count(dataset).to_dict()
        for scan_id in dataset.scan_ids(label_store.split):
            label_store.load_scan(scan_id, dataset.load(scan_id).num_points)
    except PcalError:
        pass


@settings(max_examples=int(os.environ.get("PCAL_FUZZ_EXAMPLES", "25")), deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(["queries", "labels", "labelled_round"]),
       values=st.lists(st.integers(-2**20, 2**20), max_size=40),
       shape=st.sampled_from(["same", "flat", "short"]))
def test_a_spoiled_store_record_fails_only_with_pcal_errors(made, tmp_path_factory, name,
                                                            values, shape):
    data, _, run = made
    store = tmp_path_factory.mktemp("fuzz") / "s"
    shutil.copytree(run / "labels", store)

    def change(arrays):
        old = arrays[name]
        new = old.copy().reshape(-1)
        new[:len(values)] = np.asarray(values[:new.size], dtype=np.int64).astype(new.dtype)
        arrays[name] = new.reshape(old.shape) if shape == "same" else \
            new if shape == "flat" else new[:-1]

    _spoil_record(store, change)
    dataset = UnifiedDataset(data)
    try:
        label_store = LabelStore(store)
        for scan_id in dataset.scan_ids("train"):
            label_store.load_scan(scan_id, dataset.load(scan_id).num_points)
            label_store.query_points(dataset.load(scan_id))
    except PcalError:
        pass

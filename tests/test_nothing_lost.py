"""Nothing lost: locks against a second writer, resume from any moment, writes that fail
cleanly, and readers that fail only with pcal's own error (fuzzed)."""

from __future__ import annotations

import contextlib
import errno
import json
import multiprocessing
import os
import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pcal.datasets.classmaps import TASKS, load_class_map
from pcal.datasets.convert import convert
from pcal.datasets.manifest import read_manifest
from pcal.datasets.pointfile import read_point_file
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import BusyError, OptionError, PcalError, WriteError
from pcal.fileio import atomic_write_text, exclusive, exclusive_beside, lock_path
from pcal.select import rounds
from pcal.select.options import RoundOptions
from pcal.select.store import LabelStore
from pcal.train import loop
from pcal.train.checkpoint import BEST, LAST
from pcal.train.config import TrainConfig
from tests.helpers import make_kitti, small_dataset

FUZZ_EXAMPLES = int(os.environ.get("PCAL_FUZZ_EXAMPLES", "25"))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two train scans and one val scan (cropped kitti64 sample)."""
    return small_dataset(tmp_path_factory.mktemp("data"), 1_500, sequences=("00", "01", "08"))


def _uniform(scan):
    return np.full((scan.num_points, 19), 1 / 19, np.float32)


def _slow_select(data, store, started, release):  # in another process
    def probabilities(scan):
        started.set()
        release.wait(60)
        return _uniform(scan)

    rounds.select_round(UnifiedDataset(data), LabelStore(store), RoundOptions("vcd", seed=1),
                        probabilities)


def _slow_annotate(data, store, started, release):  # in another process
    def oracle(scan, record, inside):
        started.set()
        release.wait(60)
        return scan.labels

    rounds.annotate_round(UnifiedDataset(data), LabelStore(store), oracle)


def _while_another_process_holds_the_store(target, data, store, attempt):
    """Run ``target`` in another process until it holds the store, then ``attempt``."""
    spawn = multiprocessing.get_context("spawn")
    started, release = spawn.Event(), spawn.Event()
    other = spawn.Process(target=target, args=(data, store, started, release))
    other.start()
    try:
        assert started.wait(120), "the other process did not start"
        with pytest.raises(BusyError, match=f"in use by process {other.pid}"):
            attempt()
    finally:
        release.set()
        other.join(120)
    assert other.exitcode == 0


def test_a_second_select_is_refused_while_one_runs(data, tmp_path):
    store = tmp_path / "s"
    _while_another_process_holds_the_store(_slow_select, data, store, lambda: rounds.select_round(
        UnifiedDataset(data), LabelStore(store), RoundOptions("random", seed=2), None))
    kept = LabelStore(store)
    assert [r.strategy for r in kept.rounds] == ["vcd"]  # the first round, whole
    assert not lock_path(store).exists()


def test_select_is_refused_while_annotate_runs(data, tmp_path):
    dataset, store = UnifiedDataset(data), tmp_path / "s"
    rounds.select_round(dataset, LabelStore(store), RoundOptions("random"), None)
    _while_another_process_holds_the_store(_slow_annotate, data, store, lambda: rounds.select_round(
        dataset, LabelStore(store), RoundOptions("random", seed=3), None))
    kept = LabelStore(store)
    assert len(kept.rounds) == 1 and kept.rounds[0].annotated
    assert kept.totals["annotated_voxels"] == 2


def test_cli_writers_name_the_holder(data, tmp_path, run_cli):
    store = tmp_path / "s"
    with exclusive(store):
        result = run_cli("select", "--data", data, "--store", store, "--strategy", "random")
    assert result.exit_code == 2 and f"in use by process {os.getpid()}" in result.stderr
    assert not store.exists()
    cfg = TrainConfig.of("target-only", data, str(tmp_path / "run"), width=0.25, epochs=1,
                      batch_size=1, voxel_size=0.2)
    with exclusive(tmp_path / "run"), pytest.raises(BusyError, match="run: in use by"):
        loop.fit(cfg)
    with exclusive_beside(tmp_path / "o"), pytest.raises(BusyError, match="o: in use by"):
        convert(make_kitti(tmp_path / "src", {"00": 1}), tmp_path / "o", "semantickitti",
                TASKS["syn2kitti"])


def _active(data, out, **kw):
    return TrainConfig.of("al", data, str(out), width=0.25, epochs=2, batch_size=1,
                       voxel_size=0.2, budget=1, per_round=1, rounds_every=1,
                       strategy="entropy", lr=0.05, augment=False, **kw)


def _lines(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _same_runs(data, a, b):
    la, lb = _lines(a), _lines(b)
    assert [m["epoch"] for m in lb] == [m["epoch"] for m in la] == [1, 2]
    assert np.allclose([m["loss"] for m in la], [m["loss"] for m in lb], rtol=1e-5)
    ds = UnifiedDataset(data)
    for scan_id in ds.scan_ids("train"):
        n = ds.load(scan_id).num_points
        assert np.array_equal(LabelStore(a / "labels").load_scan(scan_id, n).queries,
                              LabelStore(b / "labels").load_scan(scan_id, n).queries)


@pytest.fixture(scope="module")
def straight(data, tmp_path_factory):
    run = tmp_path_factory.mktemp("straight") / "run"
    loop.fit(_active(data, run))
    return run


def test_resume_before_the_first_checkpoint_equals_a_fresh_run(data, straight, tmp_path):
    run = tmp_path / "run"

    def stop(step):
        raise KeyboardInterrupt  # after round 1 and the first step: no last.pt yet

    with pytest.raises(KeyboardInterrupt):
        loop.fit(_active(data, run), on_step=stop)
    assert (run / "config.json").exists() and not (run / LAST).exists()
    with pytest.raises(OptionError, match="already holds a run; pass --resume"):
        loop.fit(_active(data, run))
    with pytest.raises(OptionError, match="other options"):
        loop.fit(_active(data, run, seed=5), resume=True)
    loop.fit(_active(data, run), resume=True)
    _same_runs(data, straight, run)


def test_a_kill_between_the_metrics_line_and_last_pt_duplicates_nothing(data, straight,
                                                                         tmp_path, monkeypatch):
    run = tmp_path / "run"
    real_save = loop.save_checkpoint

    def killed_at_last_pt(path, checkpoint):
        if path.name == LAST:
            raise KeyboardInterrupt
        real_save(path, checkpoint)

    monkeypatch.setattr(loop, "save_checkpoint", killed_at_last_pt)
    with pytest.raises(KeyboardInterrupt):
        loop.fit(_active(data, run))
    assert len(_lines(run)) == 1 and not (run / LAST).exists()
    monkeypatch.setattr(loop, "save_checkpoint", real_save)
    loop.fit(_active(data, run), resume=True)
    _same_runs(data, straight, run)


def test_best_pt_and_strict_json_without_labelled_val_points(tmp_path):
    data = small_dataset(tmp_path, 1_000, sequences=("00", "08"))
    labels = data / "sequences/08/labels/000000.label"
    labels.write_bytes(np.zeros(1_000, np.uint32).tobytes())
    cfg = TrainConfig.of("target-only", data, str(tmp_path / "run"), width=0.25, epochs=2,
                      batch_size=1, voxel_size=0.2)
    loop.fit(cfg)
    lines = (tmp_path / "run/metrics.jsonl").read_text().splitlines()
    for line in lines:
        metrics = json.loads(line, parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
        assert metrics["val_miou"] is None and metrics["best_by"] == "loss"
    assert (tmp_path / "run" / BEST).is_file()


def test_an_interrupted_annotation_leaves_no_stale_totals(data, tmp_path, monkeypatch):
    dataset = UnifiedDataset(data)
    clean, cut = LabelStore(tmp_path / "clean"), LabelStore(tmp_path / "cut")
    for store in (clean, cut):
        rounds.select_round(dataset, store, RoundOptions("random", per_round=2), None)
    rounds.annotate_round(dataset, clean, rounds.oracle)
    real_save = LabelStore.save_scan

    def killed_after_one(self, record):
        real_save(self, record)
        raise KeyboardInterrupt

    monkeypatch.setattr(LabelStore, "save_scan", killed_after_one)
    with pytest.raises(KeyboardInterrupt):
        rounds.annotate_round(dataset, cut, rounds.oracle)
    assert LabelStore(cut.root).totals == {}  # unknown, never stale
    monkeypatch.setattr(LabelStore, "save_scan", real_save)
    rounds.annotate_round(dataset, LabelStore(cut.root), rounds.oracle)
    assert LabelStore(cut.root).totals == clean.totals


def test_a_kill_between_the_two_renames_of_overwrite_is_recovered(tmp_path):
    src = make_kitti(tmp_path / "src", {"00": 2})
    out = tmp_path / "out"
    convert(src, out, "semantickitti", TASKS["syn2kitti"])
    shutil.copytree(out, tmp_path / ".out.converting")  # the new dataset, complete
    os.replace(out, tmp_path / ".out.old")  # killed here: no OUT
    convert(src, out, "semantickitti", TASKS["syn2kitti"], overwrite=True)
    assert read_manifest(out).task == "syn2kitti"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "src"]
    os.replace(out, tmp_path / ".out.old")  # killed before the new one was finished
    convert(src, tmp_path / "other", "semantickitti", TASKS["syn2kitti"])
    convert(src, out, "semantickitti", TASKS["syn2kitti"], overwrite=True)
    assert read_manifest(out).task == "syn2kitti" and not (tmp_path / ".out.old").exists()


def test_a_full_disk_names_the_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    path = tmp_path / "eval.json"
    atomic_write_text(path, "old")

    def full(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device", str(src))

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(WriteError) as caught:
        atomic_write_text(path, "new")
    assert str(caught.value) == (f"{path}: cannot write: no space left on device (the disk is "
                                 "full)")
    assert path.read_text() == "old" and sorted(tmp_path.iterdir()) == [path]


def test_a_failed_torch_save_is_a_write_error(tmp_path, monkeypatch):
    from pcal.train import checkpoint

    def failing(obj, f):
        raise RuntimeError("[enforce fail at inline_container.cc] file write failed")

    monkeypatch.setattr(checkpoint.torch, "save", failing)
    with pytest.raises(WriteError, match=r"last\.pt: cannot write the checkpoint"):
        checkpoint.save_checkpoint(tmp_path / "last.pt", {})
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- fuzzing the readers

FUZZ = settings(max_examples=FUZZ_EXAMPLES, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])
_NPZ_HEAD = b"PK\x03\x04"


@FUZZ
@given(body=st.binary(max_size=512), suffix=st.sampled_from([".bin", ".npy", ".ply", ".pcd"]))
def test_point_file_reader_fails_only_with_pcal_errors(tmp_path_factory, body, suffix):
    path = tmp_path_factory.mktemp("fuzz") / f"scan{suffix}"
    path.write_bytes(body)
    try:
        points = read_point_file(path)
    except PcalError:
        return
    assert points.dtype == np.float32 and points.shape[1] == 4 and np.isfinite(points).all()


@FUZZ
@given(text=st.text(max_size=300) | st.binary(max_size=300).map(lambda b: b.decode("latin-1")),
       encoding=st.sampled_from(["utf-8", "latin-1"]))
def test_documents_fail_only_with_pcal_errors(tmp_path_factory, text, encoding):
    root = tmp_path_factory.mktemp("fuzz")
    for write, read in (("pcal.yaml", lambda: read_manifest(root)),
                        ("store.json", lambda: LabelStore(root).index),
                        ("map.yaml", lambda: load_class_map(root / "map.yaml"))):
        (root / write).write_bytes(text.encode(encoding, errors="replace"))
        with contextlib.suppress(PcalError):
            read()


@FUZZ
@given(body=st.binary(max_size=600))
def test_store_records_fail_only_with_pcal_errors(data, tmp_path_factory, body):
    store = LabelStore(tmp_path_factory.mktemp("fuzz") / "s")
    rounds.select_round(UnifiedDataset(data), store, RoundOptions("random"), None)
    store.scan_path("00/000000").write_bytes(_NPZ_HEAD + body)
    with contextlib.suppress(PcalError):
        store.load_scan("00/000000", 1_500)


def test_nan_probabilities_name_the_scan_instead_of_skipping_it(data, tmp_path):
    def diverged(scan):
        probs = _uniform(scan)
        probs[7] = np.nan
        return probs

    with pytest.raises(PcalError, match=r"00/000000: probabilities hold NaN or inf at 1 of 1500"):
        rounds.select_round(UnifiedDataset(data), LabelStore(tmp_path / "s"),
                            RoundOptions("vcd"), diverged)

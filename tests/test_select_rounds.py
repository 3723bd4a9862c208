"""Selection and annotation rounds, the label store, export and import, through API and CLI."""

import json
import shutil

import numpy as np
import open3d as o3d
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pcal.datasets import kitti
from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError
from pcal.select import rounds
from pcal.select.options import RoundOptions, SelectionGrid
from pcal.select.store import LabelStore, voxels_of_queries
from pcal.voxel import voxelize
from tests.helpers import assert_one_line_error


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    """Three small train scans (cropped simulated kitti64 scans) and one val scan."""
    from pcal.sim.simulate import simulate

    root = tmp_path_factory.mktemp("pool")
    simulate(root / "sim", "kitti64", 4, sequences=2)
    for path in sorted((root / "sim").rglob("velodyne/*.bin")):
        points = kitti.read_points(path)
        labels = kitti.read_labels(kitti.find_label(path))
        keep = np.linalg.norm(points[:, :2], axis=1) < 8
        kitti.write_points(path, points[keep])
        kitti.write_labels(kitti.find_label(path), labels[keep])
    kitti.write_scan(root / "sim", "01", 0, *_read(root / "sim", "00", 0))
    convert(root / "sim", root / "u", "semantickitti", TASKS["syn2kitti"])
    return UnifiedDataset(root / "u")


def _read(root, seq, index):
    return (kitti.read_points(kitti.scan_path(root, seq, index)).copy(),
            kitti.read_labels(kitti.label_path(root, seq, index)).copy())


def random_probs(dataset):
    def probs(scan):
        rng = np.random.default_rng(abs(hash(scan.scan_id)) % 1000)
        p = rng.random((scan.num_points, dataset.manifest.num_classes)).astype(np.float32)
        return p / p.sum(1, keepdims=True)

    return probs


def run_rounds(dataset, store, strategy, rounds_, k, probs=None, seed=0):
    for _ in range(rounds_):
        rounds.select_round(dataset, store, RoundOptions(strategy, per_round=k, seed=seed), probs)
        rounds.annotate_round(dataset, store, rounds.oracle)


def test_rounds_spend_exactly_the_budget_and_label_whole_voxels(pool, tmp_path):
    store = LabelStore(tmp_path / "store")
    run_rounds(pool, store, "vcd", 3, 2, probs=random_probs(pool))
    for scan_id in pool.scan_ids("train"):
        scan = pool.load(scan_id)
        record = store.load_scan(scan_id, scan.num_points)
        keys = [tuple(q) for q in record.queries[:, 1:4]]
        assert len(keys) == len(set(keys)) == 6  # 3 rounds x 2, never a voxel twice
        assert sorted(record.queries[:, 0].tolist()) == [1, 1, 2, 2, 3, 3]
        vm = voxelize(scan.points[:, :3], 0.25)
        selected = voxels_of_queries(vm, record.queries)
        in_selected = np.isin(vm.inverse, selected)
        assert np.array_equal(record.labelled, in_selected)  # every point of them, no other
        assert np.array_equal(record.labels[record.labelled], scan.labels[record.labelled])
    totals = store.totals
    assert totals["annotated_voxels"] == 18 and totals["voxels_per_scan"] == 6
    assert totals["open_voxels"] == 0 and all(r.annotated for r in store.rounds)


def test_a_point_cap_labels_only_each_voxels_first_points(pool, tmp_path):
    store = LabelStore(tmp_path / "store")
    rounds.select_round(pool, store, RoundOptions("vcd", per_round=5), random_probs(pool),
                        grid=SelectionGrid(point_cap=8))
    rounds.annotate_round(pool, store, rounds.oracle)
    assert store.point_cap == 8
    capped = 0
    for scan_id in pool.scan_ids("train"):
        scan = pool.load(scan_id)
        record = store.load_scan(scan_id, scan.num_points)
        vm = voxelize(scan.points[:, :3], 0.25)
        for v in voxels_of_queries(vm, record.queries):
            members = np.flatnonzero(vm.inverse == v)
            assert np.array_equal(np.flatnonzero(record.labelled & (vm.inverse == v)),
                                  members[:8])  # exactly M = 8 of a bigger voxel: its first
            capped += len(members) > 8
        assert record.labelled.sum() == np.minimum(vm.counts[voxels_of_queries(
            vm, record.queries)], 8).sum()
    assert capped > 0 and store.totals["labelled_points"] == store.rounds[0].queried_points
    with pytest.raises(OptionError, match="was made with --point-cap 8, not auto"):
        rounds.select_round(pool, store, RoundOptions("random"), None,
                            grid=SelectionGrid(point_cap="auto"))


@settings(max_examples=8, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(k=st.integers(1, 4), n_rounds=st.integers(1, 3), seed=st.integers(0, 9))
def test_budget_is_never_exceeded(pool, tmp_path_factory, k, n_rounds, seed):
    store = LabelStore(tmp_path_factory.mktemp("store") / "s")
    run_rounds(pool, store, "random", n_rounds, k, seed=seed)
    for scan_id in pool.scan_ids("train"):
        record = store.load_scan(scan_id, pool.load(scan_id).num_points)
        assert len(record.queries) <= k * n_rounds
        assert len({tuple(q) for q in record.queries[:, 1:4]}) == len(record.queries)


def test_selection_is_reproducible_and_interrupted_rounds_leave_no_trace(pool, tmp_path):
    a, b = LabelStore(tmp_path / "a"), LabelStore(tmp_path / "b")
    run_rounds(pool, a, "entropy", 1, 1, probs=random_probs(pool))
    run_rounds(pool, b, "entropy", 1, 1, probs=random_probs(pool))

    def crash_after_one():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # round 2 dies after its first scan
        rounds.select_round(pool, b, RoundOptions("random", seed=1), None, on_scan=crash_after_one)
    b = LabelStore(tmp_path / "b")
    assert len(b.rounds) == 1
    rounds.select_round(pool, b, RoundOptions("random", seed=1), None)
    rounds.select_round(pool, a, RoundOptions("random", seed=1), None)
    for scan_id in pool.scan_ids("train"):
        n = pool.load(scan_id).num_points
        assert np.array_equal(a.load_scan(scan_id, n).queries, b.load_scan(scan_id, n).queries)


def test_store_refuses_another_dataset_or_voxel_size(pool, tmp_path):
    store = LabelStore(tmp_path / "s")
    rounds.select_round(pool, store, RoundOptions("random"), None)
    with pytest.raises(OptionError, match=r"voxel size 0\.25, not 0\.5"):
        rounds.select_round(pool, LabelStore(tmp_path / "s"), RoundOptions("random"), None,
                            grid=SelectionGrid(voxel_size=0.5))
    with pytest.raises(OptionError, match="round 1 has open queries"):
        rounds.select_round(pool, LabelStore(tmp_path / "s"), RoundOptions("random"), None)
    other = kitti.write_scan(tmp_path / "n", "00", 0, np.ones((5, 4), np.float32),
                             np.full(5, 10, np.uint32)).parents[3]
    convert(other, tmp_path / "o", "semantickitti", TASKS["syn2kitti"])
    with pytest.raises(OptionError, match="was made for another dataset"):
        LabelStore(tmp_path / "s").check(UnifiedDataset(tmp_path / "o"))


def test_export_then_import_equals_the_oracle(pool, tmp_path, run_cli):
    from pcal.select.export import export_queries

    human, machine = LabelStore(tmp_path / "human"), LabelStore(tmp_path / "machine")
    for store in (human, machine):
        rounds.select_round(pool, store, RoundOptions("random", per_round=2, seed=4), None)
    written = export_queries(pool, human, tmp_path / "queries")
    assert written == 3
    for scan_id in pool.scan_ids("train"):
        doc = json.loads((tmp_path / "queries" / f"{scan_id}.json").read_text())
        scan = pool.load(scan_id)
        assert doc["scan"] == scan_id and len(doc["queries"]) == 2
        answer = np.zeros(scan.num_points, np.uint32)
        for q in doc["queries"]:
            lo, hi = np.array(q["bounds"])
            pts = scan.points[q["point_indices"], :3]
            assert np.all((pts >= lo - 1e-6) & (pts < hi + 1e-6))
            assert q["num_points"] == len(q["point_indices"])
            answer[q["point_indices"]] = scan.labels[q["point_indices"]]
        kitti.write_labels(tmp_path / "answers" / f"{scan_id}.label", answer)
        cloud = o3d.io.read_point_cloud(str(tmp_path / "queries" / f"{scan_id}.ply"))
        red = np.asarray(cloud.colors)[:, 0] > 0.9
        assert len(cloud.points) == scan.num_points
        assert red.sum() == sum(q["num_points"] for q in doc["queries"])
    result = run_cli("annotate", "--data", pool.root, "--store", human.root, "--import",
                     tmp_path / "answers")
    assert result.exit_code == 0, result.output
    rounds.annotate_round(pool, machine, rounds.oracle)
    for scan_id in pool.scan_ids("train"):
        n = pool.load(scan_id).num_points
        h = LabelStore(human.root).load_scan(scan_id, n)
        m = machine.load_scan(scan_id, n)
        assert np.array_equal(h.labels, m.labels) and np.array_equal(h.queries, m.queries)


def test_import_refuses_labels_outside_the_queries(pool, tmp_path, run_cli):
    store = LabelStore(tmp_path / "s")
    rounds.select_round(pool, store, RoundOptions("random"), None)
    scan_id = pool.scan_ids("train")[0]
    scan = pool.load(scan_id)
    kitti.write_labels(tmp_path / "answers" / f"{scan_id}.label", scan.labels.astype(np.uint32))
    assert_one_line_error(run_cli("annotate", "--data", pool.root, "--store", store.root,
                                  "--import", tmp_path / "answers"),
                          scan_id, "labels outside the queried voxels")


def test_select_cli_with_probs_dir_and_store_info(pool, tmp_path, run_cli):
    probs = random_probs(pool)
    for scan_id in pool.scan_ids("train"):
        path = tmp_path / "probs" / f"{scan_id}.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, probs(pool.load(scan_id)))
    store = tmp_path / "s"
    result = run_cli("select", "--data", pool.root, "--store", store, "--strategy", "margin",
                     "--probs", tmp_path / "probs", "--reduce", "mean")
    assert result.exit_code == 0, result.output
    assert "Round 1 (margin (mean)): 3 voxels" in " ".join(result.stdout.split())
    assert run_cli("annotate", "--data", pool.root, "--store", store, "--oracle").exit_code == 0
    info = run_cli("store-info", "--store", store, "--json", tmp_path / "index.json")
    assert info.exit_code == 0 and "margin (mean), eval" in info.stdout and "yes" in info.stdout
    text = " ".join(info.stdout.split())
    assert f"dataset {pool.root} (converted from" in text and "No labelled point yet:" in text
    assert json.loads((tmp_path / "index.json").read_text())["totals"]["scans"] == 3
    with LabelStore(store).locked() as held:  # as a killed annotation leaves it: not counted
        held.begin_annotation()
    recounted = " ".join(run_cli("store-info", "--store", store).stdout.split())
    assert "Totals (counted now: the last annotation stopped before it counted them): 3 " \
        "voxels annotated" in recounted
    shutil.move(pool.root, tmp_path / "moved")
    try:
        gone = " ".join(run_cli("store-info", "--store", store).stdout.split())
    finally:
        shutil.move(tmp_path / "moved", pool.root)
    assert f"Totals: not counted (an annotation stopped before counting them, and the " \
        f"store's dataset {pool.root} is not there to count them now)" in gone


def test_select_cli_errors(pool, tmp_path, run_cli):
    base = ("select", "--data", pool.root, "--store", tmp_path / "s")
    assert_one_line_error(run_cli(*base, "--strategy", "bald"), "--strategy", "unknown strategy")
    assert_one_line_error(run_cli(*base, "--strategy", "vcd"), "needs --checkpoint or --probs")
    (tmp_path / "p" / "00").mkdir(parents=True)
    np.save(tmp_path / "p/00/000000.npy", np.full((3, 19), 1 / 19, np.float32))
    assert_one_line_error(run_cli(*base, "--strategy", "vcd", "--probs", tmp_path / "p"),
                          "probabilities have shape (3, 19)")
    assert_one_line_error(run_cli("store-info", "--store", tmp_path / "nowhere"), "store.json",
                          "not a pcal label store")
    assert_one_line_error(run_cli("annotate", "--data", pool.root, "--store", tmp_path / "s"),
                          "give one of --oracle, --import DIR or --serve")
    for cap in ("0", "most", "-3"):
        assert_one_line_error(run_cli("select", "--data", pool.root, "--store", tmp_path / "c",
                                      "--strategy", "random", "--point-cap", cap),
                              "--point-cap", "must be all, auto or a number")
    assert not (tmp_path / "c").exists()


def test_store_api_commits_marks_and_reloads(pool, tmp_path):
    store = LabelStore(tmp_path / "s")
    rounds.select_round(pool, store, RoundOptions("random", per_round=2), None)
    entry = store.open_round()
    assert entry.round == 1 and entry.queried_voxels == 6 and not entry.annotated
    other = LabelStore(tmp_path / "s")  # another process's view of the same store
    assert other.rounds[0] == entry
    rounds.annotate_round(pool, store, rounds.oracle)
    assert store.open_round() is None and store.totals["annotated_voxels"] == 6
    assert other.rounds[0].annotated is False  # its index was read before the annotation
    assert other.reload().rounds[0].annotated is True
    assert other.totals == store.totals
    index = json.loads(store.index_path.read_text())
    assert list(index) == ["format", "dataset", "voxel_size", "rounding", "point_cap", "rounds",
                           "totals", "data", "run"]
    assert index["data"] == str(pool.root)  # the converted dataset, shown by store-info
    assert index["rounds"][0]["annotated"] is True


def test_open_query_points_are_the_points_of_the_open_voxels(pool, tmp_path):
    store = LabelStore(tmp_path / "s")
    rounds.select_round(pool, store, RoundOptions("random", per_round=2, seed=3), None)
    scan = pool.load(pool.scan_ids("train")[0])
    queries = store.open_query_points(scan)
    assert len(queries) == 2
    voxels = voxelize(scan.points[:, :3], 0.25)
    lo, hi = queries.bounds()
    for q, row in enumerate(queries.rows):
        points = queries.points(q)
        assert len(points) and np.all(voxels.coords[voxels.inverse[points]] == row[1:4])
        xyz = scan.points[points, :3]
        assert np.all((xyz >= lo[q] - 1e-6) & (xyz < hi[q] + 1e-6))
    assert queries.mask.sum() == sum(len(queries.points(q)) for q in range(2))
    rounds.annotate_round(pool, store, rounds.oracle)
    assert len(store.open_query_points(scan)) == 0 and not store.open_query_points(scan).mask.any()
    assert len(store.query_points(scan)) == 2  # annotated queries stay in the record


def test_store_index_with_a_missing_key_is_one_error(pool, tmp_path):
    from pcal.errors import ManifestError

    store = LabelStore(tmp_path / "s")
    rounds.select_round(pool, store, RoundOptions("random"), None)
    index = json.loads(store.index_path.read_text())
    del index["rounds"][0]["strategy"]
    store.index_path.write_text(json.dumps(index))
    with pytest.raises(ManifestError, match=r"invalid label store round: missing key .strategy."):
        LabelStore(tmp_path / "s").open_round()


def test_truncated_selection_grid_is_recorded_and_kept(pool, tmp_path):
    store = LabelStore(tmp_path / "s")
    rounds.select_round(pool, store, RoundOptions("random", per_round=2), None,
                        grid=SelectionGrid(rounding="trunc"))
    assert LabelStore(store.root).rounding == "trunc"
    scan = pool.load(pool.scan_ids("train")[0])
    queries = store.query_points(scan)
    keys = np.trunc(scan.points[:, :3].astype(np.float64) / 0.25).astype(np.int64)
    for q, row in enumerate(queries.rows):
        assert np.array_equal(np.flatnonzero((keys == row[1:4]).all(axis=1)), queries.points(q))
    rounds.annotate_round(pool, store, rounds.oracle)
    with pytest.raises(OptionError, match="made with --select-rounding trunc, not floor"):
        rounds.select_round(pool, LabelStore(store.root), RoundOptions("random"), None)
    with pytest.raises(OptionError, match="unknown rounding 'round'"):
        rounds.select_round(pool, LabelStore(store.root), RoundOptions("random"), None,
                            grid=SelectionGrid(rounding="round"))


def test_a_failed_first_round_leaves_no_store(pool, tmp_path, run_cli):
    store = tmp_path / "s"
    (tmp_path / "p").mkdir()  # no probabilities in it
    assert_one_line_error(run_cli("select", "--data", pool.root, "--store", store,
                                  "--strategy", "vcd", "--probs", tmp_path / "p"),
                          "no such probabilities file")
    assert not store.exists() and not (tmp_path / ".s.lock").exists()

"""A person's labelling session (the page's model): edits, saves, undo, pre-fill, and the
page's geometry (colours, camera, brush and rectangle picks)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError
from pcal.select import rounds
from pcal.select.labelling import UNLABELLED, LabellingSession
from pcal.select.options import RoundOptions
from pcal.select.store import LabelStore
from pcal.serve import view
from tests.helpers import REPO, assert_one_line_error


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    """The kitti64 sample converted (one train scan)."""
    root = tmp_path_factory.mktemp("sample")
    convert(REPO / "data_samples" / "kitti64", root / "u", "semantickitti", TASKS["syn2kitti"],
            side="target")
    return UnifiedDataset(root / "u")


@pytest.fixture
def store(sample, tmp_path):
    """A store with one open round of 5 random voxels per scan."""
    store = LabelStore(tmp_path / "labels")
    rounds.select_round(sample, store, RoundOptions("random", per_round=5), None)
    return store


def stored_labels(sample, store, scan_id):
    return store.reload().load_scan(scan_id, sample.load(scan_id).num_points)


def test_a_class_key_labels_the_whole_voxel_and_saves_it_at_once(sample, store):
    session = LabellingSession(sample, store)
    scan_id = session.scan_ids[0]
    query = session.work(scan_id).voxels[0]
    assert np.all(query.labels == UNLABELLED) and not query.saved
    session.label(scan_id, 0, 3, save=True)
    record = stored_labels(sample, store, scan_id)
    assert np.array_equal(np.flatnonzero(record.labelled), np.sort(query.points))
    assert np.all(record.labels[query.points] == 3)
    assert record.queries[:, 4].sum() == 1  # the one query answered
    assert store.totals == {}  # unknown while labelling goes on
    assert session.progress.total_saved == 1 and not session.done


def test_a_mixed_voxel_is_saved_only_once_every_point_has_a_label(sample, store):
    session = LabellingSession(sample, store)
    scan_id = session.scan_ids[0]
    n = len(session.work(scan_id).voxels[1].points)
    some = np.arange(n) < n // 2
    session.label(scan_id, 1, 5, points=some)
    with pytest.raises(OptionError, match="have no label yet"):
        session.save(scan_id, 1)
    assert stored_labels(sample, store, scan_id).labelled.sum() == 0  # nothing written
    session.label(scan_id, 1, 2, points=~some)
    session.save(scan_id, 1)
    query = session.work(scan_id).voxels[1]
    labels = stored_labels(sample, store, scan_id).labels[query.points]
    assert np.array_equal(labels, np.where(some, 5, 2))


def test_labelling_every_voxel_annotates_the_round_and_counts_the_totals(sample, store):
    session = LabellingSession(sample, store)
    for scan_id in session.scan_ids:
        for v in range(len(session.work(scan_id).voxels)):
            session.label(scan_id, v, 1 + v, save=True)
    assert session.done
    store.reload()
    assert store.open_round() is None and store.rounds[-1].annotated
    assert store.totals["open_voxels"] == 0 and store.totals["annotated_voxels"] == 5
    with pytest.raises(OptionError, match="no open queries"):
        LabellingSession(sample, store)
    # the next round can be selected: the store is as --oracle would leave it
    rounds.select_round(sample, store, RoundOptions("random", per_round=2), None)


def test_undo_takes_back_a_save_and_reopens_the_round(sample, store):
    session = LabellingSession(sample, store)
    scan_id = session.scan_ids[0]
    voxels = session.work(scan_id).voxels
    for v in range(len(voxels)):
        session.label(scan_id, v, 4, save=True)
    assert store.reload().open_round() is None
    assert session.undo() == (scan_id, len(voxels) - 1)
    record = stored_labels(sample, store, scan_id)
    assert record.queries[:, 4].sum() == len(voxels) - 1
    assert not record.labelled[voxels[-1].points].any()
    assert np.all(voxels[-1].labels == UNLABELLED) and not voxels[-1].saved
    assert store.open_round() is not None  # the round is open again
    assert session.undo() == (scan_id, len(voxels) - 2)
    assert session.progress.total_saved == len(voxels) - 2
    while session.undo() is not None:
        pass
    assert stored_labels(sample, store, scan_id).labelled.sum() == 0


def test_a_new_session_shows_what_an_earlier_one_saved(sample, store):
    first = LabellingSession(sample, store)
    scan_id = first.scan_ids[0]
    first.label(scan_id, 2, 7, save=True)
    first.close()  # as the server does when it stops
    assert store.reload().totals["annotated_voxels"] == 1
    again = LabellingSession(sample, store)
    assert again.progress.saved[scan_id] == 1
    query = again.work(scan_id).voxels[2]
    assert query.saved and np.all(query.labels == 7)


def test_predictions_pre_fill_each_open_voxel(sample, store):
    def predict(scan):
        return np.full(scan.num_points, 9, np.int64)

    session = LabellingSession(sample, store, predict)
    scan_id = session.scan_ids[0]
    assert all(np.all(q.labels == 9) for q in session.work(scan_id).voxels)
    session.save(scan_id, 0)  # accepting the prediction is one key
    query = session.work(scan_id).voxels[0]
    assert np.all(stored_labels(sample, store, scan_id).labels[query.points] == 9)


def test_a_class_outside_the_task_is_refused(sample, store):
    session = LabellingSession(sample, store)
    with pytest.raises(OptionError, match="not a class of the task"):
        session.label(session.scan_ids[0], 0, 20, save=True)
    with pytest.raises(OptionError, match="not a class of the task"):
        session.label(session.scan_ids[0], 0, -1, save=True)


def test_a_store_without_an_open_round_is_refused(sample, tmp_path):
    store = LabelStore(tmp_path / "labels")
    rounds.select_round(sample, store, RoundOptions("random", per_round=1), None)
    rounds.annotate_round(sample, store, rounds.oracle)
    with pytest.raises(OptionError, match="no open queries"):
        LabellingSession(sample, store)


def test_box_edges_are_the_twelve_unit_edges():
    edges = view.box_edges(np.array([1.0, 2.0, 3.0]), np.array([1.25, 2.25, 3.25]))
    lengths = np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1)
    assert np.allclose(lengths, 0.25)
    assert len({tuple(sorted(map(tuple, e.round(3)))) for e in edges}) == 12


def test_class_colours_keep_unlabelled_and_ignored_apart():
    colors = [[10, 20, 30], [40, 50, 60]]
    rgb = view.class_rgb(np.array([1, 2, 0, UNLABELLED]), colors)
    assert rgb.tolist() == [[10, 20, 30], [40, 50, 60], [128, 128, 128],
                            list(view.UNLABELLED_RGB)]


def test_the_camera_frames_the_voxel_from_the_sensors_side():
    center = np.array([10.0, 0.0, -1.0])
    position, look_at = view.camera_pose(center, 2.0)
    assert np.array_equal(look_at, center)
    assert position[0] < center[0] and position[2] > center[2]  # between sensor and voxel, above
    assert not view.in_box(position[None], center, 2.0)[0]  # outside the neighbourhood box


@pytest.mark.parametrize("kind", ["free", "top", "side"])
def test_each_view_looks_at_the_voxel_from_outside_its_box(kind):
    center = np.array([3.0, 4.0, 0.5])
    position, look_at = view.view_pose(center, kind, 3.0)
    assert np.array_equal(look_at, center) and not view.in_box(position[None], center, 3.0)[0]
    direction = (center - position) / np.linalg.norm(center - position)
    if kind == "top":
        assert direction[2] < -0.99  # straight down
    if kind == "side":
        assert abs(direction[2]) < 1e-9 and abs(direction @ [0.6, 0.8, 0]) < 1e-9  # across


def test_the_box_and_its_height_slice_pick_the_neighbourhood():
    xyz = np.array([[0, 0, 0], [0.9, -0.9, 0.9], [1.1, 0, 0], [0, 0, -0.5], [0, 0, 0.5]])
    assert view.in_box(xyz, np.zeros(3), 2.0).tolist() == [True, True, False, True, True]
    assert view.in_box(xyz, np.zeros(3), 2.0, (-0.2, 0.6)).tolist() == \
        [True, False, False, False, True]


def looking_along_x(position=(0.0, 0.0, 0.0)):
    """A camera at ``position`` looking along +x, with +z up (OpenCV axes: y down)."""
    rotation = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # columns: x, y, z axes
    w = np.sqrt(1 + np.trace(rotation)) / 2
    wxyz = np.array([w, (rotation[2, 1] - rotation[1, 2]) / (4 * w),
                     (rotation[0, 2] - rotation[2, 0]) / (4 * w),
                     (rotation[1, 0] - rotation[0, 1]) / (4 * w)])
    return view.Camera(np.array(position, float), wxyz, fov=np.pi / 2, aspect=2.0)


def test_points_project_where_a_pinhole_camera_puts_them():
    camera = looking_along_x()
    screen, ahead = camera.screen(np.array([[5.0, 0, 0], [5, 0, 5], [5, -10, 0], [-5, 0, 0]]))
    assert np.allclose(screen[0], [0.5, 0.5])
    assert np.allclose(screen[1], [0.5, 0.0])  # up: top edge (fov 90 degrees)
    assert np.allclose(screen[2], [1.0, 0.5])  # right (-y): right edge (aspect 2)
    assert ahead.tolist() == [True, True, True, False]


def test_a_camera_looking_at_a_point_matches_the_browsers_axes():
    camera = view.Camera.looking_at((0, 0, 0), (5, 0, 0), fov=np.pi / 2, aspect=2.0)
    assert np.allclose(camera.rotation(), looking_along_x().rotation())


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1))
def test_a_cameras_orientation_survives_the_round_trip_through_its_matrix(q):
    camera = view.Camera(np.zeros(3), np.array(q) / np.linalg.norm(q), 1.0, 1.0)
    again = view.Camera(np.zeros(3), view.wxyz_of(camera.rotation()), 1.0, 1.0)
    assert np.allclose(again.rotation(), camera.rotation(), atol=1e-9)


def test_a_rectangle_picks_the_points_it_covers_on_screen():
    camera = looking_along_x()
    xyz = np.array([[5.0, 1, 0], [5, -1, 0], [-5, 1, 0]])
    left = view.in_rectangle(camera, xyz, (0.0, 0.0), (0.5, 1.0))
    assert left.tolist() == [True, False, False]  # the point behind the camera is not picked


@settings(max_examples=50, deadline=None)
@given(st.floats(0.01, 1.0), st.integers(0, 1000))
def test_the_brush_picks_exactly_the_points_within_its_radius(radius, seed):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-2, 2, (200, 3)) + np.array([5.0, 0, 0])
    origin, direction = np.zeros(3), np.array([2.0, 0, 0])
    picked = view.near_ray(xyz, origin, direction, radius)
    distance = np.linalg.norm(xyz[:, 1:], axis=1)
    assert np.array_equal(picked, distance <= radius)


@pytest.mark.parametrize("options, fragment", [
    (["--serve", "--oracle"], "give one of --oracle, --import DIR or --serve"),
    (["--oracle", "--checkpoint", "x.pt"], "give it with --serve"),
    (["--serve", "--port", "70000"], "--port: must be 1 to 65535, got 70000"),
    (["--serve", "--host", "999.1.1.1"], "--host: cannot listen on 999.1.1.1"),
])
def test_annotate_serve_refuses_bad_options_in_one_line(sample, store, run_cli, options,
                                                        fragment):
    result = run_cli("annotate", "--data", sample.root, "--store", store.root, *options)
    assert_one_line_error(result, fragment)


def test_annotate_serve_refuses_a_store_without_open_queries(sample, store, run_cli):
    rounds.annotate_round(sample, store, rounds.oracle)
    result = run_cli("annotate", "--data", sample.root, "--store", store.root, "--serve")
    assert_one_line_error(result, "has no open queries to label")

"""``pcal annotate --serve`` in a real browser: Debian's Chromium, headless, driven by
Playwright. Skips, saying why, where either is missing (``make install`` installs both where
it runs as root)."""

from __future__ import annotations

import re
import shutil
import signal

import numpy as np
import pytest

from pcal.datasets import kitti
from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from pcal.select import rounds
from pcal.select.options import RoundOptions
from pcal.select.store import LabelStore
from pcal.serve import view
from tests.browser import (
    CHROMIUM,
    VIEWPORT,
    chromium,
    class_keys,
    dismiss_notifications,
    drag_rectangle,
    free_port,
    open_page,
    start_server,
    stop_server,
    wait_for_text,
)
from tests.helpers import REPO

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None:
        pytest.skip("no Chromium installed (Debian: apt-get install chromium; or set "
                    "PCAL_CHROMIUM)")
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    with chromium() as browser:
        yield browser


@pytest.fixture(autouse=True)
def close_pages(browser):
    """Close each test's pages after it (an open page keeps drawing, in software here)."""
    yield
    for context in browser.contexts:
        context.close()


@pytest.fixture
def sample(tmp_path):
    """The kitti64 sample converted, with a label store of one open round (5 voxels)."""
    convert(REPO / "data_samples" / "kitti64", tmp_path / "u", "semantickitti",
            TASKS["syn2kitti"], side="target")
    dataset = UnifiedDataset(tmp_path / "u")
    store = LabelStore(tmp_path / "labels")
    rounds.select_round(dataset, store, RoundOptions("random", per_round=5), None)
    return dataset, store


def record_of(dataset, store):
    scan_id = dataset.scan_ids("train")[0]
    return store.reload().load_scan(scan_id, dataset.load(scan_id).num_points)


def query_points(dataset, store):
    """The points of each query of the open round, in query order."""
    scan = dataset.load(dataset.scan_ids("train")[0])
    queries = store.reload().query_points(scan)
    return [queries.points(q) for q in range(len(queries))]


def test_keyboard_rectangle_and_brush_labels_reach_the_store_and_survive_a_reload(browser,
                                                                                 sample):
    dataset, store = sample
    key = class_keys(dataset)  # the page's key of each class id
    server, address = start_server(dataset.root, store.root)
    try:
        page, other_tab = open_page(browser, address), open_page(browser, address)
        wait_for_text(page, r"voxel 1 of 5 \(open\)")
        page.keyboard.press(key[3])  # all points of voxel 1: motorcycle, saved
        wait_for_text(page, "1 of 5 voxels saved")
        wait_for_text(other_tab, "1 of 5 voxels saved")  # every tab sees it
        points = query_points(dataset, store)
        record = record_of(dataset, store)
        assert np.all(record.labels[points[0]] == 3) and record.queries[0, 4] == 1

        wait_for_text(page, r"voxel 2 of 5 \(open\)")  # moved on by itself
        page.wait_for_timeout(1000)  # the camera's flight to it
        width, height = VIEWPORT["width"], VIEWPORT["height"]
        drag_rectangle(page, (5, 5), (width // 2, height - 5))  # the left half of the view
        selected = int(re.search(r"Selected: (\d+)", wait_for_text(page, r"Selected: [1-9]"))[1])
        total = len(points[1])
        assert 0 < selected < total, "the rectangle should cover part of the voxel"
        page.keyboard.press(key[5])  # the selection: other-vehicle
        page.keyboard.press("i")  # the other points
        wait_for_text(page, f"Selected: {total - selected} points")
        page.keyboard.press(key[2])  # bicycle
        page.keyboard.press("Enter")
        wait_for_text(page, "2 of 5 voxels saved")

        wait_for_text(page, r"voxel 3 of 5 \(open\)")
        page.wait_for_timeout(1000)
        page.keyboard.down("Shift")  # the brush, at the voxel's centre (the view's centre)
        page.mouse.click(width // 2, height // 2)
        page.keyboard.up("Shift")
        brushed = int(re.search(r"Selected: (\d+)", wait_for_text(page, r"Selected: [1-9]"))[1])
        assert 0 < brushed < len(points[2]), "the brush should cover part of the voxel"
        for press in (key[4], "i", key[6], "Enter"):  # truck, the others person
            page.keyboard.press(press)
        wait_for_text(page, "3 of 5 voxels saved")

        page.reload()
        page.get_by_text("voxels saved").wait_for(timeout=60_000)
        page.mouse.click(width // 3, height // 2)
        wait_for_text(page, "3 of 5 voxels saved")
        wait_for_text(page, r"voxel 4 of 5 \(open\)")
        page.keyboard.press("ArrowLeft")
        wait_for_text(page, fr"truck {brushed}, person {len(points[2]) - brushed}")
        page.keyboard.press("ArrowLeft")
        wait_for_text(page, fr"bicycle {total - selected}, other-vehicle {selected}")
        page.keyboard.press("ArrowLeft")
        wait_for_text(page, fr"motorcycle {len(points[0])}$")
    finally:
        output = stop_server(server)
    assert server.returncode == 0, output
    assert "Saved 3 of 5 voxels" in output
    record = record_of(dataset, store)
    assert np.array_equal(np.flatnonzero(record.labelled), np.sort(np.concatenate(points[:3])))
    assert np.all(record.labels[points[0]] == 3)
    assert sorted(np.bincount(record.labels[points[1]], minlength=6)[[2, 5]]) == \
        sorted([total - selected, selected])
    assert (record.labels[points[1]] == 5).sum() == selected
    assert (record.labels[points[2]] == 4).sum() == brushed
    assert (record.labels[points[2]] == 6).sum() == len(points[2]) - brushed
    assert record.queries[:, 4].tolist() == [1, 1, 1, 0, 0]
    assert store.totals["annotated_voxels"] == 3  # counted again when the server stopped


def test_a_killed_server_leaves_the_store_intact(browser, sample, run_cli):
    dataset, store = sample
    key = class_keys(dataset)  # the page's key of each class id
    server, address = start_server(dataset.root, store.root)
    try:
        page = open_page(browser, address)
        page.keyboard.press(key[3])
        wait_for_text(page, "1 of 5 voxels saved")
        second = run_cli("annotate", "--data", dataset.root, "--store", store.root, "--serve")
        assert second.exit_code == 2 and "in use by process" in second.stderr  # one writer
        page.keyboard.press(key[4])
        page.keyboard.press(key[6])  # and killed while these are on their way
    finally:
        stop_server(server, signal.SIGKILL)
    points = query_points(dataset, store)
    record = record_of(dataset, store)  # reads and checks: not torn
    assert np.all(record.labels[points[0]] == 3)
    for q in (1, 2):  # each voxel written whole or not at all
        labelled = record.labelled[points[q]]
        assert labelled.all() == bool(record.queries[q, 4]) and labelled.all() == labelled.any()
    assert run_cli("store-info", "--store", store.root).exit_code == 0
    finished = run_cli("annotate", "--data", dataset.root, "--store", store.root, "--oracle")
    assert finished.exit_code == 0, finished.stderr
    assert store.reload().totals["annotated_voxels"] == 5 and store.open_round() is None
    assert np.all(record_of(dataset, store).labels[points[0]] == 3)  # the person's label kept


@pytest.fixture
def two_scans(tmp_path):
    """The kitti64 sample with a second scan (its first, again), converted, with a label
    store of one open round (2 voxels a scan)."""
    native = tmp_path / "native"
    shutil.copytree(REPO / "data_samples" / "kitti64", native)
    sample = native / "sequences" / "00"
    kitti.write_scan(native, "00", 1, kitti.read_points(sample / "velodyne" / "000000.bin"),
                     kitti.read_labels(sample / "labels" / "000000.label"))
    convert(native, tmp_path / "u", "semantickitti", TASKS["syn2kitti"], side="target")
    dataset = UnifiedDataset(tmp_path / "u")
    store = LabelStore(tmp_path / "labels")
    rounds.select_round(dataset, store, RoundOptions("random", per_round=2), None)
    return dataset, store


def test_the_page_moves_through_the_scans_and_annotates_the_round(browser, two_scans):
    dataset, store = two_scans
    key = class_keys(dataset)  # the page's key of each class id
    server, address = start_server(dataset.root, store.root)
    try:
        page = open_page(browser, address)
        wait_for_text(page, r"Scan 00/000000 · voxel 1 of 2 \(open\)")
        page.keyboard.press(key[1])
        wait_for_text(page, r"Scan 00/000000 · voxel 2 of 2 \(open\)")
        page.keyboard.press(key[1])  # the scan's last voxel: on to the next scan's first
        wait_for_text(page, r"Scan 00/000001 · voxel 1 of 2 \(open\)")
        wait_for_text(page, "2 of 4 voxels saved")
        page.get_by_text("00/000000 (2/2)").first.wait_for(state="attached")  # the scan list
        page.keyboard.press("PageUp")
        wait_for_text(page, r"Scan 00/000000 · voxel 1 of 2 \(saved\)")
        page.keyboard.press("PageDown")
        wait_for_text(page, r"Scan 00/000001 · voxel 1 of 2 \(open\)")
        page.keyboard.press(key[2])
        page.keyboard.press(key[2])
        wait_for_text(page, "4 of 4 voxels saved")
        wait_for_text(page, "Round 1 is labelled")
        assert store.reload().open_round() is None  # annotated while the page is still open
        assert store.totals["annotated_voxels"] == 4
    finally:
        output = stop_server(server, signal.SIGTERM)  # `kill PID` ends it as Ctrl-C does
    assert server.returncode == 0, output
    for scan_id, class_id in (("00/000000", 1), ("00/000001", 2)):
        record = store.load_scan(scan_id, dataset.load(scan_id).num_points)
        assert set(record.labels[record.labelled].tolist()) == {class_id}


def test_relabelling_a_saved_voxel_saves_it_again_in_one_undo_step(browser, sample):
    dataset, store = sample
    key = class_keys(dataset)  # the page's key of each class id
    server, address = start_server(dataset.root, store.root)
    try:
        page = open_page(browser, address)
        wait_for_text(page, r"voxel 1 of 5 \(open\)")
        page.keyboard.press(key[3])  # motorcycle, saved; on to voxel 2
        wait_for_text(page, r"voxel 2 of 5 \(open\)")
        page.keyboard.press("ArrowLeft")
        wait_for_text(page, r"voxel 1 of 5 \(saved\)")
        page.keyboard.press("i")  # every point selected
        page.keyboard.press(key[8])  # fence, on the selection of a saved voxel
        wait_for_text(page, r"\(saved again\)")
        points = query_points(dataset, store)
        assert np.all(record_of(dataset, store).labels[points[0]] == 8)
        page.keyboard.press("z")  # one step back: motorcycle again, still saved
        wait_for_text(page, fr"motorcycle {len(points[0])}$")
        assert np.all(record_of(dataset, store).labels[points[0]] == 3)
        page.keyboard.press("i")
        page.keyboard.press(key[8])
        wait_for_text(page, r"\(saved again\)")
    finally:
        output = stop_server(server)
    assert server.returncode == 0, output
    record = record_of(dataset, store)  # after the restart of nothing: what the page said
    assert np.all(record.labels[points[0]] == 8) and record.queries[0, 4] == 1


def test_two_tabs_on_one_voxel_never_overwrite_each_other_unawares(browser, sample):
    dataset, store = sample
    key = class_keys(dataset)  # the page's key of each class id
    server, address = start_server(dataset.root, store.root)
    try:
        first, second = open_page(browser, address), open_page(browser, address)
        for tab in (first, second):
            wait_for_text(tab, r"voxel 1 of 5 \(open\)")
        first.bring_to_front()
        first.keyboard.press("i")
        first.keyboard.press(key[4])  # truck on every point, not saved yet
        wait_for_text(first, r"Labels: truck")
        second.bring_to_front()
        second.keyboard.press(key[6])  # drawn before the first tab's edit: refused
        wait_for_text(second, "was changed in another tab")
        wait_for_text(second, r"Labels: truck")  # the current labels shown
        assert record_of(dataset, store).queries[0, 4] == 0
        second.keyboard.press(key[6])  # now on what it shows: person, saved
        wait_for_text(second, "1 of 5 voxels saved")
        first.bring_to_front()
        first.keyboard.press("z")  # its edit was overtaken: its undo is refused, said so
        wait_for_text(first, "changed in another tab after your edit")
        points = query_points(dataset, store)
        assert np.all(record_of(dataset, store).labels[points[0]] == 6)
    finally:
        stop_server(server)


def test_a_page_without_the_token_or_from_another_origin_is_refused(browser, sample):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    dataset, store = sample
    server, address = start_server(dataset.root, store.root)
    try:
        base = address.split("?")[0]
        socket_url = address.split("websocket=")[1]
        page = browser.new_page(viewport=VIEWPORT)
        page.goto(base)  # the page without its token: no labelling GUI
        page.wait_for_timeout(5_000)
        assert page.get_by_text("voxels saved").count() == 0
        for url, origin in ((socket_url, "http://evil.example"),
                            (base.replace("http", "ws") + "token=wrong", None)):
            try:
                with connect(url, origin=origin, subprotocols=["viser-v1.1.1"],
                             open_timeout=10) as ws:
                    ws.recv(timeout=10)
                    ws.recv(timeout=10)
                    raise AssertionError("the connection stayed open")
            except InvalidStatus as refused:  # refused at the handshake: also fine
                assert refused.response.status_code >= 400
            except Exception as closed:  # closed by the server
                assert "1008" in str(closed) or "refused" in str(closed), closed
        assert store.reload().open_round() is not None
        assert record_of(dataset, store).queries[:, 4].sum() == 0
    finally:
        output = stop_server(server)
    assert "Refused a connection: no valid token" in output
    assert "Refused a connection: a page of another origin (http://evil.example)" in output


def test_a_forged_scan_id_from_the_tab_is_refused_in_the_page(browser, two_scans):
    """The tab rewrites its choice of scan 00/000001 into a path on its way to the server (as
    a hand-made client could send it): the page's messages to its websocket worker are
    forged."""
    dataset, store = two_scans
    key = class_keys(dataset)  # the page's key of each class id
    server, address = start_server(dataset.root, store.root)
    try:
        context = browser.new_context(viewport=VIEWPORT)
        context.add_init_script(FORGE_SCAN % ("00/000001 (0/2)", "../../etc/passwd (0/2)"))
        page = context.new_page()
        page.goto(address)
        wait_for_text(page, r"Scan 00/000000 · voxel 1 of 2 \(open\)")
        page.locator('input[role="combobox"][value="00/000000 (0/2)"]').click()
        page.get_by_role("option", name="00/000001 (0/2)").click()
        wait_for_text(page, r"Not done: '\.\./\.\./etc/passwd \(0/2\)' is not a scan of "
                            "round 1")
        assert page.evaluate("() => window.forged") == 1
        wait_for_text(page, r"Scan 00/000000 · voxel 1 of 2 \(open\)")  # where it was
        page.mouse.click(VIEWPORT["width"] // 3, VIEWPORT["height"] // 2)
        page.keyboard.press(key[1])  # and not stuck: the next key labels and saves
        wait_for_text(page, "1 of 4 voxels saved")
    finally:
        output = stop_server(server)
    assert "Traceback" not in output


#: A page script that replaces one string by another in every message the page posts to a
#: worker (viser's websocket runs in one).
FORGE_SCAN = """
window.forged = 0;
const forge = (x) => {
  if (x === %r) { window.forged += 1; return %r; }
  if (Array.isArray(x)) return x.map(forge);
  if (x && typeof x === "object" && Object.getPrototypeOf(x) === Object.prototype)
    return Object.fromEntries(Object.entries(x).map(([k, v]) => [k, forge(v)]));
  return x;
};
const post = Worker.prototype.postMessage;
Worker.prototype.postMessage = function (data, ...rest) {
  return post.call(this, forge(data), ...rest);
};
"""


def _screen(page) -> np.ndarray:
    """The page's pixels (H, W, 3), the panel's columns left out."""
    from io import BytesIO

    from PIL import Image

    image = np.asarray(Image.open(BytesIO(page.screenshot())).convert("RGB"))
    return image[:, : image.shape[1] * 2 // 3]


def _lit(image: np.ndarray, background: np.ndarray) -> int:
    """How many pixels differ from the background."""
    return int(np.any(np.abs(image.astype(int) - background) > 12, axis=2).sum())


def test_the_focus_view_the_halo_subtracting_the_palette_and_a_key_map(browser, sample,
                                                                      tmp_path):
    dataset, store = sample
    names = dataset.manifest.class_names
    (tmp_path / "keys.yaml").write_text(f"q: {names[0]}\n1: {names[5]}\n")
    server, address = start_server(dataset.root, store.root, "--keys", tmp_path / "keys.yaml")
    try:
        page = open_page(browser, address)
        wait_for_text(page, r"voxel 1 of 5 \(open\)")
        dismiss_notifications(page)
        page.wait_for_timeout(1500)  # the camera's flight
        image = _screen(page)
        colours, counts = np.unique(image.reshape(-1, 3), axis=0, return_counts=True)
        background = colours[counts.argmax()]
        assert np.abs(background.astype(int) - view.BACKGROUND_RGB).max() <= 3
        swatches = page.locator(".pcal-swatch").evaluate_all(
            "cells => cells.map(c => getComputedStyle(c).backgroundColor)")
        assert len(swatches) == len(names) + 1  # every class and ignored
        for css in swatches:
            rgb = [int(x) for x in re.findall(r"\d+", css)[:3]]
            assert view.contrast(rgb, background) >= view.MIN_CONTRAST, css

        faded = _lit(image, background)
        page.keyboard.press("h")  # the scan outside the box hidden
        wait_for_text(page, "the rest hidden")
        page.wait_for_timeout(1000)
        hidden = _lit(_screen(page), background)
        assert hidden < 0.8 * faded, (hidden, faded)
        page.keyboard.press("t")  # from above: the box's square outline about the voxel
        wait_for_text(page, "View: top")
        page.wait_for_timeout(1500)
        assert _lit(_screen(page), background) != hidden

        page.keyboard.press("f")
        wait_for_text(page, "View: free")
        page.wait_for_timeout(1500)
        width, height = VIEWPORT["width"], VIEWPORT["height"]
        drag_rectangle(page, (5, 5), (width - 5, height - 5))  # every point of the voxel
        total = len(query_points(dataset, store)[0])
        wait_for_text(page, f"Selected: {total} points")
        page.wait_for_timeout(500)
        shown = _screen(page)
        cyan = np.all(np.abs(shown.astype(int) - view.SELECTED_RGB) < 40, axis=2).sum()
        white = np.all(shown > 235, axis=2).sum()  # the unlabelled points keep their colour
        assert cyan > 20 and white > 20, (cyan, white)
        drag_rectangle(page, (5, 5), (width // 2, height - 5), modifier="Control")
        left = total - int(re.search(r"Selected: (\d+)",
                                     wait_for_text(page, r"Selected: \d+ points"))[1])
        assert 0 < left < total, "Ctrl + drag should take the left half out"

        assert "Q" in page.locator(".pcal-class[data-class='1']").inner_text()
        page.keyboard.press("Escape")
        page.keyboard.press("q")  # the key map's key of class 1: the voxel, saved
        wait_for_text(page, "1 of 5 voxels saved")
        assert np.all(record_of(dataset, store).labels[query_points(dataset, store)[0]] == 1)
    finally:
        stop_server(server)


def test_a_restarted_server_takes_the_open_tab_back_and_nothing_is_lost(browser, sample):
    """Killed (and its temporary files left behind), the server is started again on its port:
    the tab says in large type that it is cut off and holds its keys back meanwhile, then
    goes on with the store's token, and the voxels saved before and after are all there."""
    dataset, store = sample
    key = class_keys(dataset)
    port = free_port()
    server, address = start_server(dataset.root, store.root, port=port)
    try:
        page = open_page(browser, address)
        page.keyboard.press(key[1])
        wait_for_text(page, "1 of 5 voxels saved")
    finally:
        stop_server(server, signal.SIGKILL)
    leftover = store.root / "scans" / ".000000.npz.k1ll3d00.tmp.npz"
    leftover.parent.mkdir(parents=True, exist_ok=True)
    leftover.write_bytes(b"half a write")
    veil = page.locator("#pcal-offline")
    veil.wait_for(state="visible", timeout=30_000)
    assert "keys are not sent" in veil.inner_text()
    assert veil.evaluate("v => parseFloat(getComputedStyle(v).fontSize)") >= 32
    page.keyboard.press(key[2])  # held back: no server to take it
    again, address_again = start_server(dataset.root, store.root, port=port)
    try:
        assert address_again == address  # the store kept the token
        veil.wait_for(state="hidden", timeout=60_000)
        wait_for_text(page, r"voxel 2 of 5 \(open\)")
        assert not leftover.exists()  # swept at the start, under the store's lock
        page.mouse.click(VIEWPORT["width"] // 3, VIEWPORT["height"] // 2)
        page.keyboard.press(key[3])
        wait_for_text(page, "2 of 5 voxels saved")
    finally:
        output = stop_server(again)
    assert again.returncode == 0, output
    points = query_points(dataset, store)
    record = record_of(dataset, store)
    assert np.all(record.labels[points[0]] == 1) and np.all(record.labels[points[1]] == 3)
    assert record.queries[:, 4].tolist() == [1, 1, 0, 0, 0]


def _drag_path(page, path: list[tuple[int, int]], modifier: str = "Shift") -> None:
    """``modifier`` + drag along ``path`` (pixels), the pointer moving in a few steps (each
    costs a frame of software rendering)."""
    page.keyboard.down(modifier)
    page.mouse.move(*path[0])
    page.mouse.down()
    for point in path[1:]:
        page.mouse.move(*point, steps=4)
    page.mouse.up()
    page.keyboard.up(modifier)


def _selected(page) -> int:
    page.wait_for_timeout(800)  # the drag's last update on its way
    return int(re.search(r"Selected: (\d+)", wait_for_text(page, r"Selected: \d+ points"))[1])


def test_brush_strokes_and_a_lasso_select_and_subtract_while_dragging(browser, sample):
    dataset, store = sample
    key = class_keys(dataset)
    server, address = start_server(dataset.root, store.root)
    try:
        page = open_page(browser, address)
        wait_for_text(page, r"voxel 1 of 5 \(open\)")
        dismiss_notifications(page)
        page.wait_for_timeout(1500)  # the camera's flight
        total = len(query_points(dataset, store)[0])
        x, y = VIEWPORT["width"] // 2, VIEWPORT["height"] // 2  # the voxel, in the middle
        page.keyboard.press("b")  # the brush: painting while dragging
        page.locator('input[role="combobox"][value="brush"]').wait_for()  # the server's tool
        stroke = [(x - 60, y), (x, y), (x + 60, y)]  # begun on the voxel's cube
        _drag_path(page, stroke)
        wait_for_text(page, r"Selected: [1-9]")  # a stroke across the voxel paints some
        painted = _selected(page)
        _drag_path(page, stroke, modifier="Control")  # the same stroke takes them out
        assert _selected(page) < painted
        page.keyboard.down("Shift")  # and a click is still the brush's dab
        page.mouse.click(x, y)
        page.keyboard.up("Shift")
        assert _selected(page) > 0
        page.keyboard.press("Escape")
        page.keyboard.press("b")  # the lasso, begun on the voxel: the left half of the view
        page.locator('input[role="combobox"][value="lasso"]').wait_for()
        bottom = VIEWPORT["height"] - 5
        _drag_path(page, [(x, y - 20), (x, 5), (5, 5), (5, bottom), (x, bottom), (x, y - 15)])
        lassoed = _selected(page)
        assert 0 < lassoed < total, (lassoed, total)
        page.keyboard.press(key[4])  # the lasso's points, then the others, then saved
        page.keyboard.press("i")
        page.keyboard.press(key[6])
        page.keyboard.press("Enter")
        wait_for_text(page, "1 of 5 voxels saved")
    finally:
        stop_server(server)
    labels = record_of(dataset, store).labels[query_points(dataset, store)[0]]
    assert (labels == 4).sum() == lassoed and (labels == 6).sum() == total - lassoed


def test_class_keys_work_while_the_scan_dropdown_has_focus(browser, two_scans):
    dataset, store = two_scans
    key = class_keys(dataset)
    server, address = start_server(dataset.root, store.root)
    try:
        page = open_page(browser, address)
        wait_for_text(page, r"Scan 00/000000 · voxel 1 of 2 \(open\)")
        scans = page.locator('input[role="combobox"][value="00/000000 (0/2)"]')
        scans.click()
        page.keyboard.press("Escape")  # the list closed, the dropdown still focused
        assert scans.evaluate("e => e === document.activeElement")
        page.keyboard.press(key[1])
        wait_for_text(page, "1 of 4 voxels saved")
    finally:
        stop_server(server)

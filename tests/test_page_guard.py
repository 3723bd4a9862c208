"""The labelling page's guard: its token and origin check, the per-tab rate limit, and the
values a tab sends (a forged scan id, a made-up brush radius or click) refused in words."""

from __future__ import annotations

import contextlib
import threading
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError
from pcal.select import rounds
from pcal.select.labelling import LabellingSession
from pcal.select.options import RoundOptions
from pcal.select.store import LabelStore
from pcal.serve import guard
from tests.helpers import REPO

TOKEN = "s3cret-token"


def _headers(origin=None, host="127.0.0.1:8765"):
    return {"Host": host, **({"Origin": origin} if origin else {})}


@pytest.mark.parametrize("path, headers, refused", [
    (f"/token={TOKEN}", _headers("http://127.0.0.1:8765"), None),
    (f"/token={TOKEN}", _headers(), None),  # not a browser: the token alone
    ("/", _headers("http://127.0.0.1:8765"), "no valid token"),
    ("/token=wrong", _headers("http://127.0.0.1:8765"), "no valid token"),
    (f"/token={TOKEN}x", _headers(), "no valid token"),
    (f"/token={TOKEN}", _headers("http://evil.example"), "another origin"),
    (f"/token={TOKEN}", _headers("http://127.0.0.1:9999"), "another origin"),
])
def test_a_handshake_needs_the_token_and_the_pages_own_origin(path, headers, refused):
    reason = guard.refusal(TOKEN, path, headers)
    assert (reason is None) if refused is None else (refused in reason)


def test_the_page_url_carries_the_token_to_the_websocket():
    assert guard.page_url("127.0.0.1", 8765, "abc") == \
        "http://127.0.0.1:8765/?websocket=ws://127.0.0.1:8765/token=abc"
    assert guard.page_url("::1", 80, "t").startswith("http://[::1]:80/")
    assert len(guard.new_token()) >= 32 and guard.new_token() != guard.new_token()


def test_the_store_keeps_its_page_token_for_its_owner_alone(tmp_path):
    token = guard.store_token(tmp_path)
    assert guard.store_token(tmp_path) == token  # a restarted server: the same address
    assert (tmp_path / guard.TOKEN_NAME).stat().st_mode & 0o777 == 0o600
    (tmp_path / guard.TOKEN_NAME).write_text("short")  # damaged: replaced by a new one
    fresh = guard.store_token(tmp_path)
    assert fresh != token and len(fresh) >= 32
    assert [p.name for p in tmp_path.iterdir()] == [guard.TOKEN_NAME]  # no temporary left


@pytest.mark.parametrize("host, loopback", [("127.0.0.1", True), ("127.5.0.1", True),
                                            ("::1", True), ("localhost", True),
                                            ("0.0.0.0", False), ("192.168.1.2", False),
                                            ("example.org", False)])
def test_loopback_hosts(host, loopback):
    assert guard.is_loopback(host) is loopback


def test_a_flood_of_commands_from_one_tab_is_cut_to_its_burst(monkeypatch):
    clock = [100.0]
    monkeypatch.setattr(guard.time, "monotonic", lambda: clock[0])
    limit = guard.RateLimit()
    assert sum(limit.take() for _ in range(300)) == guard.BURST  # 300 at once
    clock[0] += 1.0
    assert sum(limit.take() for _ in range(300)) == int(guard.PER_SECOND)


@given(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=5),
                 st.none(), st.lists(st.floats(), max_size=4), st.booleans()))
def test_made_up_values_are_refused_with_an_option_error(value):
    for check in (lambda: guard.vector(value, 3, "click"),
                  lambda: guard.number_in(value, 0.01, 0.25, "Brush radius")):
        with contextlib.suppress(OptionError):  # anything else fails the test
            check()


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    """A labelling page (a real viser server on a free port) of the kitti64 sample."""
    from pcal.serve.page import LabellingPage

    viser = pytest.importorskip("viser")
    root = tmp_path_factory.mktemp("page")
    convert(REPO / "data_samples" / "kitti64", root / "u", "semantickitti", TASKS["syn2kitti"],
            side="target")
    dataset = UnifiedDataset(root / "u")
    store = LabelStore(root / "labels")
    rounds.select_round(dataset, store, RoundOptions("random", per_round=5), None)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    with store.locked():
        yield LabellingPage(server, LabellingSession(dataset, store), threading.Lock(), TOKEN)
    server.stop()


def _tab(page, **gui):
    scan_id = page.session.scan_ids[0]
    return SimpleNamespace(scan_id=scan_id, voxel=0, gui={k: SimpleNamespace(value=v)
                                                          for k, v in gui.items()},
                           selection=np.zeros(len(page.session.voxel(scan_id, 0).points), bool))


@pytest.mark.parametrize("value", ["../../etc/passwd (0/5)", "", None, 5, "00/999999 (0/1)"])
def test_a_forged_scan_id_is_refused_and_the_tab_stays_where_it_was(page, value):
    tab = _tab(page, scan=value)
    with pytest.raises(OptionError, match="is not a scan of round 1"):
        page._choose_scan(tab, None)
    assert tab.scan_id == page.session.scan_ids[0]


@pytest.mark.parametrize("radius, origin, direction, fragment", [
    (float("nan"), (0, 0, 0), (1, 0, 0), "Brush radius"),
    (5.0, (0, 0, 0), (1, 0, 0), "Brush radius"),
    ("big", (0, 0, 0), (1, 0, 0), "Brush radius"),
    (0.1, (0, 0), (1, 0, 0), "click"),
    (0.1, (0, 0, 0), (float("inf"), 0, 0), "click"),
    (0.1, (0, 0, 0), (0, 0, 0), "has no direction"),
])
def test_a_made_up_brush_or_click_is_refused(page, radius, origin, direction, fragment):
    tab = _tab(page, brush=radius)
    with pytest.raises(OptionError, match=fragment):
        page._brush(tab, SimpleNamespace(ray_origin=origin, ray_direction=direction))
    assert not tab.selection.any()


def test_a_made_up_voxel_number_is_refused(page):
    scan_id = page.session.scan_ids[0]
    for voxel in (-1, 5, 10**9, True, "2"):
        with pytest.raises(OptionError, match="voxel"):
            page.session.voxel(scan_id, voxel)

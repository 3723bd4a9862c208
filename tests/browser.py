"""Driving the labelling page in a real browser (Debian's Chromium through Playwright), for
its tests and the time-to-label benchmark."""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

from pcal.serve.keys import KeyMap
from tests.helpers import REPO

CHROMIUM = os.environ.get("PCAL_CHROMIUM") or shutil.which("chromium")
#: Headless Chromium on a machine without a GPU or a network (WebGL in software).
CHROMIUM_ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run", "--enable-unsafe-swiftshader"]
VIEWPORT = {"width": 1400, "height": 850}


@contextmanager
def chromium() -> Iterator:
    """Headless Chromium (:data:`CHROMIUM`) under Playwright, closed after the block."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(data, store, *extra: str, port: int | None = None
                 ) -> tuple[subprocess.Popen, str]:
    """``pcal annotate --data DATA --store STORE --serve EXTRA`` in its own process, on
    ``port`` (default: a free one); returns it and the page's address. SIGINT stops it as
    Ctrl-C would, even where a script started the suite with ``&`` (such a shell starts it
    with SIGINT ignored, and a child inherits that)."""
    command = [sys.executable, "-c", "import signal; signal.signal(signal.SIGINT, "
               "signal.default_int_handler); from cli.main import app; app()", "--threads", "1",
               "annotate", "--data", str(data), "--store", str(store), "--serve",
               "--port", str(port or free_port()), *extra]
    server = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True,
                              env={**os.environ, "COLUMNS": "200", "PYTHONFAULTHANDLER": "1"})
    lines = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = server.stdout.readline()
        lines.append(line)
        found = re.search(r"^  (http://\S+token=\S+)$", line)
        if found:
            return server, found.group(1)
        if not line and server.poll() is not None:
            break
    server.kill()
    raise AssertionError("the server did not start:\n" + "".join(lines))


def stop_server(server: subprocess.Popen, sig: int = signal.SIGINT, timeout: float = 30) -> str:
    """Send ``sig`` to a :func:`start_server` process and return its output once it exits; one
    still running after ``timeout`` seconds is aborted, and the error shows where each of its
    threads was (Python's fault handler, on for it)."""
    server.send_signal(sig)
    try:
        return server.communicate(timeout=timeout)[0]
    except subprocess.TimeoutExpired as late:
        server.send_signal(signal.SIGABRT)
        output = server.communicate(timeout=30)[0]
        raise AssertionError(f"the server did not stop in {timeout:.0f} s of signal {sig}; "
                             f"its output and threads:\n{output}") from late


def open_page(browser, address: str):
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(address)
    page.get_by_text("voxels saved").wait_for(timeout=60_000)
    page.mouse.click(VIEWPORT["width"] // 3, VIEWPORT["height"] // 2)  # focus the scene
    return page


def wait_for_text(page, pattern: str) -> str:
    """The page's first shown text matching ``pattern`` (a regular expression), once it
    shows (a tab that reconnected keeps its old panel, hidden, beside the new one)."""
    locator = page.get_by_text(re.compile(pattern)).filter(visible=True).first
    locator.wait_for(timeout=30_000)
    return locator.inner_text()


def dismiss_notifications(page) -> None:
    """Close the page's notices (headless Chromium draws WebGL in software, and says so)."""
    for button in page.locator(".mantine-Notification-closeButton").all():
        button.click(timeout=5_000)
    page.wait_for_timeout(500)  # the notice slides away


def drag_rectangle(page, start: tuple[int, int], end: tuple[int, int],
                   modifier: str = "Shift") -> None:
    """``modifier`` + drag from ``start`` to ``end`` (pixels): the page's rectangle selection
    (Shift adds to the selection, Control takes out)."""
    page.keyboard.down(modifier)
    page.mouse.move(*start)
    page.mouse.down()
    page.mouse.move((start[0] + end[0]) // 2, (start[1] + end[1]) // 2, steps=5)
    page.mouse.move(*end, steps=5)
    page.mouse.up()
    page.keyboard.up(modifier)


def class_keys(dataset) -> dict[int, str]:
    """The page's default key of each class id of ``dataset``, as Playwright names it (the
    digits for the most frequent classes of the train split)."""
    keys = KeyMap.by_frequency(dataset.manifest.class_names,
                               dataset.manifest.point_counts.get("train", {}))
    return {class_id: key.label for class_id, key in keys.keys.items()}

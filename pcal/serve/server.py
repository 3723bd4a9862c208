"""Serving the labelling page: the store locked, the session open, until Ctrl-C or SIGTERM."""

from __future__ import annotations

import contextlib
import socket
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pcal.datasets.scan import Scan
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError, os_reason, warn
from pcal.select.labelling import LabellingSession
from pcal.select.store import LabelStore
from pcal.serve import guard
from pcal.serve.keys import KeyMap
from pcal.signals import on_sigterm

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765


def serve(dataset: UnifiedDataset, store: LabelStore, host: str = DEFAULT_HOST,
          port: int = DEFAULT_PORT, predict: Callable[[Scan], np.ndarray] | None = None,
          on_ready: Callable[[str, LabellingSession], None] | None = None,
          stop: threading.Event | None = None,
          on_refused: Callable[[str], None] | None = None,
          keys: Path | None = None) -> LabellingSession:
    """Serve the labelling page of ``store``'s open round until ``stop`` is set, Ctrl-C or
    SIGTERM; returns the closed session.

    The store's lock is held throughout (a second server or a training run on the same store
    is refused, naming this process). ``on_ready`` gets the page's address, with the store's
    token (random, kept in the store: a tab left open gets back in after a restart on the same
    port), once it is up; ``on_refused`` why a connection without it was refused. ``keys`` is
    a key map file (:mod:`pcal.serve.keys`; default: the digits for the most frequent
    classes). A ``host`` other than loopback is warned about (other machines reach the page,
    token and all).
    """
    import viser  # loaded on first use

    check_address(host, port)
    key_map = None if keys is None else KeyMap.load(keys, dataset.manifest.class_names)
    if not guard.is_loopback(host):
        warn("--host", f"{host} lets other machines reach the page: anyone who has its "
                       "address (the token in it) can label; share it with care")
    stop = stop or threading.Event()
    lock = threading.Lock()
    with store.locked():
        token = guard.store_token(store.root)
        session = LabellingSession(dataset, store, predict)
        server = viser.ViserServer(host=host, port=port, verbose=False)
        try:
            from pcal.serve.page import LabellingPage

            LabellingPage(server, session, lock, token, key_map, on_refused)
            if on_ready is not None:
                on_ready(guard.page_url(host, server.get_port(), token), session)
            _wait(stop)
        finally:
            server.stop()
            with lock:
                session.close()
    return session


def check_address(host: str, port: int) -> None:
    """Raise :class:`OptionError` for a port outside 1..65535 or a host this machine cannot
    listen on (a taken port is fine: the server takes the next free one)."""
    if not 1 <= port <= 65535:
        raise OptionError("--port", f"must be 1 to 65535, got {port}")
    try:
        family = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)[0][0]
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.bind((host, 0))
    except OSError as e:
        raise OptionError("--host", f"cannot listen on {host} ({os_reason(e)})") from None


def _wait(stop: threading.Event) -> None:
    """Block until ``stop`` is set or the process gets SIGINT / SIGTERM."""
    with on_sigterm(lambda *_: stop.set()), contextlib.suppress(KeyboardInterrupt):
        while not stop.wait(0.5):
            pass

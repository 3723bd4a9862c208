"""A SIGTERM handler for the length of a block, so that ``kill PID`` ends a long command as
cleanly as Ctrl-C does."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

SignalHandler = Callable[[int, Any], object]


@contextlib.contextmanager
def on_sigterm(handler: SignalHandler) -> Iterator[None]:
    """Inside it, SIGTERM calls ``handler``; the previous handler is back afterwards.

    Python sets handlers on the main thread only: elsewhere (a server run from a test's
    thread) the block runs with the process's handler unchanged.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)

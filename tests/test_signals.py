"""A SIGTERM handler for the length of a block: set, called, put back; untouched off the main
thread."""

import os
import signal
import threading

from pcal.signals import on_sigterm


def test_inside_the_block_a_kill_calls_the_handler_and_the_old_one_is_back_after():
    before = signal.getsignal(signal.SIGTERM)
    got = []
    with on_sigterm(lambda number, _frame: got.append(number)):
        os.kill(os.getpid(), signal.SIGTERM)
    assert got == [signal.SIGTERM]
    assert signal.getsignal(signal.SIGTERM) is before


def test_off_the_main_thread_the_block_runs_with_the_handler_unchanged():
    before = signal.getsignal(signal.SIGTERM)
    seen = []

    def in_a_thread():
        with on_sigterm(lambda *_: None):
            seen.append(signal.getsignal(signal.SIGTERM))

    worker = threading.Thread(target=in_a_thread)
    worker.start()
    worker.join()
    assert seen == [before] and signal.getsignal(signal.SIGTERM) is before

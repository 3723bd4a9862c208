"""How many compute threads torch uses: as many as there are cores that no other process keeps
busy.

torch asks for every core. Where another process already runs on one of them, each of a step's
thousands of parallel regions waits for the thread that the scheduler put aside, spinning
meanwhile: on two cores beside one busy process a training step ran 20x slower on two threads
than on one (benchmarks/README.md). ``auto`` therefore counts the runnable threads of other
processes (``/proc``) when a command starts and leaves their cores to them.

The count changes the last bits of float results (reductions split differently), so a command
takes it once, at its start; ``pcal train`` records it in each epoch's metrics, and the same
``--threads N`` reproduces a run bit for bit.
"""

from __future__ import annotations

import os
import statistics
import time
from pathlib import Path

import torch

from pcal.errors import OptionError

#: torch's own choice (its thread count at import: the cores, or OMP_NUM_THREADS).
DEFAULT_LIMIT = torch.get_num_threads()


def busy_elsewhere(proc: Path = Path("/proc"), samples: int = 3,
                   interval_s: float = 0.01) -> int:
    """The median number of threads of other processes that are running or runnable, over
    ``samples`` looks ``interval_s`` apart; 0 where ``proc`` cannot be read."""
    counts = []
    for k in range(samples):
        if k:
            time.sleep(interval_s)
        counts.append(_runnable_elsewhere(proc))
    return round(statistics.median(counts))


def _runnable_elsewhere(proc: Path) -> int:
    """Threads in state R (running or runnable) of every process but this one."""
    own = str(os.getpid())
    count = 0
    for stat in proc.glob("[0-9]*/task/[0-9]*/stat"):
        if stat.parts[-4] == own:
            continue
        try:
            text = stat.read_text()
        except OSError:  # the thread ended meanwhile
            continue
        count += text[text.rfind(")") + 2:].startswith("R")  # the name may hold spaces
    return count


def free_threads(limit: int = DEFAULT_LIMIT, busy: int | None = None) -> int:
    """``limit`` less the threads that other processes keep busy, at least 1."""
    return max(1, limit - (busy_elsewhere() if busy is None else busy))


def parse(value: str) -> int | None:
    """``--threads``: ``auto`` -> None, else a positive count."""
    if value == "auto":
        return None
    if not value.isdigit() or int(value) < 1:
        raise OptionError("--threads", f"expected auto or a positive number, got {value!r}")
    return int(value)


def use(value: str) -> int:
    """Set torch's thread count from ``--threads`` (``auto`` or a number); return it."""
    count = parse(value)
    count = free_threads() if count is None else count
    torch.set_num_threads(count)
    return count

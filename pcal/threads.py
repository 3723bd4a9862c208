"""How many compute threads torch uses: as many as there are cores that no other process keeps
busy.

torch asks for every core. Where another process already runs on one of them, each of a step's
thousands of parallel regions waits for the thread that the scheduler put aside, spinning
meanwhile: on two cores beside one busy process a training step ran 20x slower on two threads
than on one (benchmarks/README.md). ``auto`` therefore counts the runnable threads of other
processes (``/proc``) when a command starts and leaves their cores to them.

The count changes the last bits of float results (reductions split differently), so a command
takes it once, at its start; ``pcal train`` records it in each epoch's metrics, and the same
``--threads N`` reproduces a run bit for bit. Choosing it imports no torch (commands such as
``pcal convert`` never load it): before torch is loaded the count goes to ``OMP_NUM_THREADS``,
which torch reads when it starts.
"""

from __future__ import annotations

import functools
import os
import platform
import statistics
import sys
import time
from pathlib import Path

from pcal.errors import OptionError


@functools.cache
def default_limit() -> int:
    """The threads torch takes by itself: ``OMP_NUM_THREADS`` where the user set it (read
    before pcal sets it), else the physical cores this process may run on."""
    return _omp_threads() or physical_cores()


def current() -> int:
    """The thread count torch has (or will take when it loads), without loading it."""
    if "torch" in sys.modules:
        return sys.modules["torch"].get_num_threads()
    return _omp_threads() or default_limit()


def _omp_threads() -> int | None:
    given = os.environ.get("OMP_NUM_THREADS", "")
    return int(given) if given.isdigit() and int(given) > 0 else None


def physical_cores(cpuinfo: Path = Path("/proc/cpuinfo")) -> int:
    """Distinct (socket, core) pairs among the CPUs this process may run on; where
    ``cpuinfo`` cannot be read, the CPUs themselves."""
    allowed = (os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity")
               else set(range(os.cpu_count() or 1)))
    try:
        blocks = cpuinfo.read_text().split("\n\n")
    except OSError:
        return len(allowed)
    cores = set()
    for block in blocks:
        fields = dict(line.split(":", 1) for line in block.splitlines() if ":" in line)
        fields = {k.strip(): v.strip() for k, v in fields.items()}
        if fields.get("processor", "").isdigit() and int(fields["processor"]) in allowed:
            cores.add((fields.get("physical id"), fields.get("core id", fields["processor"])))
    return len(cores) or len(allowed)


def cpu_name(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name with its family and model numbers (``NAME (family 26, model 2)``),
    else the architecture: runs on two CPU models round floats differently, so their models
    differ slightly, and one model name can cover several generations."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        text = ""
    fields: dict[str, str] = {}  # the first processor's: every processor repeats the keys
    for line in text.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name") or platform.processor() or platform.machine()
    numbers = [f"{label} {fields[key]}" for key, label in (("cpu family", "family"),
                                                            ("model", "model")) if fields.get(key)]
    return f"{name} ({', '.join(numbers)})" if numbers else name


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


def free_threads(limit: int | None = None, busy: int | None = None) -> int:
    """``limit`` (None: :func:`default_limit`) less the threads that other processes keep
    busy, at least 1."""
    limit = default_limit() if limit is None else limit
    return max(1, limit - (busy_elsewhere() if busy is None else busy))


def parse(value: str) -> int | None:
    """``--threads``: ``auto`` -> None, else a positive count."""
    if value == "auto":
        return None
    if not value.isdigit() or int(value) < 1:
        raise OptionError("--threads", f"expected auto or a positive number, got {value!r}")
    return int(value)


def use(value: str) -> int:
    """Set torch's thread count from ``--threads`` (``auto`` or a number): at once where torch
    is loaded, else through ``OMP_NUM_THREADS`` for when it is; numpy's BLAS takes the same
    count. Return the count."""
    count = parse(value)
    count = free_threads() if count is None else count
    default_limit()  # the user's OMP_NUM_THREADS, read before it is set below
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(count)
    else:
        os.environ["OMP_NUM_THREADS"] = str(count)
    limit_blas(count)
    return count


def limit_blas(count: int) -> None:
    """Give numpy's BLAS (OpenBLAS, MKL: loaded with numpy) ``count`` threads. Its own pool
    spins as torch's does: where the cores were busy, the (N, 3) x (3, 3) product that
    rotates a scan took 48 ms on two threads and 1 ms on one."""
    import numpy  # noqa: F401  (loads the BLAS that threadpoolctl finds)
    from threadpoolctl import threadpool_limits

    threadpool_limits(count, user_api="blas")

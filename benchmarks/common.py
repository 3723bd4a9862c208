"""What the speed scripts share: the real scan they time and the median of timed runs."""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

#: The real sample scans: ``PCAL_REAL_DATA``, or ``../shared/data/real`` beside the repository.
REAL_DATA = Path(os.environ.get("PCAL_REAL_DATA",
                                Path(__file__).resolve().parents[2] / "shared" / "data" / "real"))
#: The real SemanticKITTI scan (124,668 points): its sequence folder.
REAL_SEQUENCE = REAL_DATA / "semantickitti" / "sequences" / "00"


def median_time(fn: Callable[[], object], runs: int) -> float:
    """Median wall-clock seconds of ``runs`` calls of ``fn`` after one warm-up call."""
    fn()
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def cpu_name(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name with its family and model numbers (``AMD EPYC (family 26, model
    2)``), else the architecture: runs on two CPU models round floats differently, so their
    models differ slightly, and one name (``AMD EPYC``) covers several generations."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        text = ""
    fields = {}  # the first processor's: every processor repeats the same keys
    for line in text.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name") or platform.processor() or platform.machine()
    numbers = [f"{label} {fields[key]}" for key, label in (("cpu family", "family"),
                                                            ("model", "model")) if fields.get(key)]
    return f"{name} ({', '.join(numbers)})" if numbers else name

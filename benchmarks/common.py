"""What the speed scripts share: the real scan they time and the median of timed runs."""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

from pcal.threads import cpu_name

__all__ = ["REAL_DATA", "REAL_SEQUENCE", "cpu_name", "median_time"]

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

"""What the speed scripts share: the real scan they time and the median of timed runs."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

from pcal.datasets.real import REAL_DATA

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

"""A claim of the paper put to a test: a row of the claims report, and the verdicts of an
ordering claim and of a share claim (the rules are in :mod:`benchmarks.label_claims`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from pcal.experiments.results import fmt
from pcal.stats import Interval

#: The verdict of a row that measures the protocol rather than testing a claim.
MEASURE = "a measure, no claim"
#: The verdict of a claim none of whose runs is there yet.
NOT_RUN = "not run yet"


@dataclass(frozen=True)
class Claim:
    """One row: what is claimed, where, the paper's figure, pcal's (shown to ``digits``
    decimals), and the verdict."""

    claim: str
    task: str
    paper: str
    value: Interval | None
    verdict: str
    digits: int = 1

    @property
    def figure(self) -> str:
        """pcal's figure as the tables show it."""
        return fmt(self.value, self.digits)

    def to_dict(self) -> dict:
        return {"claim": self.claim, "task": self.task, "paper": self.paper,
                "value": None if self.value is None else self.value.to_dict(),
                "verdict": self.verdict}


def ordering(value: Interval | None) -> str:
    """The verdict of "A above B" from the paired interval of A - B."""
    if value is None:
        return NOT_RUN
    if value.n < 2 or math.isnan(value.low):
        return "inconclusive (one seed)"
    if value.low > 0:
        return "reproduced"
    return "not reproduced" if value.high < 0 else "inconclusive"


def reaches(value: Interval | None, low: float) -> str:
    """The verdict of "at least ``low``" from the interval of a share."""
    if value is None:
        return NOT_RUN
    if value.n < 2 or math.isnan(value.low):
        return "inconclusive (one seed)"
    if value.low >= low:
        return "reproduced"
    return "not reproduced" if value.high < low else "inconclusive"


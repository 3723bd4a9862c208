"""Cells: what one run of an experiment is (setting x strategy x budget x recipe variant); a
seed makes it a run.

A cell is written ``SETTING[-STRATEGY][@BUDGET][+VARIANT]``: ``source-only``, ``target-only``,
``al-vcd``, ``asfda-random@20`` (20 voxels per scan), ``asfda-vcd+official-lr`` (the
experiment's variant ``official-lr`` on top of its recipe), ``target-only+long``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from pcal.errors import OptionError
from pcal.select.strategies import STRATEGIES
from pcal.train.config import ACTIVE, SUPERVISED

#: Voxels per scan that an active cell labels in all where its name gives no budget (the
#: paper's 5), over :data:`ROUNDS` rounds.
BUDGET = 5
#: Selection rounds of every active cell (the official schedule's 5).
ROUNDS = 5
_CELL = re.compile(r"(?P<setting>[a-z]+(?:-only)?)(?:-(?P<strategy>[a-z_]+))?"
                   r"(?:@(?P<budget>\d+))?(?:\+(?P<variant>[a-z0-9.-]+))?")


@dataclass(frozen=True, order=True)
class Cell:
    """One cell: a setting, the strategy of an active one, its budget (voxels per scan) and
    a variant of the recipe (a name the experiment's config defines) or none."""

    setting: str
    strategy: str | None = None
    budget: int | None = None
    variant: str | None = None

    @classmethod
    def parse(cls, text: str) -> Cell:
        """The cell written ``text``; raises :class:`OptionError` naming ``--cells``.

        Examples
        --------
        >>> Cell.parse("asfda-vcd@20+official-lr")
        Cell(setting='asfda', strategy='vcd', budget=20, variant='official-lr')
        >>> Cell.parse("ASFDA-vcd").name
        'asfda-vcd'
        """
        match = _CELL.fullmatch(text.strip().lower())
        if match is None:
            raise OptionError("--cells", f"{text!r} is not a cell (SETTING[-STRATEGY]"
                                         "[@BUDGET][+VARIANT], e.g. asfda-vcd@20)")
        setting, strategy = match["setting"], match["strategy"]
        budget = int(match["budget"]) if match["budget"] else None
        if setting in SUPERVISED:
            if strategy or budget:
                raise OptionError("--cells", f"{text!r}: {setting} selects nothing (no "
                                             "strategy, no budget)")
            return cls(setting, variant=match["variant"])
        if setting not in ACTIVE or strategy not in STRATEGIES:
            raise OptionError("--cells", f"{text!r}: unknown cell (settings "
                                         f"{', '.join(SUPERVISED + ACTIVE)}; strategies "
                                         f"{', '.join(STRATEGIES)})")
        if budget is not None and budget < 1:
            raise OptionError("--cells", f"{text!r}: a budget is at least 1 voxel per scan")
        return cls(setting, strategy, budget or BUDGET, match["variant"])

    @property
    def name(self) -> str:
        """The cell as written (lower case, the budget only where not :data:`BUDGET`): also
        its folder name."""
        return "".join([self.setting, f"-{self.strategy}" if self.strategy else "",
                        f"@{self.budget}" if self.budget not in (None, BUDGET) else "",
                        f"+{self.variant}" if self.variant else ""])

    @property
    def title(self) -> str:
        """The cell as the paper's tables name it: ``ASFDA-vcd``, ``Target-only+long``."""
        head, _, tail = self.name.partition("-")
        if self.setting in SUPERVISED:
            return head.capitalize() + "-" + tail
        return head.upper() + "-" + tail

    @property
    def active(self) -> bool:
        """Whether the cell selects and labels voxels of the target."""
        return self.setting in ACTIVE

    @property
    def start(self) -> Cell | None:
        """The cell whose last model this one starts from (ASFDA, ADA: Source-only)."""
        return Cell("source-only") if self.setting in ("asfda", "ada") else None

    def selection_options(self) -> dict:
        """The budget's options: ``budget`` voxels per scan over :data:`ROUNDS` rounds
        (``per_round`` rounded up; the last round takes what is left)."""
        if not self.active:
            return {}
        return {"budget": self.budget, "per_round": -(-self.budget // ROUNDS)}


def parse_cells(text: str) -> list[Cell]:
    """Cells from a comma-separated list (``al-vcd,asfda-vcd@20``), each once, in order."""
    cells = [Cell.parse(part) for part in text.split(",") if part.strip()]
    if not cells:
        raise OptionError("--cells", "names no cell")
    return list(dict.fromkeys(cells))

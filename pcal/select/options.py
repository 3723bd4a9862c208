"""What a selection is made with: the grid it voxelizes on (:class:`SelectionGrid`, which a
label store records), how one round chooses (:class:`RoundOptions`), and the whole schedule of
a training run's rounds (:class:`SelectionOptions`, the run config's ``selection`` section)."""

from __future__ import annotations

from dataclasses import dataclass

from pcal.errors import OptionError, check_seed
from pcal.select.strategies import NEEDS_NO_PROBS, REDUCTIONS, STRATEGIES
from pcal.voxel import ROUNDINGS, check_point_cap, check_voxel_size

#: Which forward pass scores the voxels in a training run: ``eval`` (pcal's default: the
#: model in eval mode on each un-augmented scan, between epochs) or ``online`` (the official
#: code: each scan's own training forward of the selection epoch, in train mode, augmented).
SELECT_MODES = ("eval", "online")


@dataclass(frozen=True)
class SelectionGrid:
    """The selection voxels: their size in metres, how coordinates round to cells (``floor``
    or the official ``trunc``), and how many points of a voxel a query covers (see
    :func:`pcal.voxel.point_cap`)."""

    voxel_size: float = 0.25
    rounding: str = "floor"
    point_cap: int | str = "all"

    def check(self) -> SelectionGrid:
        """Raise :class:`OptionError` naming the option of a bad value; returns self."""
        check_voxel_size("--select-voxel-size", self.voxel_size)
        if self.rounding not in ROUNDINGS:
            raise OptionError("--select-rounding", f"unknown rounding {self.rounding!r} "
                                                   f"(choose {' or '.join(ROUNDINGS)})")
        check_point_cap("--point-cap", self.point_cap)
        return self


#: The default grid: 0.25 m voxels, floored coordinates, whole voxels.
DEFAULT_GRID = SelectionGrid()


@dataclass(frozen=True)
class RoundOptions:
    """How one round chooses: ``strategy`` scores each voxel (its points' scores reduced by
    ``reduce``) and the top ``per_round`` new voxels of each scan are queried, ties broken by
    generators seeded from ``seed``."""

    strategy: str
    per_round: int = 1
    reduce: str = "max"
    seed: int = 0

    def check(self, probabilities=None) -> RoundOptions:
        """Raise :class:`OptionError` for a value a round cannot run with, or where the
        strategy needs ``probabilities`` and has none (pass ``...`` to skip that check);
        returns self."""
        if self.strategy not in STRATEGIES:
            raise OptionError("--strategy", f"unknown strategy {self.strategy!r} (choose from "
                                            f"{', '.join(STRATEGIES)})")
        if self.reduce not in REDUCTIONS:
            raise OptionError("--reduce", f"unknown reduction {self.reduce!r} (choose max or "
                                          "mean)")
        if self.per_round < 1:
            raise OptionError("--per-round", f"must be at least 1, got {self.per_round}")
        check_seed(self.seed)
        if probabilities is None and not self.needs_no_model:
            raise OptionError("--strategy", f"{self.strategy} needs --checkpoint or --probs")
        return self

    @property
    def needs_no_model(self) -> bool:
        """Whether the strategy scores without probabilities (Random)."""
        return self.strategy in NEEDS_NO_PROBS


@dataclass(frozen=True)
class SelectionOptions:
    """Active settings: ``strategy`` picks ``per_round`` voxels of ``voxel_size`` per scan
    before epoch 0 and every ``rounds_every`` epochs until ``budget`` per scan are spent.

    ``mode`` (:data:`SELECT_MODES`) says which forward pass scores, ``point_cap`` how many
    points of a voxel are scored and labelled (see :func:`pcal.voxel.point_cap`),
    ``pause_for_annotation`` whether a person labels (else the ground truth does).
    """

    strategy: str = "vcd"
    budget: int = 5
    per_round: int = 1
    rounds_every: int = 3
    voxel_size: float = 0.25
    rounding: str = "floor"
    reduce: str = "max"
    mode: str = "eval"
    point_cap: int | str = "all"
    pause_for_annotation: bool = False

    @property
    def grid(self) -> SelectionGrid:
        """The grid the run's rounds select on."""
        return SelectionGrid(self.voxel_size, self.rounding, self.point_cap)

    @property
    def rounds(self) -> int:
        """Rounds needed to spend the budget."""
        return -(-self.budget // self.per_round)

    def voxels_in_round(self, round_: int) -> int:
        """Voxels per scan chosen in ``round_`` (the last round takes what is left)."""
        return min(self.per_round, self.budget - self.per_round * (round_ - 1))

    def round_options(self, round_: int, seed: int) -> RoundOptions:
        """How round ``round_`` of a run seeded by ``seed`` chooses."""
        return RoundOptions(self.strategy, self.voxels_in_round(round_), self.reduce, seed)

    def check(self) -> SelectionOptions:
        """Raise :class:`OptionError` naming the option of a bad value; returns self."""
        RoundOptions(self.strategy, self.per_round, self.reduce).check(...)
        self.grid.check()
        if self.mode not in SELECT_MODES:
            raise OptionError("--select-mode", f"unknown value {self.mode!r} (choose from "
                                               f"{', '.join(SELECT_MODES)})")
        if self.mode == "online" and self.pause_for_annotation:
            raise OptionError("--select-mode", "online selection labels each scan inside its "
                                               "training step: it needs --oracle, not "
                                               "--pause-for-annotation")
        for option, value in (("--budget", self.budget), ("--rounds-every", self.rounds_every)):
            if value < 1:
                raise OptionError(option, f"must be at least 1, got {value}")
        return self

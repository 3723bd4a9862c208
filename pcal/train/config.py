"""The configuration of a training run (what ``pcal train`` takes), as plain data."""

from __future__ import annotations

from dataclasses import dataclass

from pcal.errors import OptionError, check_seed
from pcal.nn import MODELS
from pcal.voxel import check_voxel_size

SUPERVISED = ("source-only", "target-only")
ACTIVE = ("al", "asfda", "ada")
SETTINGS = SUPERVISED + ACTIVE
LOSSES = ("ce", "ce+lovasz")
DEVICES = ("cpu", "cuda")


@dataclass(frozen=True)
class TrainConfig:
    """A run: train on ``data``'s train split, validate on ``val`` (a dataset root; default:
    ``data``'s own val split where it has one).

    Active settings (al, asfda, ada) label ``data`` (the target) round by round: ``strategy``
    picks ``per_round`` voxels of ``select_voxel_size`` per scan before epoch 0 and every
    ``rounds_every`` epochs until ``budget`` voxels per scan are spent; asfda and ada start
    from the ``init`` checkpoint; ada adds a batch of labelled ``source`` scans to every step
    (for the first ``source_epochs`` epochs; None: all).
    """

    setting: str
    data: str
    out: str
    val: str | None = None
    model: str = "minkunet"
    width: float = 1.0
    epochs: int = 50
    batch_size: int = 16
    lr: float = 0.01
    loss: str = "ce"
    voxel_size: float = 0.05
    device: str = "cpu"
    amp: bool = False
    seed: int = 0
    workers: int = 0
    augment: bool = True
    strategy: str = "vcd"
    budget: int = 5
    per_round: int = 1
    rounds_every: int = 3
    select_voxel_size: float = 0.25
    reduce: str = "max"
    init: str | None = None
    source: str | None = None
    source_batch_size: int | None = None
    source_epochs: int | None = None
    pause_for_annotation: bool = False

    @property
    def active(self) -> bool:
        """Whether the setting labels the target round by round."""
        return self.setting in ACTIVE

    @property
    def rounds(self) -> int:
        """Selection rounds needed to spend the budget."""
        return -(-self.budget // self.per_round)

    def round_at(self, epoch: int) -> int | None:
        """The round (1, 2, ...) that selects before ``epoch``, if any."""
        if not self.active or epoch % self.rounds_every:
            return None
        round_ = epoch // self.rounds_every + 1
        return round_ if round_ <= self.rounds else None

    def voxels_in_round(self, round_: int) -> int:
        """Voxels per scan chosen in ``round_`` (the last round takes what is left)."""
        return min(self.per_round, self.budget - self.per_round * (round_ - 1))
    def check(self) -> TrainConfig:
        """Raise :class:`OptionError` for a value pcal does not know; returns self."""
        choices = {"--setting": (self.setting, SETTINGS), "--model": (self.model, MODELS),
                   "--loss": (self.loss, LOSSES), "--device": (self.device, DEVICES)}
        for option, (value, allowed) in choices.items():
            if value not in allowed:
                raise OptionError(option, f"unknown value {value!r} (choose from "
                                          f"{', '.join(allowed)})")
        for option, value in (("--epochs", self.epochs), ("--batch-size", self.batch_size),
                              ("--budget", self.budget), ("--per-round", self.per_round),
                              ("--rounds-every", self.rounds_every)):
            if value < 1:
                raise OptionError(option, f"must be at least 1, got {value}")
        if self.active:
            self._check_active()
        for option, value in (("--width", self.width), ("--lr", self.lr)):
            if not 0 < value < float("inf"):
                raise OptionError(option, f"must be a positive number, got {value}")
        check_voxel_size("--voxel-size", self.voxel_size)
        check_seed(self.seed)
        check_voxel_size("--select-voxel-size", self.select_voxel_size)
        return self

    def _check_active(self) -> None:
        from pcal.select.strategies import REDUCTIONS, STRATEGIES

        if self.strategy not in STRATEGIES:
            raise OptionError("--strategy", f"unknown strategy {self.strategy!r} (choose from "
                                            f"{', '.join(STRATEGIES)})")
        if self.reduce not in REDUCTIONS:
            raise OptionError("--reduce", f"unknown reduction {self.reduce!r}")
        if self.setting in ("asfda", "ada") and self.init is None:
            raise OptionError("--init", f"--setting {self.setting} starts from a source "
                                        "checkpoint: give --init SOURCE_CKPT")
        if self.setting == "ada" and self.source is None:
            raise OptionError("--source", "--setting ada needs the labelled --source ROOT")
        last_round_epoch = (self.rounds - 1) * self.rounds_every
        if self.epochs <= last_round_epoch:
            raise OptionError("--epochs", f"{self.epochs} epochs end before the last of "
                                          f"{self.rounds} rounds (epoch {last_round_epoch}): "
                                          "the budget would not be spent")

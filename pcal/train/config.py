"""The configuration of a training run (what ``pcal train`` takes), as plain data."""

from __future__ import annotations

from dataclasses import dataclass

from pcal.errors import OptionError, check_seed
from pcal.nn import MODELS
from pcal.voxel import ROUNDINGS, check_voxel_size

SUPERVISED = ("source-only", "target-only")
ACTIVE = ("al", "asfda", "ada")
SETTINGS = SUPERVISED + ACTIVE
LOSSES = ("ce", "ce+lovasz")
#: Learning-rate schedules: the official code's (a linear warm-up over the first epoch from
#: 0.001 x lr, then cosine decay with a 0.001 floor, ``linear_warmup_with_cosdecay``), and
#: pcal's earlier one (warm-up from lr / steps, cosine to 0 at the last step).
SCHEDULES = ("official", "cosine-to-zero")
#: Epochs by setting where ``epochs`` is not given (the official configs: fully supervised 10,
#: active 50).
DEFAULT_EPOCHS = {"source-only": 10, "target-only": 10, "al": 50, "asfda": 50, "ada": 50}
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

    The recipe defaults to the official code's: ``epochs`` by setting (:data:`DEFAULT_EPOCHS`),
    batch 16 (ADA 8 target + 8 source), the peak learning rate ``lr_per_sample`` x scans per
    step x processes unless ``lr`` sets it, the ``official`` schedule, cross-entropy with label
    smoothing 0.1 plus Lovász-softmax, gradients clipped to norm 10 (None: not clipped).
    """

    setting: str
    data: str
    out: str
    val: str | None = None
    model: str = "minkunet"
    width: float = 1.0
    epochs: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    lr_per_sample: float = 0.01
    schedule: str = "official"
    loss: str = "ce+lovasz"
    label_smoothing: float = 0.1
    clip_grad_norm: float | None = 10.0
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
    select_rounding: str = "floor"
    reduce: str = "max"
    init: str | None = None
    source: str | None = None
    source_batch_size: int | None = None
    source_epochs: int | None = 30
    pause_for_annotation: bool = False

    @property
    def num_epochs(self) -> int:
        """``epochs``, or the setting's default."""
        return self.epochs if self.epochs is not None else DEFAULT_EPOCHS[self.setting]

    @property
    def scans_per_step(self) -> int:
        """``batch_size``, or the default: 16, and 8 (+ 8 source scans) for ADA."""
        if self.batch_size is not None:
            return self.batch_size
        return 8 if self.setting == "ada" else 16

    def peak_lr(self, processes: int = 1) -> float:
        """``lr``, or the official rule: ``lr_per_sample`` x scans per step x processes.

        Examples
        --------
        >>> TrainConfig("al", "d", "o").peak_lr(), TrainConfig("ada", "d", "o").peak_lr()
        (0.16, 0.08)
        """
        if self.lr is not None:
            return self.lr
        return round(self.lr_per_sample * self.scans_per_step * processes, 12)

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
                   "--loss": (self.loss, LOSSES), "--device": (self.device, DEVICES),
                   "--schedule": (self.schedule, SCHEDULES),
                   "--select-rounding": (self.select_rounding, ROUNDINGS)}
        for option, (value, allowed) in choices.items():
            if value not in allowed:
                raise OptionError(option, f"unknown value {value!r} (choose from "
                                          f"{', '.join(allowed)})")
        for option, value in (("--epochs", self.num_epochs),
                              ("--batch-size", self.scans_per_step),
                              ("--budget", self.budget), ("--per-round", self.per_round),
                              ("--rounds-every", self.rounds_every)):
            if value < 1:
                raise OptionError(option, f"must be at least 1, got {value}")
        if self.active:
            self._check_active()
        for option, value in (("--width", self.width), ("--lr", self.peak_lr()),
                              ("--lr-per-sample", self.lr_per_sample),
                              ("--clip-grad-norm", self.clip_grad_norm or 1.0)):
            if not 0 < value < float("inf"):
                raise OptionError(option, f"must be a positive number, got {value}")
        if not 0 <= self.label_smoothing < 1:
            raise OptionError("--label-smoothing", f"must be 0 to 1 (not 1), got "
                                                   f"{self.label_smoothing}")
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
        if self.num_epochs <= last_round_epoch:
            raise OptionError("--epochs", f"{self.num_epochs} epochs end before the last of "
                                          f"{self.rounds} rounds (epoch {last_round_epoch}): "
                                          "the budget would not be spent")

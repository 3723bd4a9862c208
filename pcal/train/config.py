"""The configuration of a training run (what ``pcal train`` takes), as plain data."""

from __future__ import annotations

from dataclasses import dataclass

from pcal.errors import OptionError

SETTINGS = ("source-only", "target-only")
LOSSES = ("ce", "ce+lovasz")


@dataclass(frozen=True)
class TrainConfig:
    """A supervised run: train on ``data``'s train split, validate on ``val`` (a dataset root;
    default: ``data``'s own val split where it has one)."""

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

    def check(self) -> TrainConfig:
        """Raise :class:`OptionError` for a value pcal does not know; returns self."""
        from pcal.nn.models import MODELS

        choices = {"--setting": (self.setting, SETTINGS), "--model": (self.model, MODELS),
                   "--loss": (self.loss, LOSSES), "--device": (self.device, ("cpu", "cuda"))}
        for option, (value, allowed) in choices.items():
            if value not in allowed:
                raise OptionError(option, f"unknown value {value!r} (choose from "
                                          f"{', '.join(allowed)})")
        for option, value in (("--epochs", self.epochs), ("--batch-size", self.batch_size)):
            if value < 1:
                raise OptionError(option, f"must be at least 1, got {value}")
        for option, value in (("--width", self.width), ("--lr", self.lr),
                              ("--voxel-size", self.voxel_size)):
            if not value > 0:
                raise OptionError(option, f"must be positive, got {value}")
        return self

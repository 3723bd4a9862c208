"""Checkpoints: model, optimizer, scaler, progress, RNG states, config and task, as a plain dict."""

from __future__ import annotations

import pickle
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from pcal.datasets.classmaps import raw_id_table
from pcal.datasets.manifest import Manifest
from pcal.errors import BadFileError, OptionError, WriteError
from pcal.fileio import atomic_path
from pcal.nn import MODELS, build_network
from pcal.schema import from_dict
from pcal.train.config import TrainConfig

FORMAT = 1
_KEYS = ("format", "config", "task", "model", "epoch", "step")
#: A run folder's checkpoints: the end of the last finished epoch, and the best one so far.
LAST = "last.pt"
BEST = "best.pt"


@dataclass(frozen=True)
class Task:
    """The classes a model was trained for: the task, class names and colours of 1..C, and
    the unified -> raw id map of the dataset it was trained on (``source_format``)."""

    task: str
    class_names: list[str]
    colors: list[list[int]]
    source_format: str
    unified_to_raw: dict[int, int]

    @classmethod
    def of(cls, manifest: Manifest) -> Task:
        """The task of a converted dataset."""
        return cls(manifest.task, manifest.class_names, [c["color"] for c in manifest.classes],
                   manifest.source_format, manifest.unified_to_raw)

    @property
    def num_classes(self) -> int:
        """C."""
        return len(self.class_names)

    @property
    def raw_ids(self) -> np.ndarray:
        """(C + 1,) uint32: unified id -> raw id of ``source_format``."""
        return raw_id_table(self.unified_to_raw, self.num_classes)

    def check_same_classes(self, where: str | Path, class_names: list[str]) -> None:
        """Raise :class:`OptionError` (naming ``where``) unless the classes are ``class_names``."""
        if self.class_names != class_names:
            raise OptionError(where, f"was trained for task {self.task} with "
                                     f"{self.num_classes} classes; the data has "
                                     f"{len(class_names)} ({', '.join(class_names[:3])}...)")

    def to_dict(self) -> dict:
        """Plain data, as a checkpoint stores it."""
        return asdict(self)


def save_checkpoint(path: str | Path, checkpoint: dict) -> None:
    """Write ``checkpoint`` with ``torch.save`` atomically (temp file + rename)."""
    with atomic_path(path) as tmp:
        try:
            torch.save({"format": FORMAT, **checkpoint}, tmp)
        except RuntimeError as e:  # torch reports a failed write (a full disk) this way
            reason = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise WriteError(path, f"cannot write the checkpoint ({reason}); is the disk "
                                   "full?") from None


def load_checkpoint(path: str | Path, device: str = "cpu") -> dict:
    """Read a checkpoint; raises :class:`BadFileError` for a missing or corrupt one."""
    path = Path(path)
    if not path.is_file():
        raise BadFileError(path, "no such checkpoint")
    try:
        checkpoint = torch.load(path, map_location=device, weights_only=False)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, OSError) as e:
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise BadFileError(path, f"not a readable checkpoint ({reason})") from None
    if not isinstance(checkpoint, dict) or any(k not in checkpoint for k in _KEYS):
        raise BadFileError(path, "not a pcal checkpoint (missing model, config or task)")
    if checkpoint["format"] != FORMAT:
        raise BadFileError(path, f"checkpoint format {checkpoint['format']} is not {FORMAT}")
    from_dict(Task, checkpoint["task"], path, "checkpoint task", BadFileError)  # checks it
    config = run_config(checkpoint, path)
    if config.model.name not in MODELS or not isinstance(checkpoint["model"], dict):
        raise BadFileError(path, f"invalid checkpoint: no weights of a known network "
                                 f"({config.model.name!r})")
    return checkpoint


def run_config(checkpoint: dict, path: str | Path) -> TrainConfig:
    """The config of the run that wrote ``checkpoint`` (checked, naming ``path``)."""
    if not isinstance(checkpoint["config"], dict):
        raise BadFileError(path, "invalid checkpoint: its config is not a mapping")
    return TrainConfig.from_dict(checkpoint["config"], path)


def load_weights(model: torch.nn.Module, checkpoint: dict, path: str | Path) -> None:
    """Put the checkpoint's weights into ``model``; raises :class:`BadFileError` where they
    do not fit it (another width, network or class count)."""
    try:
        model.load_state_dict(checkpoint["model"])
    except (RuntimeError, KeyError, TypeError) as e:
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise BadFileError(path, f"its weights do not fit the network ({reason[:120]})") from None


def build_model(config: TrainConfig, num_classes: int) -> torch.nn.Module:
    """The network a config describes (4 input features: x, y, z, intensity; K or K + 1
    outputs)."""
    outputs = num_classes + (config.model.outputs == "k+1")
    return build_network(config.model.name, 4, outputs, config.model.width)

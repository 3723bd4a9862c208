"""Checkpoints: model, optimizer, scaler, progress, RNG states, config and task, as a plain dict.

A checkpoint holds tensors and plain data only (numbers, strings, lists, dicts), so it is read
with ``torch.load(weights_only=True)``, which runs no code from the file. Format 1 (pcal's
older checkpoints) pickled numpy's RNG state, which that loader refuses:
:func:`convert_legacy` rewrites such a file, for files the user trusts.
"""

from __future__ import annotations

import math
import pickle
import re
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from pcal.datasets.classmaps import raw_id_table
from pcal.datasets.manifest import Manifest
from pcal.errors import BadFileError, OptionError, WriteError, first_line
from pcal.fileio import atomic_path
from pcal.nn import MODELS, build_network
from pcal.schema import from_dict
from pcal.train.config import TrainConfig

FORMAT = 2
#: The format whose RNG state needs pickle (:func:`convert_legacy` rewrites it).
LEGACY_FORMAT = 1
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
            raise WriteError(path, f"cannot write the checkpoint ({first_line(e)}); is the "
                                   "disk full?") from None


def load_checkpoint(path: str | Path, device: str = "cpu") -> dict:
    """Read a checkpoint without running code from it; raises :class:`BadFileError` for a
    missing, corrupt or code-carrying one."""
    path = Path(path)
    if not path.is_file():
        raise BadFileError(path, "no such checkpoint")
    checkpoint = _torch_load(path, device, weights_only=True)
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


def _torch_load(path: Path, device: str, weights_only: bool):
    """``torch.load``; a file it cannot read (or, ``weights_only``, one that would run code)
    becomes a :class:`BadFileError` naming ``path``."""
    try:
        return torch.load(path, map_location=device, weights_only=weights_only)
    except pickle.UnpicklingError as e:
        if weights_only and re.search(r"Unsupported (global|class)", str(e)):
            raise BadFileError(path, "holds Python objects that loading it would run (a "
                                     "checkpoint of an older pcal, or not pcal's); if you "
                                     "trust it, convert it: pcal convert-checkpoint "
                                     f"{path} --out NEW.pt") from None
        reason = next((line.strip() for line in str(e).splitlines()
                       if "WeightsUnpickler error" in line), first_line(e))
        raise BadFileError(path, f"not a readable checkpoint ({reason[:120]})") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, UnicodeDecodeError,
            ValueError, RecursionError) as e:
        raise BadFileError(path, f"not a readable checkpoint ({first_line(e)})") from None


def convert_legacy(path: str | Path, out: str | Path) -> None:
    """Rewrite an older pcal checkpoint (format 1, whose RNG state is pickled numpy data) as
    one :func:`load_checkpoint` reads. Reading it runs the pickle: only for trusted files."""
    path = Path(path)
    if not path.is_file():
        raise BadFileError(path, "no such checkpoint")
    checkpoint = _torch_load(path, "cpu", weights_only=False)
    if not isinstance(checkpoint, dict) or checkpoint.get("format") not in (LEGACY_FORMAT,
                                                                           FORMAT):
        raise BadFileError(path, "not a pcal checkpoint of format 1 or 2")
    rng = checkpoint.get("rng")
    if checkpoint["format"] == LEGACY_FORMAT and isinstance(rng, dict):
        checkpoint["rng"] = rng_state_data(rng["torch"], rng["numpy"], rng["python"])
    checkpoint.pop("format")
    save_checkpoint(out, checkpoint)
    load_checkpoint(out)  # what it wrote reads as a checkpoint


def rng_state_data(torch_state: torch.Tensor, numpy_state: tuple, python_state: tuple) -> dict:
    """The three RNG states as tensors and plain data (what ``weights_only`` loads)."""
    kind, keys, position, has_gauss, gauss = numpy_state
    version, internal, gauss_next = python_state
    return {"torch": torch_state,
            "numpy": {"kind": str(kind), "keys": torch.from_numpy(np.asarray(keys, np.int64)),
                      "position": int(position), "has_gauss": int(has_gauss),
                      "gauss": float(gauss)},
            "python": {"version": int(version), "internal": [int(i) for i in internal],
                       "gauss_next": gauss_next}}


def numpy_state(data: dict) -> tuple:
    """numpy's legacy RNG state from :func:`rng_state_data`'s ``numpy`` entry."""
    return (data["kind"], data["keys"].numpy().astype(np.uint32), data["position"],
            data["has_gauss"], data["gauss"])


def python_state(data: dict) -> tuple:
    """Python's ``random`` state from :func:`rng_state_data`'s ``python`` entry."""
    return data["version"], tuple(data["internal"]), data["gauss_next"]


def check_progress(checkpoint: dict, path: str | Path) -> None:
    """Raise :class:`BadFileError` naming ``path`` unless the checkpoint's progress (epoch,
    step, best score) and RNG state are what a run of pcal writes."""
    epochs = run_config(checkpoint, path).num_epochs
    for key, limit in (("epoch", epochs), ("step", None)):
        value = checkpoint[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 0 or \
                (limit is not None and value > limit):
            raise BadFileError(path, f"invalid checkpoint: {key} is {value!r}, not a whole "
                                     f"number 0..{limit if limit is not None else 'n'}")
    best = checkpoint.get("best_score", -math.inf)
    if isinstance(best, bool) or not isinstance(best, int | float) or best != best:
        raise BadFileError(path, f"invalid checkpoint: best_score is {best!r}")
    rng = checkpoint.get("rng")
    if not (isinstance(rng, dict) and isinstance(rng.get("torch"), torch.Tensor)
            and isinstance(rng.get("numpy"), dict) and isinstance(rng.get("python"), dict)
            and isinstance(rng["numpy"].get("keys"), torch.Tensor)
            and rng["numpy"]["keys"].shape == (624,)
            and isinstance(rng["python"].get("internal"), list)):
        raise BadFileError(path, "invalid checkpoint: its RNG state is not pcal's")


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
        raise BadFileError(path, f"its weights do not fit the network "
                                 f"({first_line(e)[:120]})") from None


def build_model(config: TrainConfig, num_classes: int) -> torch.nn.Module:
    """The network a config describes (4 input features: x, y, z, intensity; K or K + 1
    outputs)."""
    outputs = num_classes + (config.model.outputs == "k+1")
    options = asdict(config.model)
    return build_network(options.pop("name"), 4, outputs, options.pop("width"), **options)

"""Checkpoints: model, optimizer, scaler, progress, RNG states, config and task, as a plain dict."""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import torch

from pcal.errors import BadFileError, OptionError
from pcal.fileio import atomic_path
from pcal.nn.models import MODELS

FORMAT = 1
_KEYS = ("format", "config", "task", "model", "epoch", "step")


def save_checkpoint(path: str | Path, checkpoint: dict) -> None:
    """Write ``checkpoint`` with ``torch.save`` atomically (temp file + rename)."""
    with atomic_path(path) as tmp:
        torch.save({"format": FORMAT, **checkpoint}, tmp)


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
    return checkpoint


def build_model(config: dict, num_classes: int) -> torch.nn.Module:
    """The network a config describes (4 input features: x, y, z, intensity)."""
    return MODELS[config["model"]](4, num_classes, config["width"])


def model_from_checkpoint(checkpoint: dict, device: torch.device) -> torch.nn.Module:
    """The checkpoint's network with its weights, in eval mode on ``device``."""
    model = build_model(checkpoint["config"], len(checkpoint["task"]["class_names"]))
    model.load_state_dict(checkpoint["model"])
    return model.to(device).eval()


def check_same_classes(checkpoint_path: str | Path, checkpoint: dict,
                       class_names: list[str]) -> None:
    """Raise :class:`OptionError` if a checkpoint was trained for other classes."""
    trained = checkpoint["task"]["class_names"]
    if trained != class_names:
        raise OptionError(checkpoint_path, f"was trained for task {checkpoint['task']['task']} "
                                           f"with {len(trained)} classes; the data has "
                                           f"{len(class_names)} ({', '.join(class_names[:3])}...)")

"""A trained network ready for inference: its task, its training grid, logits to labels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from pcal.datasets.scan import Scan
from pcal.errors import OptionError
from pcal.train.checkpoint import Task, build_model, load_checkpoint, load_weights, run_config
from pcal.train.data import collate, voxelize_scan


def device_name(name: str) -> str:
    """``auto`` -> ``cuda`` where torch finds a CUDA device, else ``cpu``; other names as
    they are."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


def resolve_device(name: str) -> torch.device:
    """``torch.device(name)``; raises :class:`OptionError` where CUDA is asked for and absent.

    ``name`` is auto (:func:`device_name`), cpu, cuda or cuda:N (one process of several).
    """
    name = device_name(name)
    if name != "cpu" and name.split(":")[0] != "cuda":
        raise OptionError("--device", f"unknown device {name!r} (choose auto, cpu or cuda)")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise OptionError("--device", "cuda was asked for but torch finds no CUDA device "
                                      "(a CPU build of torch, or no GPU)")
    return torch.device(name)


def class_logits(outputs: torch.Tensor, num_classes: int) -> torch.Tensor:
    """(N, C) float32 logits of classes 1..C from a network's outputs: K of them, or K + 1
    with class 0 (ignored) first, which is dropped."""
    return (outputs[:, 1:] if outputs.shape[1] == num_classes + 1 else outputs).float()


def predicted_ids(scores: torch.Tensor | np.ndarray) -> np.ndarray:
    """(N,) int64 unified ids of the best class of (N, C) logits or probabilities of classes
    1..C (column c is id c + 1), as numpy on the CPU."""
    return torch.as_tensor(scores).argmax(1).cpu().numpy() + 1


class Predictor:
    """``model`` (predicting ``task``'s classes 1..C) on its training grid ``voxel_size``
    with its voxel features (``mean`` or ``first``, as it was trained).

    Every call runs the model in eval mode on one scan, without augmentation; a scan is a
    :class:`Scan` or raw (N, 4) points.
    """

    def __init__(self, model: torch.nn.Module, task: Task, voxel_size: float,
                 device: torch.device, voxel_features: str = "mean") -> None:
        self.model = model
        self.task = task
        self.voxel_size = voxel_size
        self.device = device
        self.voxel_features = voxel_features

    @classmethod
    def load(cls, path: str | Path, device: str = "auto",
             class_names: list[str] | None = None) -> Predictor:
        """The model of the checkpoint at ``path`` on ``device``; with ``class_names``, raises
        :class:`OptionError` where it was trained for other classes."""
        torch_device = resolve_device(device)
        checkpoint = load_checkpoint(path, device=str(torch_device))
        task = Task(**checkpoint["task"])
        if class_names is not None:
            task.check_same_classes(path, class_names)
        config = run_config(checkpoint, path)
        model = build_model(config, task.num_classes)
        load_weights(model, checkpoint, path)
        return cls(model.to(torch_device).eval(), task, config.data.voxel_size, torch_device,
                   config.data.voxel_features)

    @torch.no_grad()
    def logits(self, scan: Scan | np.ndarray) -> torch.Tensor:
        """(N, C) float32 logits, on the predictor's device."""
        points = scan.points if isinstance(scan, Scan) else scan
        batch = collate([voxelize_scan("scan", np.asarray(points), None, self.voxel_size,
                                       self.voxel_features)])
        self.model.eval()
        return class_logits(self.model(batch.inputs.to(self.device)), self.task.num_classes)

    def probabilities(self, scan: Scan | np.ndarray) -> np.ndarray:
        """(N, C) float32 softmax probabilities of classes 1..C (numpy, on the CPU)."""
        return torch.softmax(self.logits(scan), dim=1).cpu().numpy()

    def labels(self, scan: Scan | np.ndarray) -> np.ndarray:
        """(N,) int64 predicted unified ids 1..C."""
        return predicted_ids(self.logits(scan))

    def raw_labels(self, scan: Scan | np.ndarray) -> np.ndarray:
        """(N,) uint32 predicted raw ids of the dataset the model was trained on."""
        return self.task.raw_ids[self.labels(scan)]

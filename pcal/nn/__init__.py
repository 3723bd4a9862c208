"""Sparse convolution in plain PyTorch (CPU and CUDA, no compiled extension) and the networks."""

from __future__ import annotations

import importlib

#: The networks by name: their class in :mod:`pcal.nn.models`, imported when a network is
#: built, so that listing the names (as ``pcal --help`` does) does not load torch.
MODELS = {"minkunet": "MinkUNet", "spvcnn": "SPVCNN"}


def build_network(name: str, in_channels: int, num_classes: int, width: float = 1.0):
    """The network ``name`` (a key of :data:`MODELS`) as a new ``torch.nn.Module``."""
    models = importlib.import_module("pcal.nn.models")
    return getattr(models, MODELS[name])(in_channels, num_classes, width)

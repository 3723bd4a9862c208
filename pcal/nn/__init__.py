"""Sparse convolution in plain PyTorch (CPU and CUDA, no compiled extension) and the networks."""

from __future__ import annotations

import importlib
import inspect

#: The networks by name: their module in :mod:`pcal.nn` and class, imported when a network
#: is built, so that listing the names (as ``pcal --help`` does) does not load torch. Each
#: takes a batch of points (a :class:`pcal.nn.models.VoxelInput`) and returns per-point logits.
MODELS = {"minkunet": ("models", "MinkUNet"), "spvcnn": ("models", "SPVCNN"),
          "salsanext": ("range_view", "SalsaNext"), "polarnet": ("bev", "PolarNet")}


def build_network(name: str, in_channels: int, num_classes: int, width: float = 1.0,
                  **options):
    """The network ``name`` (a key of :data:`MODELS`) as a new ``torch.nn.Module``;
    ``options`` (e.g. a range image's ``range_rows``) go to the networks that take them."""
    module, cls = MODELS[name]
    network = getattr(importlib.import_module(f"pcal.nn.{module}"), cls)
    takes = inspect.signature(network).parameters
    return network(in_channels, num_classes, width,
                   **{k: v for k, v in options.items() if k in takes})

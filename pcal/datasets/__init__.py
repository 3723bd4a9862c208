"""Readers and writers of native LiDAR dataset formats, the unified layout, and class maps."""

from pcal.datasets.scan import Scan
from pcal.datasets.unified import UnifiedDataset

__all__ = ["Scan", "UnifiedDataset"]

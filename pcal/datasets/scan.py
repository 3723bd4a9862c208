"""The unified scan: float32 (N, 4) points (x, y, z, intensity in [0, 1]) and optional labels."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pcal.errors import BadFileError


@dataclass(frozen=True)
class Scan:
    """One LiDAR scan in the unified space.

    ``scan_id`` is ``"SEQUENCE/NNNNNN"``; ``labels`` hold unified train ids (0 = ignored).
    """

    scan_id: str
    points: np.ndarray
    labels: np.ndarray | None = None

    @property
    def num_points(self) -> int:
        """Number of points N."""
        return len(self.points)


#: The largest coordinate pcal takes, in metres (LiDAR reaches a few hundred): every voxel key
#: of a grid down to 0.01 m stays in range.
MAX_COORDINATE = 1000.0


def check_points(path: str | Path, points: np.ndarray) -> None:
    """Raise :class:`BadFileError` naming ``path`` if a scan is empty, has NaN / inf
    coordinates or intensities (column 3, where given), or a coordinate beyond
    +-:data:`MAX_COORDINATE` m."""
    if len(points) == 0:
        raise BadFileError(path, "empty scan (0 points)")
    if _plausible(points):  # the common case, cheaply: a scan loads on every training step
        return
    xyz = points[:, :3]
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise BadFileError(
            path, f"{len(bad)} points have NaN or inf coordinates (first at point {bad[0]})"
        )
    far = np.abs(xyz).max(axis=1) > MAX_COORDINATE
    if far.any():
        bad = np.flatnonzero(far)
        raise BadFileError(path, f"{len(bad)} points lie beyond +-{MAX_COORDINATE:g} m (first "
                                 f"at point {bad[0]}: {xyz[bad[0]].tolist()})")
    if points.shape[1] > 3 and not np.isfinite(points[:, 3]).all():
        bad = np.flatnonzero(~np.isfinite(points[:, 3]))
        raise BadFileError(path, f"{len(bad)} points have NaN or inf intensity (first at point "
                                 f"{bad[0]})")


def _plausible(points: np.ndarray) -> bool:
    """A sufficient test, one min and one max over all values: every value finite and within
    +-MAX_COORDINATE (NaN propagates through both; intensities lie well inside the bound)."""
    return bool(points.min() >= -MAX_COORDINATE and points.max() <= MAX_COORDINATE)


def check_labels(path: str | Path, labels: np.ndarray, num_classes: int) -> None:
    """Raise :class:`BadFileError` if a unified label lies outside 0..``num_classes``."""
    top = int(labels.max(initial=0))
    if top > num_classes:
        raise BadFileError(path, f"holds label {top} outside the task's 0..{num_classes} (was "
                                 "it converted with another task?)")


def check_label_count(path: str | Path, labels: int, points: int) -> None:
    """Raise :class:`BadFileError` if a label file's point count differs from its scan's."""
    if labels != points:
        raise BadFileError(path, f"has {labels} labels but its scan has {points} points")

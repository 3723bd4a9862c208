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


def check_points(path: str | Path, xyz: np.ndarray) -> None:
    """Raise :class:`BadFileError` naming ``path`` if a scan is empty or has NaN / inf points."""
    if len(xyz) == 0:
        raise BadFileError(path, "empty scan (0 points)")
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise BadFileError(
            path, f"{len(bad)} points have NaN or inf coordinates (first at point {bad[0]})"
        )


def check_label_count(path: str | Path, labels: int, points: int) -> None:
    """Raise :class:`BadFileError` if a label file's point count differs from its scan's."""
    if labels != points:
        raise BadFileError(path, f"has {labels} labels but its scan has {points} points")

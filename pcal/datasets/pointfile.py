"""Unlabelled scans for inference: ``.bin`` (x4 or x5), ``.ply``, ``.pcd`` and ``.npy``."""

from __future__ import annotations

import os
import re
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from pcal.datasets.binfiles import file_size, read_records
from pcal.datasets.scan import check_points
from pcal.errors import BadFileError, first_line, warn
from pcal.fileio import NUMPY_READ_ERRORS

SUFFIXES = (".bin", ".ply", ".pcd", ".npy")


def _bin_columns(path: Path, columns: int | None) -> int:
    """4 (KITTI) or 5 (nuScenes ``.pcd.bin``) float32 columns per point."""
    if columns is not None:
        return columns
    size = file_size(path)
    fits = [c for c in (4, 5) if size % (4 * c) == 0]
    if len(fits) == 1:
        return fits[0]
    if not fits:
        raise BadFileError(path, f"size {size} bytes is neither a multiple of 16 (x, y, z, "
                                 "intensity) nor of 20 (x, y, z, intensity, ring)")
    return 5 if path.name.endswith(".pcd.bin") else 4


#: The header lines read at most to find a PLY's vertex properties or a PCD's fields.
HEADER_LINES = 200


def _header_fields(path: Path) -> set[str] | None:
    """The names of a PLY's vertex properties or a PCD's FIELDS, from its text header; None
    where the header does not say (Open3D's parser then has the last word)."""
    fields: set[str] = set()
    in_vertex = False
    with open(path, "rb") as f:
        for _, raw in zip(range(HEADER_LINES), f):
            words = raw.decode("latin-1").split()
            if not words:
                continue
            if words[0] in ("end_header", "DATA"):
                return fields
            if words[0] == "FIELDS":
                fields.update(words[1:])
            elif words[0] == "element":
                in_vertex = words[1:2] == ["vertex"]
            elif words[0] == "property" and in_vertex:
                fields.add(words[-1])
    return None


def _read_open3d(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    import open3d as o3d  # heavy import, only for PLY / PCD

    fields = _header_fields(path)
    if fields is not None and (missing := [c for c in "xyz" if c not in fields]):
        raise BadFileError(path, f"its header declares no {', '.join(missing)} coordinate "
                                 "(Open3D would read garbage in its place)")

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    with _native_stderr() as said:
        try:
            cloud = o3d.t.io.read_point_cloud(str(path))
        except RuntimeError as e:  # Open3D's own errors, e.g. a PCD of an unknown TYPE
            said.append(re.sub(r"\x1b\[[0-9;]*m", "", str(e)).strip().rsplit(": ", 1)[-1])
    if said:  # the PLY / PCD parsers print their errors and go on with what they have
        raise BadFileError(path, f"Open3D could not read it ({said[0]})")
    if "positions" not in cloud.point:
        raise BadFileError(path, "Open3D read no points (unreadable or empty point cloud)")
    xyz = cloud.point.positions.numpy()
    intensity = cloud.point.intensity.numpy().reshape(-1) if "intensity" in cloud.point else None
    return xyz, intensity


@contextmanager
def _native_stderr() -> Iterator[list[str]]:
    """Catch what native code writes to file descriptor 2 during the block (Open3D's parsers
    print there), instead of letting it break pcal's one-line errors; yields a list that
    holds the lines written once the block ends."""
    sys.stderr.flush()
    lines: list[str] = []
    saved = os.dup(2)
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            text = capture.read().decode(errors="replace")
            lines.extend(line.strip() for line in text.splitlines() if line.strip())


#: Warn where more than this share of a scan's points lie at (0, 0, 0).
ORIGIN_SHARE = 0.1
#: Warn where more than this share of a .bin's values are tiny non-zero floats (subnormal):
#: integers, such as a .label file's, read as float32.
SUBNORMAL_SHARE = 0.5


def oddities(xyz: np.ndarray, intensity: np.ndarray | None) -> dict[str, str]:
    """What makes a scan that reads probably not what was meant, kind -> message:
    ``integers`` (a file of integers read as floats, a ``.label`` renamed ``.bin``),
    ``origin`` (many points at the origin: no-return points), ``no-intensity``.

    Examples
    --------
    >>> sorted(oddities(np.zeros((4, 3), np.float32), None))
    ['no-intensity', 'origin']
    """
    xyz = np.asarray(xyz)
    if not len(xyz):
        return {}
    values = np.abs(xyz.astype(np.float32, copy=False))
    subnormal = float(((values > 0) & (values < np.finfo(np.float32).tiny)).mean())
    if subnormal > SUBNORMAL_SHARE:
        return {"integers": f"{100 * subnormal:.0f}% of its values are tiny non-zero floats: "
                            "integers read as float32, such as a .label file named .bin?"}
    found = {}
    at_origin = float(np.all(xyz == 0, axis=1).mean())
    if at_origin > ORIGIN_SHARE:
        found["origin"] = (f"{100 * at_origin:.0f}% of its points lie at (0, 0, 0), no-return "
                           "points of the sensor? They are kept")
    if intensity is None:
        found["no-intensity"] = ("has no intensity channel: every point gets intensity 0, "
                                 "which a model trained with intensity has not seen")
    return found


def warn_if_odd(path: Path, xyz: np.ndarray, intensity: np.ndarray | None) -> None:
    """Warn (:func:`pcal.errors.warn`) of each of the scan's :func:`oddities`."""
    for message in oddities(xyz, intensity).values():
        warn(path, message)


def _read_npy(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        array = np.load(path, mmap_mode="r", allow_pickle=False)
    except NUMPY_READ_ERRORS as e:
        raise BadFileError(path, f"not a readable .npy array ({first_line(e)})") from None
    if array.dtype.kind not in "fiu":
        raise BadFileError(path, f"expected numbers, got an array of {array.dtype}")
    if array.ndim != 2 or array.shape[1] < 3:
        raise BadFileError(path, f"expected an (N, 3+) array, got shape {array.shape}")
    return array[:, :3], array[:, 3] if array.shape[1] > 3 else None


def read_point_file(path: str | Path, columns: int | None = None,
                    intensity_scale: float | None = None) -> np.ndarray:
    """Read an unlabelled scan as float32 (N, 4): x, y, z and intensity in [0, 1].

    ``columns`` forces the float32 columns of a ``.bin`` (else 4 or 5 from its size and name).
    ``intensity_scale`` multiplies intensity; None means 1 when all values are <= 1, else 1/255.
    A scan with no intensity gets 0.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "scan.npy"
    >>> np.save(p, np.array([[1.0, 2.0, 3.0, 128.0]]))
    >>> read_point_file(p).tolist()
    [[1.0, 2.0, 3.0, 0.501960813999176]]
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        records = read_records(path, np.float32, _bin_columns(path, columns))
        xyz, intensity = records[:, :3], records[:, 3]
    elif suffix in (".ply", ".pcd"):
        file_size(path)
        xyz, intensity = _read_open3d(path)
    elif suffix == ".npy":
        xyz, intensity = _read_npy(path)
    else:
        raise BadFileError(path, f"unknown point file type {suffix!r} "
                                 f"(pcal reads {', '.join(SUFFIXES)})")
    check_points(path, xyz if intensity is None else np.column_stack([xyz, intensity]))
    warn_if_odd(path, xyz, intensity)
    points = np.zeros((len(xyz), 4), dtype=np.float32)
    points[:, :3] = xyz
    if intensity is not None:
        if intensity_scale is None:
            intensity_scale = 1.0 if float(np.max(intensity)) <= 1.0 else 1.0 / 255.0
        points[:, 3] = np.clip(np.asarray(intensity, dtype=np.float32) * intensity_scale, 0, 1)
    return points

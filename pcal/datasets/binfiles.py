"""Memory-mapped reads of the raw binary files LiDAR datasets use (``.bin``, ``.label``)."""

from __future__ import annotations

import os
from pathlib import Path
from stat import S_ISREG

import numpy as np

from pcal.errors import BadFileError


def file_size(path: Path) -> int:
    """Size of ``path`` in bytes; raises :class:`BadFileError` if it cannot be read."""
    try:
        stat = os.stat(path)
    except FileNotFoundError:
        raise BadFileError(path, "no such file") from None
    except OSError as e:
        raise BadFileError(path, f"cannot read ({e.strerror})") from None
    if not S_ISREG(stat.st_mode):
        raise BadFileError(path, "is not a file (a folder or a device in its place)")
    return stat.st_size


def record_count(path: Path, dtype: np.dtype | type, columns: int = 1) -> int:
    """Number of records of ``columns`` x ``dtype`` in ``path``, checking the size fits."""
    record = np.dtype(dtype).itemsize * columns
    size = file_size(path)
    if size % record:
        raise BadFileError(
            path,
            f"size {size} bytes is not a multiple of the {record}-byte record "
            f"({columns} x {np.dtype(dtype).name})",
        )
    return size // record


def read_records(path: str | Path, dtype: np.dtype | type, columns: int = 1) -> np.ndarray:
    """Map ``path`` read-only as an ``(n, columns)`` array (``(n,)`` when ``columns == 1``).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "x.bin"
    >>> np.arange(8, dtype=np.float32).tofile(p)
    >>> read_records(p, np.float32, 4).shape
    (2, 4)
    """
    path = Path(path)
    n = record_count(path, dtype, columns)
    shape = (n,) if columns == 1 else (n, columns)
    if n == 0:
        return np.empty(shape, dtype=dtype)
    try:
        return np.memmap(path, dtype=dtype, mode="r", shape=shape)
    except OSError as e:
        raise BadFileError(path, f"cannot read ({e.strerror})") from None

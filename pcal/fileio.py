"""Atomic file writes (a temporary file beside the target, then a rename) and exclusive locks.

A failed write raises :class:`~pcal.errors.WriteError` naming the target, never the temporary
file, and leaves the target as it was.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import sys
import tempfile
import tokenize
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import yaml

from pcal.errors import BadFileError, BusyError, PcalError, WriteError, os_reason

#: What ``np.load`` raises for a damaged .npy / .npz (a bad header is parsed as Python
#: tokens, a bad archive member fails in zip or zlib).
NUMPY_READ_ERRORS = (OSError, ValueError, SyntaxError, EOFError, tokenize.TokenError,
                     NotImplementedError, KeyError, zipfile.BadZipFile, zlib.error)


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# Files get the mode ``open`` would give them (mkstemp alone makes them 0600).
_FILE_MODE = 0o666 & ~_read_umask()


def _temp_beside(path: Path) -> Path:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # the temporary name keeps the suffix: writers such as Open3D choose the format by it
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.",
                                    suffix=f".tmp{path.suffix}")
    except OSError as e:
        raise WriteError.of(path, e) from None
    os.fchmod(fd, _FILE_MODE)
    os.close(fd)
    return Path(name)


#: The names :func:`_temp_beside` gives (".NAME.RANDOM.tmp.SUFFIX"), and the like.
_TEMP_NAME = re.compile(r"\..+\.tmp(\.[A-Za-z0-9]+)?")


def remove_leftover_temps(root: str | Path) -> int:
    """Delete the temporary files of atomic writes under ``root`` that a killed process left
    (call it holding the folder's lock, so that no write is under way); returns how many."""
    leftovers = [p for p in Path(root).rglob(".*.tmp*") if _TEMP_NAME.fullmatch(p.name)
                 and p.is_file()]
    for path in leftovers:
        path.unlink(missing_ok=True)
    return len(leftovers)


def atomic_write_bytes(path: str | Path, data: bytes, *, fsync: bool = False) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the whole new one.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
    >>> atomic_write_bytes(p, b"hello")
    >>> p.read_bytes()
    b'hello'
    """
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        if fsync:
            f.flush()
            os.fsync(f.fileno())


def atomic_write_text(path: str | Path, text: str, *, fsync: bool = False) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"), fsync=fsync)


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed to ``path`` when the block ends
    without an error, removed otherwise. An OSError of the block or the rename becomes a
    :class:`~pcal.errors.WriteError` naming ``path``."""
    path = Path(path)
    tmp = _temp_beside(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise WriteError.of(path, e) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def hard_link(source: str | Path, path: str | Path) -> bool:
    """Make ``path`` a hard link of ``source`` (atomically: a link beside it, then a rename);
    False, with nothing made, where the file system cannot (another device, no links)."""
    path = Path(path)
    tmp = _temp_beside(path)
    tmp.unlink()
    try:
        os.link(source, tmp)
    except OSError:
        return False
    try:
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise WriteError.of(path, e) from None
    return True


def atomic_write_array(path: str | Path, array: np.ndarray) -> None:
    """Write ``array`` as raw C-order bytes (``ndarray.tofile``) atomically."""
    with atomic_path(path) as tmp:
        np.ascontiguousarray(array).tofile(tmp)


def lock_path(path: str | Path) -> Path:
    """The lock file of ``path``: ``.NAME.lock`` beside its real path. It names the process
    that holds the lock (and is the lock itself for :func:`exclusive_beside`)."""
    path = Path(path).resolve()
    return path.parent / f".{path.name}.lock"


@contextmanager
def exclusive(path: str | Path) -> Iterator[None]:
    """Hold the exclusive lock of folder ``path`` (made where missing, and removed again
    where it was made and is still empty at the end).

    The lock is the operating system's ``flock`` on a descriptor of the folder itself, at its
    real path: a symlink to it, a path with ``..`` or a bind path take one lock, deleting a
    file cannot release it, and a killed holder releases it. Raises
    :class:`~pcal.errors.BusyError` naming ``path`` and the holding process (from
    :func:`lock_path`) where another holds it. Not reentrant: a process takes each lock once.
    """
    real = Path(path).resolve()
    made = not real.exists()
    try:
        fd = _locked(real, path, folder=True)  # makes the folder where missing
    except OSError as e:
        raise WriteError(path, f"cannot take its lock: {os_reason(e)}") from None
    try:
        with _holder_note(path, lock_path(real)):
            yield
    finally:
        if made:
            with contextlib.suppress(OSError):
                real.rmdir()  # only where empty: a run that wrote nothing leaves nothing
        os.close(fd)


@contextmanager
def exclusive_beside(path: str | Path) -> Iterator[None]:
    """Hold the exclusive lock of ``path`` as a ``flock`` on its lock file
    (:func:`lock_path`), for an output that is replaced whole (a conversion swaps in a new
    folder, which a lock on the folder itself would not cover). Raises
    :class:`~pcal.errors.BusyError` as :func:`exclusive` does."""
    lock = lock_path(path)
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
        fd = _locked(lock, path, folder=False)
    except OSError as e:
        raise WriteError(path, f"cannot take its lock: {os_reason(e)}") from None
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, _holder().encode(), 0)
        yield
    finally:
        lock.unlink(missing_ok=True)  # still holding it: a waiting process sees a new file
        os.close(fd)


@contextmanager
def _holder_note(path: str | Path, note: Path) -> Iterator[None]:
    """Write who holds the lock of ``path`` to ``note`` for the block (a full disk is an
    error naming ``path``)."""
    try:
        atomic_write_text(note, _holder())
    except WriteError as e:
        raise WriteError(path, f"cannot take its lock ({e.reason})") from None
    try:
        yield
    finally:
        note.unlink(missing_ok=True)


def _holder() -> str:
    """Who this process is, for a lock's note: ``process PID (COMMAND)``."""
    return f"process {os.getpid()} ({' '.join([Path(sys.argv[0]).name, *sys.argv[1:]])})"


def _locked(target: Path, path: str | Path, folder: bool) -> int:
    """A descriptor of ``target`` (a folder, or a lock file made where missing) holding its
    flock; retried where ``target`` was removed or replaced while we waited."""
    while True:
        if folder:
            target.mkdir(parents=True, exist_ok=True)
            fd = os.open(target, os.O_RDONLY | os.O_DIRECTORY)
        else:
            fd = os.open(target, os.O_RDWR | os.O_CREAT, _FILE_MODE)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            try:
                holder = lock_path(path).read_text(errors="replace").strip()
            except OSError:
                holder = ""
            raise BusyError(path, f"in use by {holder or 'another process'}; wait for it to "
                                  "finish") from None
        try:
            if os.stat(target).st_ino == os.fstat(fd).st_ino:
                return fd
        except FileNotFoundError:
            pass
        os.close(fd)


def read_text(path: str | Path) -> str:
    """The UTF-8 text of ``path``; raises :class:`~pcal.errors.BadFileError` naming it where it
    cannot be read or is not UTF-8."""
    try:
        return Path(path).read_bytes().decode("utf-8")
    except OSError as e:
        raise BadFileError(path, f"cannot read ({e.strerror or e})") from None
    except UnicodeDecodeError as e:
        raise BadFileError(path, f"not UTF-8 text (byte {e.object[e.start]:#04x} at offset "
                                 f"{e.start})") from None


class _NoAliasLoader(yaml.SafeLoader):
    """YAML's safe loader without aliases (``*name``): a document of a few lines cannot
    stand for billions of nodes."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(None, None, "aliases (*name) are not allowed",
                                              event.start_mark)
        return super().compose_node(parent, index)


def parse_json(path: str | Path, text: str, error: type[PcalError] = BadFileError):
    """The JSON document ``text`` of ``path``; raises ``error`` naming ``path`` where it is
    not valid JSON or is nested too deeply to read."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise error(path, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    except RecursionError:
        raise error(path, "not valid JSON here (nested too deeply)") from None


def parse_yaml(path: str | Path, text: str, error: type[PcalError] = BadFileError):
    """The YAML document ``text`` of ``path`` (safe, no aliases); raises ``error`` naming
    ``path`` where it is not valid YAML or is nested too deeply to read."""
    try:
        return yaml.load(text, Loader=_NoAliasLoader)
    except yaml.YAMLError as e:
        raise error(path, f"not valid YAML ({str(e).splitlines()[0]})") from None
    except RecursionError:
        raise error(path, "not valid YAML here (nested too deeply)") from None

"""Errors that name the file (or option) at fault and the problem.

The CLI prints ``str(error)`` as one line and exits with code 2.
"""

from __future__ import annotations

import errno
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


class PcalError(Exception):
    """A problem with user input: ``where`` is a path or an option name."""

    def __init__(self, where: str | Path, reason: str) -> None:
        super().__init__(f"{where}: {reason}")
        self.where = str(where)
        self.reason = reason


class BadFileError(PcalError):
    """A data file is missing, unreadable or malformed."""


class ManifestError(PcalError):
    """A converted dataset's ``pcal.yaml`` is missing or invalid."""


class OptionError(PcalError):
    """An option has a value pcal does not know (format, task, side, ...)."""


class BusyError(PcalError):
    """Another process holds the lock of a label store, run folder or conversion."""


class WriteError(PcalError):
    """A file could not be written (disk full, no permission, a folder in the way)."""

    @classmethod
    def of(cls, path: str | Path, error: OSError) -> WriteError:
        """The error of writing ``path`` that raised ``error``, said in words."""
        return cls(path, f"cannot write: {os_reason(error)}")


class PcalWarning(UserWarning):
    """An input pcal can use but that is probably not what was meant (a wrong format, a file
    of another kind); the CLI prints it as one ``pcal: warning:`` line."""


def warn(where: str | Path, reason: str) -> None:
    """Warn, naming the file (or option) ``where`` and the ``reason``."""
    warnings.warn(PcalWarning(f"{where}: {reason}"), stacklevel=2)


def first_line(error: BaseException) -> str:
    """The first line of an exception's message, or its type's name where it has none (for a
    reason quoted in one line)."""
    text = str(error)
    return text.splitlines()[0] if text else type(error).__name__


#: numpy's ``tofile`` on a full disk says only this (no errno).
_SHORT_WRITE = re.compile(r"\d+ requested and \d+ written")


def os_reason(error: OSError) -> str:
    """What an OSError means, in lower-case words ("no space left on device (the disk is
    full)", "permission denied", ...)."""
    reason = error.strerror or str(error)
    if error.errno == errno.ENOSPC or _SHORT_WRITE.fullmatch(reason):
        return "no space left on device (the disk is full)"
    return reason[:1].lower() + reason[1:]


def lookup(registry: Mapping[str, T], name: str, option: str, what: str) -> T:
    """``registry[name]``; raises :class:`OptionError` naming ``option`` and the choices for an
    unknown ``name`` (``what`` it is: "task", "sensor", ...).

    Examples
    --------
    >>> lookup({"a": 1}, "b", "--letter", "letter")
    Traceback (most recent call last):
    ...
    pcal.errors.OptionError: --letter: unknown letter 'b' (choose from a)
    """
    try:
        return registry[name]
    except KeyError:
        raise OptionError(option, f"unknown {what} {name!r} (choose from "
                                  f"{', '.join(registry)})") from None


def check_seed(seed: int, option: str = "--seed") -> int:
    """``seed`` if it can seed numpy's generators (a non-negative integer); else raises
    :class:`OptionError` naming ``option``."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise OptionError(option, f"must be a whole number 0 or more, got {seed!r}")
    return seed

"""Errors that name the file (or option) at fault and the problem.

The CLI prints ``str(error)`` as one line and exits with code 2.
"""

from __future__ import annotations

from pathlib import Path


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

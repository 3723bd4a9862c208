"""What every command shares: consoles and the one-line error exit."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

from pcal.errors import PcalError

console = Console()

#: Exit code of a command given bad input.
EXIT_BAD_INPUT = 2


def fail(message: str) -> typer.Exit:
    """Print ``pcal: error: message`` as one line on stderr; return the exit to raise."""
    print(f"pcal: error: {message}", file=sys.stderr)
    return typer.Exit(EXIT_BAD_INPUT)


def reports_errors(command: Callable) -> Callable:
    """Turn :class:`PcalError` and OS errors raised by ``command`` into one line and exit 2."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except PcalError as e:
            raise fail(str(e)) from None
        except OSError as e:
            raise fail(f"{e.filename or ''}: {e.strerror or e}") from None

    return wrapper


def listed(names) -> str:
    """Names for a help text: ``"a, b or c"``."""
    names = list(names)
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def split_list(value: str | None) -> list[str] | None:
    """``"00,01"`` -> ``["00", "01"]``; None stays None."""
    if value is None:
        return None
    return [part.strip() for part in value.split(",") if part.strip()]


def counting_progress(what: str, total: int) -> tuple[Progress, Callable[[], None]]:
    """A transient ``what [bar] n/total`` progress bar and the function that advances it."""
    progress = Progress(TextColumn(what), BarColumn(), MofNCompleteColumn(), console=console,
                        transient=True)
    bar = progress.add_task(what, total=total)
    return progress, lambda: progress.advance(bar)

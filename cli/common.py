"""What every command shares: consoles and the one-line error exit."""

from __future__ import annotations

import contextlib
import functools
import sys
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
from typer.core import TyperGroup

from pcal.errors import PcalError, PcalWarning, os_reason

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
            raise fail(f"{e.filename}: {os_reason(e)}" if e.filename else os_reason(e)) from None

    return wrapper


#: ``--data``, ``--scan`` and ``--store`` as most commands take them.
DATA = Annotated[Path, typer.Option(help="Converted dataset. E.g. --data kitti_u.")]
SCAN = Annotated[str, typer.Option(help="Scan id SS/NNNNNN. E.g. --scan 00/000000.")]
STORE = Annotated[Path, typer.Option(help="Label store folder. E.g. --store labels.")]


#: ``--point-cap`` of pcal select and pcal train.
POINT_CAP = Annotated[str, typer.Option(help="Points of a voxel scored and labelled: all, "
                                        "auto (the official code: the 99th-percentile "
                                        "voxel's count, at most 100), or a number, each "
                                        "voxel's first points. E.g. --point-cap auto.")]


def listed(names) -> str:
    """Names for a help text: ``"a, b or c"``."""
    names = list(names)
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


#: Click's UsageError as Typer raises it (recent Typers bundle their own Click).
UsageError = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "UsageError")


class OneLineErrors(TyperGroup):
    """The app's command group: a usage error (an unknown option, a missing or malformed value,
    a number out of range) is one line and exit 2, like every other bad input, instead of
    Click's box."""

    def main(self, *args, standalone_mode: bool = True, **kwargs):
        """Run the command line; one line on stderr for a usage error and for each kind of
        warning of pcal's."""
        _untyped_flags(self)
        with one_line_warnings():
            return self._main(*args, standalone_mode=standalone_mode, **kwargs)

    def _main(self, *args, standalone_mode: bool = True, **kwargs):
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            code = super().main(*args, standalone_mode=False, **kwargs)
        except UsageError as e:
            if type(e).__name__ == "NoArgsIsHelpError":  # plain `pcal`: the help
                print(e.ctx.get_help())
                sys.exit(0)
            command = f" (see {e.ctx.command_path} --help)" if e.ctx is not None else ""
            print(f"pcal: error: {' '.join(e.format_message().split())}{command}",
                  file=sys.stderr)
            sys.exit(EXIT_BAD_INPUT)
        except typer.Abort:
            print("pcal: aborted", file=sys.stderr)
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)


@contextlib.contextmanager
def one_line_warnings() -> Iterator[None]:
    """Print each :class:`PcalWarning` as ``pcal: warning: FILE: reason`` on stderr, the first
    of each reason only (a folder of 4,500 scans without intensity warns once); other
    warnings as Python prints them."""
    seen: set[str] = set()
    with warnings.catch_warnings():
        warnings.simplefilter("always", PcalWarning)
        default = warnings.showwarning

        def show(message, category, *args, **kwargs):
            if not issubclass(category, PcalWarning):
                return default(message, category, *args, **kwargs)
            reason = str(message).split(": ", 1)[-1]
            if reason not in seen:
                seen.add(reason)
                print(f"pcal: warning: {message}", file=sys.stderr)
            return None

        warnings.showwarning = show
        yield


def _untyped_flags(command) -> None:
    """No ``<bool>`` beside a flag in ``command``'s help and its subcommands' (a flag takes no
    value), ``--help`` included."""
    for param in command.params:
        if getattr(param, "is_flag", False):
            param.metavar = ""
    if not getattr(command, "_untyped_help", False):
        help_option = command.get_help_option

        def untyped_help(ctx, make=help_option):
            option = make(ctx)
            if option is not None:
                option.metavar = ""
            return option

        command.get_help_option, command._untyped_help = untyped_help, True
    for sub in getattr(command, "commands", {}).values():
        _untyped_flags(sub)


def counted(count: int, noun: str) -> str:
    """``"1 scan"``, ``"12,000 scans"``: the count and the noun, plural where it is not 1."""
    return f"{count:,} {noun}{'' if count == 1 else 's'}"


def split_list(value: str | None) -> list[str] | None:
    """``"00,01"`` -> ``["00", "01"]``; None stays None."""
    if value is None:
        return None
    return [part.strip() for part in value.split(",") if part.strip()]


def counting_progress(what: str, total: int) -> tuple[Progress, Callable[[], None]]:
    """A transient ``what [bar] n/total`` progress bar and the function that advances it; off a
    terminal (a log file), where the bar shows nothing, one line ``what (total) ...`` instead."""
    if not console.is_terminal:
        console.print(f"{what} ({total:,}) ...")
    progress = Progress(TextColumn(what), BarColumn(), MofNCompleteColumn(), console=console,
                        transient=True)
    bar = progress.add_task(what, total=total)
    return progress, lambda: progress.advance(bar)

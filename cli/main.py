"""Entry point: ``pcal = cli.main:app``."""

from __future__ import annotations

from typing import Annotated

import typer

import pcal
from cli import data, demo, experiment, render, select, sim, train
from cli.common import OneLineErrors, fail
from pcal import threads
from pcal.errors import PcalError

app = typer.Typer(
    name="pcal",
    cls=OneLineErrors,
    help="pcal: voxel-centric active learning for LiDAR semantic segmentation.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)


def _print_version(asked: bool) -> None:
    if asked:
        from pcal.nn import kernels

        print(f"pcal {pcal.__version__}; sparse convolution: {kernels.status()[1]}")
        raise typer.Exit()


@app.callback()
def _every_command(
    version: Annotated[bool, typer.Option(
        "--version", callback=_print_version, is_eager=True,
        help="Print pcal's version and which sparse-convolution path runs (the compiled "
             "kernel or pure torch), and exit.")] = False,
    threads_: Annotated[str, typer.Option(
        "--threads", envvar="PCAL_THREADS",
        help="Compute threads: auto (the cores that no other process keeps busy, counted "
             "at the start) or a number; the same number reproduces a run bit for bit. "
             "E.g. pcal --threads 1 train ...")] = "auto",
) -> None:
    try:
        threads.use(threads_)
    except PcalError as e:
        raise fail(str(e)) from None


app.add_typer(data.app)
app.add_typer(sim.app)
app.add_typer(train.app)
app.add_typer(select.app)
app.add_typer(render.app)
app.add_typer(demo.app)
app.add_typer(experiment.app)

if __name__ == "__main__":
    app()

"""Entry point: ``pcal = cli.main:app``."""

from __future__ import annotations

import typer

from cli import data, demo, render, select, sim, train
from cli.common import OneLineErrors

app = typer.Typer(
    name="pcal",
    cls=OneLineErrors,
    help="pcal: voxel-centric active learning for LiDAR semantic segmentation.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)
app.add_typer(data.app)
app.add_typer(sim.app)
app.add_typer(train.app)
app.add_typer(select.app)
app.add_typer(render.app)
app.add_typer(demo.app)

if __name__ == "__main__":
    app()

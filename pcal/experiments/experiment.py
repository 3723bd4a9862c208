"""An experiment: cells x seeds on one task's converted source and target, each run's
training config (the official recipe, the experiment's config over it, the cell over that),
and where its run folder and result file are.

An experiment's config file (``pcal experiment --config FILE``, YAML) holds flat training
options (the names of ``pcal train``'s options, ``_`` for ``-``) at three levels, each over
the one before, and the recipe family::

    model: minkunet                       # recipes of pcal/configs/MODEL/TASK/
    options: {width: 0.25, voxel_size: 0.2, batch_size: 2}     # every run
    settings:                             # every run of a setting
      asfda: {finetune_lr_factor: 0.1}
    variants:                             # a cell's +VARIANT
      official-lr: {finetune_lr_factor: 1.0}
      long: {epochs: 100}
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from pcal.errors import BadFileError, OptionError
from pcal.experiments.cells import Cell
from pcal.experiments.recipes import RUN_OPTIONS, recipe_names, recipe_options
from pcal.fileio import parse_yaml, read_text
from pcal.schema import from_dict
from pcal.train.checkpoint import LAST
from pcal.train.config import OPTIONS, SETTINGS, TrainConfig


@dataclass(frozen=True)
class ExperimentConfig:
    """The recipe family (``model``) and the options set over its recipes: for every run,
    per setting, per variant (see the module's docstring)."""

    model: str = "minkunet"
    options: dict = field(default_factory=dict)
    settings: dict[str, dict] = field(default_factory=dict)
    variants: dict[str, dict] = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path | None) -> ExperimentConfig:
        """The config in YAML file ``path`` (None: the official recipes as they are);
        raises :class:`BadFileError` naming the file and the bad key."""
        if path is None:
            return cls()
        if not path.is_file():
            raise BadFileError(path, "no such experiment config (a YAML file)")
        config = from_dict(cls, parse_yaml(path, read_text(path)) or {}, path,
                           "experiment config", BadFileError)
        config.check(path)
        return config

    def check(self, path: Path | str) -> None:
        """Raise :class:`BadFileError` naming ``path`` for an unknown setting or option."""
        if unknown := sorted(set(self.settings) - set(SETTINGS)):
            raise BadFileError(path, f"settings: unknown setting {unknown[0]!r} (choose from "
                                     f"{', '.join(SETTINGS)})")
        for where, options in (("options", self.options),
                               *((f"settings.{k}", v) for k, v in self.settings.items()),
                               *((f"variants.{k}", v) for k, v in self.variants.items())):
            for name in options:
                if name not in OPTIONS or name in RUN_OPTIONS:
                    raise BadFileError(path, f"{where}: {name!r} is not a training option "
                                             "an experiment sets (see pcal train --help)")

    def options_of(self, cell: Cell) -> dict:
        """The options this config sets for ``cell``: every run's, its setting's, its
        variant's; raises :class:`OptionError` for a variant it does not define."""
        if cell.variant is not None and cell.variant not in self.variants:
            defined = ", ".join(self.variants) or "none: give --config FILE with variants"
            raise OptionError("--cells", f"{cell.name}: no variant {cell.variant!r} (defined: "
                                         f"{defined})")
        return {**self.options, **self.settings.get(cell.setting, {}),
                **self.variants.get(cell.variant, {})}


@dataclass(frozen=True, order=True)
class Run:
    """One cell at one seed."""

    seed: int
    cell: Cell

    @property
    def title(self) -> str:
        return f"{self.cell.title} seed {self.seed}"


@dataclass(frozen=True)
class Experiment:
    """``cells`` x ``seeds`` of ``task`` (a class map, which names the recipes) on the
    converted ``target`` and ``source``, run in ``out/runs/seedN/CELL``, each result in
    ``results/CELL/seedN.json`` (``results`` default: ``out/results``)."""

    task: str
    target: Path
    source: Path | None
    out: Path
    cells: tuple[Cell, ...]
    seeds: tuple[int, ...] = (0,)
    config: ExperimentConfig = field(default_factory=ExperimentConfig)
    device: str = "auto"
    results: Path | None = None

    def runs(self) -> list[Run]:
        """Every run in the order made: per seed, each cell after the cell it starts from
        (Source-only, added where only a cell that starts from it is asked for)."""
        runs: list[Run] = []
        for seed in self.seeds:
            for cell in self.cells:
                for needed in (cell.start, cell):
                    if needed is not None and Run(seed, needed) not in runs:
                        runs.append(Run(seed, needed))
        return runs

    def check(self) -> None:
        """Raise :class:`OptionError` where the task has no recipes, a cell needs a source
        that is not given, or a variant the config lacks."""
        names = recipe_names()
        if not any(n.startswith(f"{self.config.model}/{self.task}/") for n in names):
            tasks = sorted({n.split("/")[1] for n in names})
            raise OptionError("--task", f"no recipes for task {self.task!r} of "
                                        f"{self.config.model} (tasks: {', '.join(tasks)})")
        for cell in self.cells:
            self.config.options_of(cell)
            if self.source is None and (cell.setting in ("source-only", "ada") or cell.start):
                raise OptionError("--source", f"cell {cell.name} needs the converted source "
                                              "dataset: give --source")

    def run_folder(self, run: Run) -> Path:
        return self.out / "runs" / f"seed{run.seed}" / run.cell.name

    def result_path(self, run: Run) -> Path:
        return (self.results or self.out / "results") / run.cell.name / f"seed{run.seed}.json"

    def train_config(self, run: Run) -> TrainConfig:
        """The run's training config: the recipe, the experiment's options over it, then
        the run's data, folder, seed, device, budget and start model."""
        cell = run.cell
        options = {**recipe_options(self.config.model, self.task, cell.setting),
                   **self.config.options_of(cell), **cell.selection_options(),
                   "seed": run.seed, "device": self.device}
        if cell.active:
            options["strategy"] = cell.strategy
        if cell.start is not None:
            options["init"] = str(self.run_folder(Run(run.seed, cell.start)) / LAST)
        if cell.setting == "ada":
            options["source"] = str(self.source)
        if cell.setting == "source-only":
            data, options["val"] = self.source, str(self.target)
        else:
            data = self.target
        return TrainConfig.of(cell.setting, data, self.run_folder(run), **options)

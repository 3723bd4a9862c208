"""The official recipes shipped with pcal: ``pcal/configs/MODEL/TASK/SETTING.yaml``.

Each file is the official Annotator config of one network, task and setting, as a run config
of ``pcal train`` (without data or run folder). They are package data, found with
:mod:`importlib.resources`, so an installed pcal has them as a clone has them (where the
repository's ``configs/`` links to them).
"""

from __future__ import annotations

from importlib import resources
from importlib.resources.abc import Traversable

from pcal.errors import OptionError
from pcal.fileio import parse_yaml
from pcal.train.config import SETTINGS, TrainConfig

#: The folder of the recipes inside the installed package.
CONFIGS: Traversable = resources.files("pcal") / "configs"
#: The options a recipe never sets: where a run's data are, where it goes, what it starts from.
RUN_OPTIONS = ("setting", "out", "data", "val", "init", "source")


def recipe_names() -> list[str]:
    """Every recipe as ``MODEL/TASK/SETTING`` (e.g. ``minkunet/syn2kitti/al``)."""
    return sorted(f"{model.name}/{task.name}/{file.name.removesuffix('.yaml')}"
                  for model in CONFIGS.iterdir() if model.is_dir()
                  for task in model.iterdir() if task.is_dir()
                  for file in task.iterdir() if file.name.endswith(".yaml"))


def recipe_file(name: str) -> Traversable:
    """The file of recipe ``name`` (``MODEL/TASK/SETTING``); raises :class:`OptionError`
    naming the recipes there are for an unknown one."""
    names = recipe_names()
    if name not in names:
        models = sorted({n.split("/")[0] for n in names})
        tasks = sorted({n.split("/")[1] for n in names})
        raise OptionError("--config", f"no recipe {name!r} (recipes are MODEL/TASK/SETTING: "
                                      f"models {', '.join(models)}; tasks {', '.join(tasks)}; "
                                      f"settings {', '.join(SETTINGS)})")
    return CONFIGS.joinpath(*name.split("/")[:-1], f"{name.split('/')[-1]}.yaml")


def recipe(model: str, task: str, setting: str) -> TrainConfig:
    """The official recipe of ``model`` on ``task`` in ``setting`` as a run config (its run
    folder ``-`` and no data: the caller sets them)."""
    name = f"{model}/{task}/{setting}"
    file = recipe_file(name)
    data = parse_yaml(name, file.read_text())
    return TrainConfig.from_dict({**data, "out": "-"}, name)


def recipe_options(model: str, task: str, setting: str) -> dict:
    """:func:`recipe`'s flat options, less :data:`RUN_OPTIONS`."""
    options = recipe(model, task, setting).options()
    return {k: v for k, v in options.items() if k not in RUN_OPTIONS}

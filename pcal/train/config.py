"""The configuration of a training run (what ``pcal train`` takes), as typed sections.

A :class:`TrainConfig` is the setting, the run folder, the device and seed, and six sections:
``data``, ``model``, ``schedule``, ``loss``, ``selection`` and ``ada``. It is written to every
run's ``config.json`` and read back from it or from a YAML file (:func:`load_config`); the
command line's options (flat names such as ``--select-rounding``, :data:`OPTIONS`) override
single fields. :meth:`TrainConfig.check` is the one validation for the CLI and library callers.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from pcal.errors import BadFileError, OptionError, check_seed
from pcal.fileio import parse_json, parse_yaml, read_text
from pcal.nn import MODELS
from pcal.schema import from_dict
from pcal.select.options import SelectionOptions
from pcal.voxel import check_voxel_size

SUPERVISED = ("source-only", "target-only")
ACTIVE = ("al", "asfda", "ada")
SETTINGS = SUPERVISED + ACTIVE
LOSSES = ("ce", "ce+lovasz", "wce+lovasz")
#: Where the loss is taken: on every point, or on the training voxels (each voxel's label
#: and mask those of its first point, as the official code).
LOSS_ON = ("points", "voxels")
#: Learning-rate schedules: the official code's (a linear warm-up over the first epoch from
#: 0.001 x lr, then cosine decay with a 0.001 floor, ``linear_warmup_with_cosdecay``), and
#: pcal's earlier one (warm-up from lr / steps, cosine to 0 at the last step).
SCHEDULES = ("official", "cosine-to-zero")
#: A training voxel's input features: the mean of its points' x, y, z, intensity (pcal's), or
#: its first point's (the official code's ``sparse_quantize`` indices).
VOXEL_FEATURES = ("mean", "first")
#: Network outputs: one logit per class (K), or K + 1 with class 0 (ignored) as the official
#: code (never a target; dropped from every prediction).
OUTPUTS = ("k", "k+1")
#: Epochs by setting where ``epochs`` is not given (the official configs: fully supervised 10,
#: active 50).
DEFAULT_EPOCHS = {"source-only": 10, "target-only": 10, "al": 50, "asfda": 50, "ada": 50}
#: ``auto``: CUDA where torch finds it, else the CPU.
DEVICES = ("auto", "cpu", "cuda")


@dataclass(frozen=True)
class DataOptions:
    """``root``: the converted dataset trained on (its train split; the target in the active
    settings); ``val``: the dataset whose val split is evaluated each epoch (default: root's
    own); the training grid and its voxels' features (:data:`VOXEL_FEATURES`); augmentation;
    data-loader processes."""

    root: str | None = None
    val: str | None = None
    voxel_size: float = 0.05
    voxel_features: str = "mean"
    augment: bool = True
    workers: int = 0


@dataclass(frozen=True)
class ModelOptions:
    """The network, its channel width, the checkpoint it starts from (ASFDA / ADA), its
    outputs (:data:`OUTPUTS`), a range-view network's image (rows, columns, vertical field of
    view in degrees; k-nearest-neighbour post-processing in evaluation) and a BEV network's
    polar grid (cells along distance, angle and height; the bounds of distance and height in
    metres)."""

    name: str = "minkunet"
    width: float = 1.0
    init: str | None = None
    outputs: str = "k"
    range_rows: int = 64
    range_cols: int = 1024
    fov_up: float = 3.0
    fov_down: float = -25.0
    range_knn: bool = False
    polar_rho_cells: int = 480
    polar_phi_cells: int = 360
    polar_z_cells: int = 32
    polar_rho_min: float = 3.0
    polar_rho_max: float = 50.0
    polar_z_min: float = -3.0
    polar_z_max: float = 1.5


@dataclass(frozen=True)
class ScheduleOptions:
    """Epochs (None: :data:`DEFAULT_EPOCHS`), scans per step (None: 16, ADA 8), the peak
    learning rate (None: ``lr_per_sample`` x scans per step x processes), its schedule, and
    the factor on that peak of a run that fine-tunes a source model (ASFDA, ADA; 1: the
    official code, which re-warms the source model to the from-scratch peak)."""

    epochs: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    lr_per_sample: float = 0.01
    name: str = "official"
    finetune_lr_factor: float = 1.0


@dataclass(frozen=True)
class LossOptions:
    """The loss (:data:`LOSSES`), label smoothing of its cross-entropy, gradient clipping
    (None: none), and what it is taken over (:data:`LOSS_ON`)."""

    name: str = "ce+lovasz"
    label_smoothing: float = 0.1
    clip_grad_norm: float | None = 10.0
    over: str = "points"


@dataclass(frozen=True)
class AdaOptions:
    """ADA: the labelled ``source`` dataset, its scans per step (None: the target's), the
    epochs its loss is added for (None: all), and whether a source batch still goes through
    the network after them (no loss: only the batch-norm statistics see it, as the official
    code, which forwards it every step)."""

    source: str | None = None
    batch_size: int | None = None
    epochs: int | None = 30
    keep_source_forward: bool = False


SECTIONS = {"data": DataOptions, "model": ModelOptions, "schedule": ScheduleOptions,
            "loss": LossOptions, "selection": SelectionOptions, "ada": AdaOptions}

#: Each flat option (``pcal train --NAME``, with _ for -) -> (section, field); None: top level.
OPTIONS: dict[str, tuple[str | None, str]] = {
    "setting": (None, "setting"), "out": (None, "out"), "device": (None, "device"),
    "amp": (None, "amp"), "seed": (None, "seed"),
    "data": ("data", "root"), "val": ("data", "val"), "voxel_size": ("data", "voxel_size"),
    "voxel_features": ("data", "voxel_features"),
    "augment": ("data", "augment"), "workers": ("data", "workers"),
    "model": ("model", "name"), "width": ("model", "width"), "init": ("model", "init"),
    "outputs": ("model", "outputs"), "range_rows": ("model", "range_rows"),
    "range_cols": ("model", "range_cols"), "fov_up": ("model", "fov_up"),
    "fov_down": ("model", "fov_down"), "range_knn": ("model", "range_knn"),
    **{f"polar_{name}": ("model", f"polar_{name}") for name in (
        "rho_cells", "phi_cells", "z_cells", "rho_min", "rho_max", "z_min", "z_max")},
    "epochs": ("schedule", "epochs"), "batch_size": ("schedule", "batch_size"),
    "lr": ("schedule", "lr"), "lr_per_sample": ("schedule", "lr_per_sample"),
    "schedule": ("schedule", "name"), "finetune_lr_factor": ("schedule", "finetune_lr_factor"),
    "loss": ("loss", "name"), "label_smoothing": ("loss", "label_smoothing"),
    "clip_grad_norm": ("loss", "clip_grad_norm"), "loss_on": ("loss", "over"),
    "strategy": ("selection", "strategy"), "budget": ("selection", "budget"),
    "per_round": ("selection", "per_round"), "rounds_every": ("selection", "rounds_every"),
    "select_voxel_size": ("selection", "voxel_size"),
    "select_rounding": ("selection", "rounding"), "reduce": ("selection", "reduce"),
    "select_mode": ("selection", "mode"), "point_cap": ("selection", "point_cap"),
    "pause_for_annotation": ("selection", "pause_for_annotation"),
    "source": ("ada", "source"), "source_batch_size": ("ada", "batch_size"),
    "source_epochs": ("ada", "epochs"), "keep_source_forward": ("ada", "keep_source_forward"),
}


def _option(section: str | None, name: str) -> str:
    """The command-line option of a field, e.g. ``--select-rounding``."""
    flat = next(k for k, v in OPTIONS.items() if v == (section, name))
    return "--" + flat.replace("_", "-")


@dataclass(frozen=True)
class TrainConfig:
    """A run of ``setting`` into the folder ``out``, on ``device``, seeded by ``seed``.

    The recipe defaults to the official code's: epochs by setting, batch 16 (ADA 8 target +
    8 source), the learning rate per sample, the ``official`` schedule, cross-entropy with
    label smoothing 0.1 plus Lovász-softmax, gradients clipped to norm 10. Where pcal's
    default differs from the official code (the selection grid's rounding, the scoring pass,
    the point cap, K outputs, the loss on points), the official value is one option away;
    ``configs/`` holds the official recipe of every task and setting.
    """

    setting: str
    out: str
    data: DataOptions = field(default_factory=DataOptions)
    model: ModelOptions = field(default_factory=ModelOptions)
    schedule: ScheduleOptions = field(default_factory=ScheduleOptions)
    loss: LossOptions = field(default_factory=LossOptions)
    selection: SelectionOptions = field(default_factory=SelectionOptions)
    ada: AdaOptions = field(default_factory=AdaOptions)
    device: str = "auto"
    amp: bool = False
    seed: int = 0

    @classmethod
    def of(cls, setting: str, data: str | Path, out: str | Path, **options) -> TrainConfig:
        """A config from flat options (the names of :data:`OPTIONS`), e.g.
        ``TrainConfig.of("al", "kitti_u", "runs/al", width=0.5, select_mode="online")``."""
        return cls(setting, str(out)).with_options(data=str(data), **options)

    def with_options(self, **options) -> TrainConfig:
        """A copy with flat options (the names of :data:`OPTIONS`) set; raises
        :class:`OptionError` for a name pcal does not know."""
        top, sections = {}, {}
        for flat, value in options.items():
            if flat not in OPTIONS:
                raise OptionError(f"--{flat.replace('_', '-')}", "is not a training option")
            section, name = OPTIONS[flat]
            if isinstance(value, Path):
                value = str(value)
            if section is None:
                top[name] = value
            else:
                sections.setdefault(section, {})[name] = value
        for section, values in sections.items():
            top[section] = dataclasses.replace(getattr(self, section), **values)
        return dataclasses.replace(self, **top)

    def options(self) -> dict:
        """Every flat option (the names of :data:`OPTIONS`) and its value: what
        :meth:`with_options` takes back."""
        return {flat: getattr(self if section is None else getattr(self, section), name)
                for flat, (section, name) in OPTIONS.items()}

    def to_dict(self) -> dict:
        """Plain nested data, as ``config.json`` holds it."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict, path: str | Path, error: type = BadFileError) -> TrainConfig:
        """A config from nested data (``config.json``, a YAML file); every section, key and
        type is checked, naming ``path``; missing keys take their defaults."""
        top = from_dict(_Partial, data, path, "run config", error)
        sections = {name: from_dict(kind, getattr(top, name) or {}, path,
                                    f"run config section {name!r}", error)
                    for name, kind in SECTIONS.items()}
        return cls(top.setting, top.out, device=top.device, amp=top.amp, seed=top.seed,
                   **sections)

    @property
    def num_epochs(self) -> int:
        """``schedule.epochs``, or the setting's default."""
        epochs = self.schedule.epochs
        return epochs if epochs is not None else DEFAULT_EPOCHS[self.setting]

    @property
    def scans_per_step(self) -> int:
        """``schedule.batch_size``, or the default: 16, and 8 (+ 8 source scans) for ADA."""
        if self.schedule.batch_size is not None:
            return self.schedule.batch_size
        return 8 if self.setting == "ada" else 16

    def peak_lr(self, processes: int = 1) -> float:
        """``schedule.lr``, or the official rule: lr per sample x scans per step x processes;
        times ``finetune_lr_factor`` where the setting fine-tunes a source model.

        Examples
        --------
        >>> TrainConfig("al", "o").peak_lr(), TrainConfig("ada", "o").peak_lr()
        (0.16, 0.08)
        >>> TrainConfig.of("asfda", "d", "o", finetune_lr_factor=0.1).peak_lr()
        0.016
        """
        lr = self.schedule.lr
        if lr is None:
            lr = self.schedule.lr_per_sample * self.scans_per_step * processes
        factor = self.schedule.finetune_lr_factor if self.fine_tunes else 1.0
        return round(lr * factor, 12)

    @property
    def fine_tunes(self) -> bool:
        """Whether the setting starts from a source model (ASFDA, ADA)."""
        return self.setting in ("asfda", "ada")

    @property
    def active(self) -> bool:
        """Whether the setting labels the target round by round."""
        return self.setting in ACTIVE

    @property
    def rounds(self) -> int:
        """Selection rounds needed to spend the budget."""
        return self.selection.rounds

    def round_at(self, epoch: int) -> int | None:
        """The round (1, 2, ...) that selects before ``epoch``, if any."""
        if not self.active or epoch % self.selection.rounds_every:
            return None
        round_ = epoch // self.selection.rounds_every + 1
        return round_ if round_ <= self.rounds else None


    def check(self) -> TrainConfig:
        """Raise :class:`OptionError` (naming the command-line option) for a value pcal does
        not take; returns self."""
        if self.data.root is None:
            raise OptionError("--data", "is required: the converted dataset to train on")
        choices = {(None, "setting"): (self.setting, SETTINGS),
                   (None, "device"): (self.device, DEVICES),
                   ("model", "name"): (self.model.name, MODELS),
                   ("model", "outputs"): (self.model.outputs, OUTPUTS),
                   ("schedule", "name"): (self.schedule.name, SCHEDULES),
                   ("loss", "name"): (self.loss.name, LOSSES),
                   ("loss", "over"): (self.loss.over, LOSS_ON),
                   ("data", "voxel_features"): (self.data.voxel_features, VOXEL_FEATURES)}
        for where, (value, allowed) in choices.items():
            if value not in allowed:
                raise OptionError(_option(*where), f"unknown value {value!r} (choose from "
                                                   f"{', '.join(allowed)})")
        for where, value in ((("schedule", "epochs"), self.num_epochs),
                             (("schedule", "batch_size"), self.scans_per_step)):
            if value < 1:
                raise OptionError(_option(*where), f"must be at least 1, got {value}")
        for where, value in ((("model", "width"), self.model.width),
                             (("schedule", "lr"), self.peak_lr()),
                             (("schedule", "lr_per_sample"), self.schedule.lr_per_sample),
                             (("schedule", "finetune_lr_factor"),
                              self.schedule.finetune_lr_factor),
                             (("loss", "clip_grad_norm"), self.loss.clip_grad_norm or 1.0)):
            if not 0 < value < float("inf"):
                raise OptionError(_option(*where), f"must be a positive number, got {value}")
        self._check_projections()
        if not 0 <= self.loss.label_smoothing < 1:
            raise OptionError("--label-smoothing", f"must be 0 to 1 (not 1), got "
                                                   f"{self.loss.label_smoothing}")
        if self.data.workers < 0:
            raise OptionError("--workers", f"must be 0 or more, got {self.data.workers}")
        check_voxel_size("--voxel-size", self.data.voxel_size)
        check_seed(self.seed)
        if self.active:
            self._check_active()
        return self

    def _check_projections(self) -> None:
        """The range image's and the polar grid's sizes and bounds."""
        m = self.model
        for name in ("range_rows", "range_cols", "polar_rho_cells", "polar_phi_cells",
                     "polar_z_cells"):
            if getattr(m, name) < 2:
                raise OptionError(_option("model", name),
                                  f"must be at least 2, got {getattr(m, name)}")
        for low, high in (("fov_down", "fov_up"), ("polar_rho_min", "polar_rho_max"),
                          ("polar_z_min", "polar_z_max")):
            if not getattr(m, low) < getattr(m, high):
                raise OptionError(_option("model", low), f"must be below {_option('model', high)}"
                                  f" ({getattr(m, high)}), got {getattr(m, low)}")

    def _check_active(self) -> None:
        s = self.selection.check()
        if self.ada.epochs is not None and self.ada.epochs < 0:
            raise OptionError("--source-epochs", f"must be 0 or more, got {self.ada.epochs}")
        if self.fine_tunes and self.model.init is None:
            raise OptionError("--init", f"--setting {self.setting} starts from a source "
                                        "checkpoint: give --init SOURCE_CKPT")
        if self.setting == "ada" and self.ada.source is None:
            raise OptionError("--source", "--setting ada needs the labelled --source ROOT")
        last_round_epoch = (self.rounds - 1) * s.rounds_every
        if self.num_epochs <= last_round_epoch:
            raise OptionError("--epochs", f"{self.num_epochs} epochs end before the last of "
                                          f"{self.rounds} rounds (epoch {last_round_epoch}): "
                                          "the budget would not be spent")


@dataclass(frozen=True)
class _Partial:
    """The top level of a config file: sections as plain mappings, everything optional (a
    recipe in ``configs/`` leaves the data and the run folder to the command line)."""

    setting: str | None = None
    out: str | None = None
    device: str = "auto"
    amp: bool = False
    seed: int = 0
    data: dict | None = None
    model: dict | None = None
    schedule: dict | None = None
    loss: dict | None = None
    selection: dict | None = None
    ada: dict | None = None


def load_config(path: str | Path, **options) -> TrainConfig:
    """The config in the YAML or JSON file ``path`` with flat ``options`` (those not None)
    set over it; raises :class:`BadFileError` naming the file for a bad one and
    :class:`OptionError` where the setting or run folder is given nowhere."""
    path = Path(path)
    if not path.is_file():
        raise BadFileError(path, "no such run config (a YAML file or a run's config.json)")
    text = read_text(path)
    try:
        data = parse_json(path, text) if path.suffix == ".json" else parse_yaml(path, text)
    except BadFileError as e:
        raise BadFileError(path, f"not a readable run config ({e.reason})") from None
    partial = from_dict(_Partial, data if data is not None else {}, path, "run config",
                        BadFileError)
    given = {k: str(v) if isinstance(v, Path) else v for k, v in options.items()
             if v is not None}
    for name in ("setting", "out"):
        if getattr(partial, name) is None and name not in given:
            raise OptionError(f"--{name}", f"is given neither on the command line nor in "
                                           f"{path}")
    base = TrainConfig.from_dict({**data, "setting": partial.setting or given["setting"],
                                  "out": partial.out or given["out"]}, path)
    return base.with_options(**given)


def command_config(config: str | Path | None, resume: bool, options: dict) -> TrainConfig:
    """The run a ``pcal train`` command asks for: the run config file ``config`` with flat
    ``options`` over it; with ``resume`` and no setting given, the run folder's own
    ``config.json``; else the options alone (``setting``, ``data`` and ``out`` required)."""
    options = dict(options)
    if config is None and resume and "out" in options and "setting" not in options:
        config = Path(options["out"]) / "config.json"  # resume a run from its own record
        if not config.is_file():
            raise OptionError(options["out"], "holds no run to resume (no config.json); give "
                                              "--setting and --data to start one")
    if config is not None:
        return load_config(config, **options)
    for name in ("setting", "data", "out"):
        if name not in options:
            raise OptionError(f"--{name}", "is required (or give --config FILE)")
    return TrainConfig.of(options.pop("setting"), options.pop("data"), options.pop("out"),
                          **options)


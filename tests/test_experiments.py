"""pcal.experiments: the cells of an experiment and their runs, shared by demo and benchmark."""

from pathlib import Path

import pytest

from pcal.errors import OptionError
from pcal.experiments import (
    BUDGET,
    Scale,
    TaskData,
    active_cells,
    cell_config,
    convert_real_target,
    get_task,
)

SCALE = Scale(2, 4, 0.25, 0.3, source_epochs=2, target_epochs=5, active_epochs=5,
              rounds_every=1, batch_size=1)
DATA = TaskData(Path("src_u"), Path("tgt_u"))


def test_cells_become_the_runs_of_their_settings(tmp_path):
    assert len(active_cells()) == 12 and active_cells()[0] == "AL-random"
    source = cell_config("Source-only", DATA, tmp_path, SCALE)
    assert (source.setting, source.data.root, source.data.val, source.schedule.epochs) == (
        "source-only", "src_u", "tgt_u", 2)
    assert cell_config("Target-only", DATA, tmp_path, SCALE).schedule.epochs == 5
    ada = cell_config("ADA-vcd", DATA, tmp_path, SCALE, seed=3)
    assert (ada.setting, ada.selection.strategy, ada.ada.source, ada.selection.budget,
            ada.seed) == ("ada", "vcd", "src_u", BUDGET, 3)
    assert ada.model.init == str(tmp_path / "source-only" / "last.pt")
    assert ada.schedule.lr == SCALE.finetune_lr
    assert cell_config("AL-margin", DATA, tmp_path, SCALE).schedule.lr == SCALE.lr
    demo = cell_config("ASFDA-VCD", DATA, tmp_path, SCALE)  # the demo's spelling
    assert demo.out == str(tmp_path / "asfda-vcd") and demo.model.init is not None
    for cfg in (source, ada, demo):
        cfg.check()


@pytest.mark.parametrize("cell", ["SUPER-vcd", "AL-bald", "target"])
def test_unknown_cells_and_tasks_are_one_error(cell, tmp_path):
    with pytest.raises(OptionError, match="unknown cell"):
        cell_config(cell, DATA, tmp_path, SCALE)
    with pytest.raises(OptionError, match="unknown task"):
        get_task("kitti64->poss40")


def test_real_target_only_for_kitti64_targets(tmp_path, real):
    assert convert_real_target(None, "synthetic->kitti64", tmp_path / "a") is None
    assert convert_real_target(real, "kitti64->nuscenes32", tmp_path / "b") is None
    assert convert_real_target(real, "synthetic->kitti64", tmp_path / "c") == tmp_path / "c"

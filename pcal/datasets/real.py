"""Real sample scans (a SemanticKITTI-layout folder of a few scans) for sim-to-real checks."""

from __future__ import annotations

from pathlib import Path

from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert


def convert_real_semantickitti(real_data: Path, out: Path, task: str = "syn2kitti") -> Path | None:
    """The scans of ``real_data/semantickitti`` converted into ``out`` with the target side of
    ``task`` (in split ``train``); None where ``real_data`` has no ``semantickitti`` folder."""
    if not (Path(real_data) / "semantickitti").is_dir():
        return None
    convert(Path(real_data) / "semantickitti", out, "semantickitti", TASKS[task], side="target",
            overwrite=True)
    return out

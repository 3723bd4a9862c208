"""The real sample scans beside the repository (``../shared/data/real``), for sim-to-real checks.

They are never copied into the project: code that uses them gets ``None`` where they are absent.
"""

from __future__ import annotations

from pathlib import Path

from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert

#: Real SemanticKITTI and nuScenes sample scans, where the shared folder is beside the repository.
REAL_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"


def convert_real_semantickitti(out: Path, task: str = "syn2kitti") -> Path | None:
    """The real SemanticKITTI scan converted into ``out`` with the target side of ``task``
    (its one scan in split ``train``); ``None`` where the real data are absent."""
    if not (REAL_DATA / "semantickitti").is_dir():
        return None
    convert(REAL_DATA / "semantickitti", out, "semantickitti", TASKS[task], side="target",
            overwrite=True)
    return out

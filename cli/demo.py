"""``pcal demo``: run what pcal can do on the sample scans, with no arguments."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Annotated

import typer

from cli.common import console, reports_errors
from cli.data import info_cmd, print_summary
from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.errors import BadFileError

app = typer.Typer()

REPO = Path(__file__).resolve().parents[1]
#: Real SemanticKITTI and nuScenes sample scans, where the shared folder is beside the repo.
REAL_DATA = REPO.parent / "shared" / "data" / "real"
#: Scans committed with pcal.
SAMPLE_DATA = REPO / "data_samples"

# (sub-folder, native format, task, side) of each dataset the demo converts when present:
# the real samples' folders, then data_samples/'s.
_DEMO_DATASETS = [
    ("semantickitti", "semantickitti", "syn2kitti", "target"),
    ("nuscenes", "nuscenes", "nus2kitti", "source"),
    ("synthetic", "synlidar", "syn2kitti", "source"),
    ("kitti64", "semantickitti", "syn2kitti", "target"),
    ("nuscenes32", "nuscenes", "nus2kitti", "source"),
    ("poss40", "semanticposs", "syn2poss", "target"),
]


def _nuscenes_pairs(src: Path, out: Path) -> Path | None:
    """A pairing CSV for a nuScenes folder with one scan and one label and no tables."""
    scans = sorted((src / "samples" / "LIDAR_TOP").glob("*.pcd.bin"))
    labels = sorted((src / "lidarseg").glob("*/*_lidarseg.bin"))
    if any(src.glob("*/lidarseg.json")) or len(scans) != 1 or len(labels) != 1:
        return None
    pairs = out / "nuscenes_pairs.csv"
    pairs.write_text(f"scan_path,label_path\n{scans[0].relative_to(src)},"
                     f"{labels[0].relative_to(src)}\n")
    return pairs


def run_demo(out: Path, data_root: Path) -> None:
    """Convert each sample dataset under ``data_root`` into ``out`` and print its info."""
    found = [d for d in _DEMO_DATASETS if (data_root / d[0]).is_dir()]
    if not found:
        raise BadFileError(data_root, "holds none of the sample datasets "
                                      f"({', '.join(d[0] for d in _DEMO_DATASETS)})")
    for folder, fmt, task, side in found:
        src, dest = data_root / folder, out / f"{folder}_{task}"
        console.rule(f"[bold]pcal convert {src} {dest} --format {fmt} --task {task} "
                     f"--side {side}")
        pairs = _nuscenes_pairs(src, out) if fmt == "nuscenes" else None
        summary = convert(src, dest, fmt, TASKS[task], side=side, pairs=pairs, overwrite=True)
        print_summary(summary)
        console.rule(f"[bold]pcal info {dest}")
        info_cmd(dest)


@app.command("demo", epilog="Example: pcal demo --out demo_out")
@reports_errors
def demo_cmd(
    out: Annotated[Path | None, typer.Option(help="Keep everything the demo makes in this "
                                             "folder, e.g. --out demo_out (default: a "
                                             "temporary folder, removed at the end).")] = None,
) -> None:
    """Run the demo: convert the real sample scans (or the committed data_samples/) and show their statistics."""  # noqa: E501
    data_root = REAL_DATA if REAL_DATA.is_dir() else SAMPLE_DATA
    console.print(f"Sample data: {data_root}")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        run_demo(out, data_root)
        console.print(f"Everything the demo made is in {out}")
        return
    with tempfile.TemporaryDirectory(prefix="pcal-demo-") as tmp:
        run_demo(Path(tmp), data_root)

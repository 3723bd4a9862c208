"""The README's table of networks: each ``--model``'s input, its parameters at width 1 and
0.25, and its training step on the real scan at width 0.25 (from
``results/backbone_step.json``, which ``minkunet_step --models ...`` writes), copied between
the README's markers.

    python -m benchmarks.models_table
"""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks.backbone_table import title
from benchmarks.label_claims import copy_into_readme
from pcal.nn import MODELS, build_network
from pcal.train.config import ModelOptions

ROOT = Path(__file__).resolve().parents[1]
STEPS = ROOT / "benchmarks" / "results" / "backbone_step.json"
README_START, README_END = "<!-- models: start -->", "<!-- models: end -->"


def inputs() -> dict[str, str]:
    """Each network's input at the run config's defaults."""
    o = ModelOptions()
    return {"minkunet": "sparse voxels (the recipes' 0.05 m)",
            "spvcnn": "sparse voxels and their points",
            "salsanext": f"range image, {o.range_rows} x {o.range_cols}, 6 channels",
            "polarnet": f"polar BEV grid, {o.polar_rho_cells} x {o.polar_phi_cells} x "
                        f"{o.polar_z_cells}, {o.polar_rho_min:g}-{o.polar_rho_max:g} m"}


def parameters(model: str, width: float) -> int:
    """The network's parameters on 4 input channels and 19 classes."""
    return sum(p.numel() for p in build_network(model, 4, 19, width).parameters())


def table(steps: dict) -> str:
    """The Markdown table from the step benchmark's results ``steps``."""
    cell = next(c for c in steps["cells"] if c["scan"].startswith("real") and c["width"] == 0.25)
    described = inputs()
    lines = ["| `--model` | input | parameters, width 1 / 0.25 | training step, real scan, "
             "width 0.25, 1 / 2 threads |", "|---|---|---|---|"]
    for model in MODELS:
        timed_as = "pcal-compiled" if model == "minkunet" else model  # the benchmark's names
        seconds = [cell["seconds"].get(f"{timed_as} {t} thr") for t in (1, 2)]
        timed = " / ".join("-" if s is None else f"{s:.2f} s" for s in seconds)
        lines.append(f"| `{model}` ({title(model)}) | {described[model]} | "
                     f"{parameters(model, 1.0) / 1e6:.1f} M / {parameters(model, 0.25) / 1e6:.2f} M"
                     f" | {timed} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    copy_into_readme(ROOT / "README.md", table(json.loads(STEPS.read_text())), README_START,
                     README_END)


if __name__ == "__main__":
    main()

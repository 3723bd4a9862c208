"""What pcal ships and how its modules depend on each other: the wheel holds the recipes and
an installed pcal finds them; no import cycle; ``pcal`` imports neither ``cli`` nor
``benchmarks``, and ``benchmarks`` builds on ``pcal``."""

from __future__ import annotations

import ast
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.helpers import REPO

PACKAGES = ("pcal", "cli", "benchmarks")


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict[str, set[str]]:
    """Module -> the project's modules it imports (anywhere in it, functions included; ``from
    P import M`` of a module M counts as M's import, not P's; a module's own packages, which
    Python imports before it, are left out)."""
    modules = {_module_name(p): p for package in PACKAGES for p in (REPO / package).rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                found |= {f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules
                          else node.module for a in node.names}
        parents = {name.rsplit(".", i)[0] for i in range(1, name.count(".") + 1)}
        graph[name] = {m for m in found if m in modules and m != name and m not in parents}
    return graph


def test_no_import_cycle_and_pcal_is_the_bottom_layer():
    graph = _imports()
    for name, imported in graph.items():
        if name.startswith("pcal"):
            assert not {m for m in imported if m.split(".")[0] != "pcal"}, name
    state: dict[str, str] = {}

    def visit(name: str, path: list[str]) -> None:
        state[name] = "open"
        for other in sorted(graph[name]):
            if state.get(other) == "open":
                cycle = [*path[path.index(other):], other] if other in path else [name, other]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if other not in state:
                visit(other, [*path, other])
        state[name] = "done"

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])


@pytest.mark.slow
def test_the_wheel_holds_the_recipes_and_an_installed_pcal_finds_them(tmp_path):
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                            "--no-build-isolation", "-q", "-w", str(tmp_path / "wheel"), "."],
                           cwd=REPO, capture_output=True, text=True)
    assert built.returncode == 0, built.stderr
    (wheel,) = (tmp_path / "wheel").glob("pcal-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    shipped = sorted(n for n in names if n.startswith("pcal/configs/"))
    in_tree = sorted(str(p.relative_to(REPO)) for p in (REPO / "pcal/configs").rglob("*.yaml"))
    assert shipped == in_tree and len(shipped) == 4 * 5 * 2 + 5 * 2  # official, backbones
    zipfile.ZipFile(wheel).extractall(tmp_path / "site")
    found = subprocess.run(
        [sys.executable, "-c", "import pcal; from pcal.experiments.recipes import "
         "recipe_names; print(pcal.__file__); print(len(recipe_names()))"],
        cwd=tmp_path, env={"PYTHONPATH": str(tmp_path / "site"), "PATH": "/usr/bin:/bin"},
        capture_output=True, text=True)
    assert found.returncode == 0, found.stderr
    where, count = found.stdout.split()
    assert where.startswith(str(tmp_path / "site")) and count == str(len(shipped))


def test_the_readme_is_a_manual_without_run_history():
    import re

    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) < 320
    assert not re.search(r"\b(Xeon|EPYC|Ryzen|Core i\d)\b", text)  # CPU models
    assert not re.search(r"\b(?=[0-9a-f]*\d)(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}\b", text)  # hashes
    assert not re.search(r"\b20\d\d-\d\d-\d\d\b", text)  # dates of runs

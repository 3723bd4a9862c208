"""Shared fixtures: the real scans, the spec, and the CLI runner."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli.main import app
from pcal import threads
from tests.helpers import REPO

# Tests that train in this process take the free cores, as every pcal command does (beside a
# busy process, torch's own thread count makes a step 20x slower).
threads.use(os.environ.get("PCAL_THREADS", "auto"))

#: The real sample scans: ``PCAL_REAL_DATA``, or ``../shared/data/real`` beside the repository.
REAL = Path(os.environ.get("PCAL_REAL_DATA", REPO.parent / "shared" / "data" / "real"))
SPEC = REPO.parent / "shared" / "spec" / "class-maps.md"


@pytest.fixture
def torch_threads():
    """For a test that sets torch's (and numpy's BLAS) thread count: the counts they had,
    restored after the test."""
    import torch
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    with threadpool_limits(user_api="blas"):  # restores the BLAS count on leaving
        yield
    torch.set_num_threads(before)


@pytest.fixture
def real() -> Path:
    """The real sample scans beside the repository; skips where they are absent."""
    if not REAL.is_dir():
        pytest.skip(f"real sample scans not found at {REAL}")
    return REAL


@pytest.fixture
def spec() -> Path:
    """The class-map spec beside the repository; skips where it is absent."""
    if not SPEC.is_file():
        pytest.skip(f"class-map spec not found at {SPEC}")
    return SPEC


@pytest.fixture
def run_cli():
    """Run ``pcal ARGS`` in process; returns the click Result (exit_code, stdout, stderr)."""
    runner = CliRunner()

    def run(*args: str):
        return runner.invoke(app, [str(a) for a in args])

    return run

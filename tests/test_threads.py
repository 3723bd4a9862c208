"""Thread counts: other processes' runnable threads, counted in a /proc tree, and --threads."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest
import torch
from typer.testing import CliRunner

from cli.main import app
from pcal import threads
from pcal.errors import OptionError


def fake_proc(root, states: dict[int, list[str]]):
    """A /proc tree: process id -> the states of its threads."""
    for pid, thread_states in states.items():
        for tid, state in enumerate(thread_states):
            task = root / str(pid) / "task" / str(pid + tid)
            task.mkdir(parents=True)
            (task / "stat").write_text(f"{pid + tid} (a name (with) spaces) {state} 1 2 3\n")
    (root / "self").mkdir()  # not a process id: ignored
    return root


def test_counts_runnable_threads_of_other_processes_only(tmp_path):
    proc = fake_proc(tmp_path, {100: ["R", "S", "R"], 200: ["S"], 300: ["D", "R"],
                                os.getpid(): ["R", "R"]})
    assert threads.busy_elsewhere(proc, samples=1) == 3


def test_no_proc_means_nothing_busy(tmp_path):
    assert threads.busy_elsewhere(tmp_path / "missing", samples=2, interval_s=0) == 0


def test_free_threads_leaves_busy_cores_and_keeps_one():
    assert threads.free_threads(limit=2, busy=0) == 2
    assert threads.free_threads(limit=2, busy=1) == 1
    assert threads.free_threads(limit=2, busy=5) == 1
    assert threads.free_threads(limit=8, busy=3) == 5


@pytest.mark.parametrize("value", ["0", "-1", "two", "1.5", ""])
def test_bad_thread_counts_are_refused(value):
    with pytest.raises(OptionError, match="--threads"):
        threads.parse(value)


def test_use_sets_torch_threads(torch_threads):
    assert threads.use("1") == 1 and torch.get_num_threads() == 1
    assert threads.parse("auto") is None


def test_use_sets_numpys_blas_threads_too(torch_threads):
    from threadpoolctl import threadpool_info

    threads.use("1")
    blas = [pool for pool in threadpool_info() if pool["user_api"] == "blas"]
    assert blas and all(pool["num_threads"] == 1 for pool in blas)


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux's /proc")
def test_a_busy_process_is_seen():
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        assert threads.busy_elsewhere() >= 1
    finally:
        hog.kill()
        hog.wait()


def test_cli_refuses_a_bad_thread_count_in_one_line():
    result = CliRunner().invoke(app, ["--threads", "0", "info", "--help"])
    assert result.exit_code == 2
    assert "--threads: expected auto or a positive number, got '0'" in result.output


def test_cli_threads_from_the_environment(monkeypatch, torch_threads):
    monkeypatch.setenv("PCAL_THREADS", "1")
    result = CliRunner().invoke(app, ["info", "--help"])
    assert result.exit_code == 0 and torch.get_num_threads() == 1


def test_physical_cores_count_cores_not_hyperthreads(tmp_path):
    allowed = sorted(os.sched_getaffinity(0))[:2]
    if len(allowed) < 2:
        pytest.skip("needs two CPUs this process may run on")
    a, b = allowed
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(f"processor\t: {a}\nphysical id\t: 0\ncore id\t\t: 0\n\n"
                       f"processor\t: {b}\nphysical id\t: 0\ncore id\t\t: 0\n\n")
    assert threads.physical_cores(cpuinfo) == 1  # two hyperthreads of one core
    cpuinfo.write_text(cpuinfo.read_text().replace("core id\t\t: 0\n\n", "core id\t\t: 1\n\n", 1)
                       .replace("core id\t\t: 0\n\n", "core id\t\t: 7\n\n"))
    assert threads.physical_cores(cpuinfo) == 2
    assert threads.physical_cores(tmp_path / "missing") == len(os.sched_getaffinity(0))


def test_choosing_threads_loads_no_torch():
    code = ("import sys\n"
            "from typer.testing import CliRunner\n"
            "from cli.main import app\n"
            "result = CliRunner().invoke(app, ['--threads', '1', 'info', '--help'])\n"
            "assert result.exit_code == 0 and 'torch' not in sys.modules\n"
            "import torch\n"
            "print(torch.get_num_threads())\n")
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "PCAL_THREADS")}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            env=env, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "1"  # torch, loaded later, takes the count

"""The RL benchmark's worker processes die with it: a killed benchmark leaves no run training behind it."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, parent pid) of a process from /proc, None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return fields[0], int(fields[1])


def _alive(pid: int) -> bool:
    stat = _stat(pid)
    return stat is not None and stat[0] not in "ZX"  # a zombie has ended: only its exit status is left


def _descendants(pid: int) -> list[int]:
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (stat := _stat(int(entry.name))) is not None:
            parents[int(entry.name)] = stat[1]
    found, frontier = [], [pid]
    while frontier:
        children = [child for child, parent in parents.items() if parent in frontier]
        found += children
        frontier = children
    return found


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _wait(condition, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.1)
    return condition()


@pytest.mark.parametrize(("signum", "returncode"), [(signal.SIGKILL, -signal.SIGKILL), (signal.SIGTERM, 143)])
def test_workers_die_with_the_benchmark(signum, returncode, tmp_path):
    # A run of minutes: without the fix its worker (and the resource tracker) would train on for all of them.
    command = [
        sys.executable, "-m", "sb3_achgn.benchmarks.rl", "--preset", "smoke", "--algos", "sac", "--timesteps",
        "200000", "--eval-freq", "100000", "--jobs", "1", "--output", str(tmp_path),
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "SB3_ACHGN_PROGRESS": "0"}
    parent = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children: list[int] = []
    try:
        workers: list[int] = []

        def worker_started() -> bool:
            workers[:] = [pid for pid in _descendants(parent.pid) if b"spawn_main" in _cmdline(pid)]
            return bool(workers) or parent.poll() is not None

        assert _wait(worker_started, 60), "no worker started within 60 s"
        assert parent.poll() is None, "the benchmark ended before its run"
        children += _descendants(parent.pid)  # the worker and multiprocessing's resource tracker
        assert any(b"resource_tracker" in _cmdline(pid) for pid in children)
        parent.send_signal(signum)
        assert parent.wait(timeout=20) == returncode
        # A worker killed before its initializer ran learns of it once the initializer runs, after the spawned
        # process has imported the package: seconds on an idle machine, and over 15 s on 2 loaded cores.
        assert _wait(lambda: not any(_alive(pid) for pid in children), 90), [
            _cmdline(pid) for pid in children if _alive(pid)
        ]
    finally:
        if parent.poll() is None:
            parent.kill()
        for pid in children:  # whatever this test started and outlived it
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_a_sigterm_while_the_pool_starts_ends_the_benchmark_with_143(monkeypatch):
    # The race seen once in CI: SIGTERM landed while `submit` was starting the pool's manager thread, whose
    # `shutdown` then raised "cannot join thread before it is started" and the benchmark exited with 1.
    from concurrent.futures import process

    from sb3_achgn.benchmarks.rl_workers import run_in_processes

    start = process._ExecutorManagerThread.start

    def start_after_a_sigterm(thread):
        os.kill(os.getpid(), signal.SIGTERM)  # its handler runs before the next line, inside `submit`
        start(thread)

    monkeypatch.setattr(process._ExecutorManagerThread, "start", start_after_a_sigterm)
    previous = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit) as stopped:
        list(run_in_processes(abs, [-1, -2], n_jobs=1))
    assert stopped.value.code == 143
    assert signal.getsignal(signal.SIGTERM) is previous  # the benchmark's handler is gone again

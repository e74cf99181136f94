"""The RL benchmark's worker processes, which die with the benchmark.

Each run is its own spawned process (``max_tasks_per_child=1``: no state leaks between runs, and a crash is one
run's). A killed parent must not leave them training: an immediate rerun would start the same run beside them. So
each worker asks Linux for SIGTERM when its parent dies (``prctl(PR_SET_PDEATHSIG)``, see prctl(2)) and watches
``os.getppid()`` from a thread elsewhere; a parent that gets SIGTERM terminates its workers before it exits.
multiprocessing's resource tracker then exits too: it ends when the last process holding its pipe is gone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from typing import Any

PR_SET_PDEATHSIG = 1
"""From <linux/prctl.h>."""


def _exit_now() -> None:
    os.kill(os.getpid(), signal.SIGTERM)


def _watch_parent(parent_pid: int, poll_seconds: float) -> None:
    while True:
        time.sleep(poll_seconds)
        if os.getppid() != parent_pid:  # reparented: the parent is gone
            _exit_now()


def die_with_parent(parent_pid: int, poll_seconds: float = 1.0) -> None:
    """The worker initializer: end this process with SIGTERM when ``parent_pid`` dies.

    On Linux the kernel sends it. Note prctl(2): the signal follows the *thread* that started the process; the pool
    starts workers from the main thread or its manager thread, both of which outlive the workers. Elsewhere (and as a
    second line) a daemon thread checks every ``poll_seconds`` whether the process was reparented.
    """
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):  # no usable libc: the thread below still works
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl: no signal will come
        _exit_now()
    threading.Thread(target=_watch_parent, args=(parent_pid, poll_seconds), daemon=True, name="watch-parent").start()


def _signal_workers(pool: ProcessPoolExecutor) -> None:
    """SIGTERM to every worker still alive (no lock taken: safe inside a signal handler)."""
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        if process.is_alive():
            process.terminate()


def _terminate_workers(pool: ProcessPoolExecutor) -> None:
    if hasattr(pool, "terminate_workers"):  # Python 3.14
        pool.terminate_workers()
        return
    _signal_workers(pool)
    pool.shutdown(wait=True, cancel_futures=True)


def run_in_processes(function: Callable[[Any], Any], jobs: Iterable[Any], n_jobs: int) -> Iterator[tuple[Any, Any]]:
    """``(job, function(job))`` as each job finishes, each job in a fresh spawned process, ``n_jobs`` at a time.

    A job's exception is raised here. If the iteration stops early (an exception, Ctrl-C; close the generator, e.g.
    with ``contextlib.closing``), the workers still running are terminated and no queued job starts. SIGTERM
    terminates them at once and raises ``SystemExit(143)``.
    """
    jobs = list(jobs)
    if not jobs:
        return
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(
        max(1, n_jobs), mp_context=context, max_tasks_per_child=1, initializer=die_with_parent,
        initargs=(os.getpid(),),
    )  # fmt: skip

    # A SIGTERM while the pool is being started is held till every job is submitted: raised inside `submit`, it
    # can leave the pool's manager thread created but not started, which `shutdown` then cannot join; and workers
    # terminated then break the pool, so that the next `submit` raises BrokenProcessPool instead (seen under load).
    # The workers are terminated once submission is over, on the way out.
    held: list[int] = []
    submitting = True

    def on_sigterm(signum: int, frame: Any) -> None:
        if submitting:
            held.append(signum)
            return
        _signal_workers(pool)
        raise SystemExit(128 + signum)

    in_main_thread = threading.current_thread() is threading.main_thread()  # signal handlers live there only
    previous = signal.signal(signal.SIGTERM, on_sigterm) if in_main_thread else None
    finished = False
    try:
        futures: dict[Future[Any], Any] = {pool.submit(function, job): job for job in jobs}
        submitting = False
        if held:
            raise SystemExit(128 + held[0])
        for future in as_completed(futures):
            yield futures[future], future.result()
        finished = True
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
        if finished:
            pool.shutdown(wait=True)
        else:
            _terminate_workers(pool)

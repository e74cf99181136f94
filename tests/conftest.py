"""Shared fixtures. Tests render headless through Mesa's EGL (set by sb3_achgn.envs when there is no display)."""

import os

import mujoco
import numpy as np
import pytest
import torch as th

from sb3_achgn.data import Windows, generate_trajectories
from sb3_achgn.envs import SYSTEMS


def pytest_configure(config: pytest.Config) -> None:
    """Under pytest-xdist (``make test`` runs ``-n 2``), one torch thread per worker: the workers already fill the
    cores. Two suites side by side with torch's default threads on 2 cores took the quickstart test from 37 s to
    400 s (OpenMP threads spinning against each other)."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        th.set_num_threads(1)


@pytest.fixture(params=list(SYSTEMS))
def system(request: pytest.FixtureRequest) -> str:
    """Each of the seven systems in turn, as dm_control's suite tests iterate over tasks."""
    return request.param


@pytest.fixture(scope="module")
def windows() -> Windows:
    """Tiny cartpole training windows: 8 trajectories of 60 steps, 8-step windows every 4 steps."""
    return generate_trajectories("cartpole", 8, 60, seed=0).windows(8, stride=4)


@pytest.fixture(scope="module")
def val() -> Windows:
    """Held-out cartpole test windows (32 steps) from other trajectories."""
    return generate_trajectories("cartpole", 4, 64, seed=9).test_windows()


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a test module: its batches are tiny, and more intra-op threads only contend with
    whatever else runs on the CPUs (a module uses it with ``pytestmark = pytest.mark.usefixtures("one_thread")``)."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.fixture(scope="session")
def full_mass_matrix():
    """MuJoCo's dense mass matrix ``(model, data) -> (nv, nv)``; ``mj_fullM`` takes ``(m, d, dst)`` from MuJoCo 4,
    ``(m, dst, qM)`` before."""

    def dense(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        full = np.zeros((model.nv, model.nv))
        if int(mujoco.__version__.split(".")[0]) >= 4:
            mujoco.mj_fullM(model, data, full)
        else:
            mujoco.mj_fullM(model, full, data.qM)
        return full

    return dense

"""Batched trajectory generation for the seven systems, datasets and training/test windows."""

from sb3_achgn.data.dataset import (
    GENERATOR_VERSION,
    TEST_WINDOW_STEPS,
    DatasetFileError,
    TrajectoryDataset,
    Windows,
)
from sb3_achgn.data.generate import generate_trajectories, generate_with_env_loop, reset_states, uniform_actions

__all__ = [
    "GENERATOR_VERSION",
    "TEST_WINDOW_STEPS",
    "DatasetFileError",
    "TrajectoryDataset",
    "Windows",
    "generate_trajectories",
    "generate_with_env_loop",
    "reset_states",
    "uniform_actions",
]

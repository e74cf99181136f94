"""Batched trajectory generation for the seven systems, datasets and training/test windows."""

from sb3_achgn.data.dataset import (
    GENERATOR_VERSION,
    TEST_WINDOW_STEPS,
    DatasetFileError,
    TrajectoryDataset,
    Windows,
)
from sb3_achgn.data.generate import (
    CART_RANGE,
    INITIAL_STATE_DISTRIBUTIONS,
    InitialStates,
    generate_trajectories,
    generate_with_env_loop,
    reset_states,
    sample_initial_states,
    system_energy,
    uniform_actions,
)

__all__ = [
    "CART_RANGE",
    "GENERATOR_VERSION",
    "INITIAL_STATE_DISTRIBUTIONS",
    "TEST_WINDOW_STEPS",
    "DatasetFileError",
    "InitialStates",
    "TrajectoryDataset",
    "Windows",
    "generate_trajectories",
    "generate_with_env_loop",
    "reset_states",
    "sample_initial_states",
    "system_energy",
    "uniform_actions",
]

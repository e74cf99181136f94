"""Batched trajectory generation for the seven systems (and Gymnasium MuJoCo tasks with a layout), rendered frames
(and environments observed through them), datasets and training/test windows."""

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
    generate_trajectories,
    generate_with_env_loop,
    reset_states,
    sample_initial_states,
    system_energy,
)
from sb3_achgn.data.inputs import InitialStates, uniform_actions
from sb3_achgn.data.pixel_env import PixelObservations, make_pixel_env
from sb3_achgn.data.render import FRAME_SIZE, FrameRenderer, default_extent, render_frames, world_to_pixel
from sb3_achgn.data.tasks import generate_task_trajectories, sample_task_states

__all__ = [
    "CART_RANGE",
    "FRAME_SIZE",
    "GENERATOR_VERSION",
    "INITIAL_STATE_DISTRIBUTIONS",
    "TEST_WINDOW_STEPS",
    "DatasetFileError",
    "FrameRenderer",
    "InitialStates",
    "PixelObservations",
    "TrajectoryDataset",
    "Windows",
    "default_extent",
    "generate_task_trajectories",
    "generate_trajectories",
    "generate_with_env_loop",
    "make_pixel_env",
    "render_frames",
    "reset_states",
    "sample_initial_states",
    "sample_task_states",
    "system_energy",
    "uniform_actions",
    "world_to_pixel",
]

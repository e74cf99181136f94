"""Which Gymnasium spaces the world models (and ACHGNDyna) support, with errors that say so."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class UnsupportedSpaceError(TypeError):
    """An observation or action space the world models cannot handle."""


SUPPORTED = "a flat Box observation space and a Box action space (continuous control, state observations)"


def check_spaces(observation_space: gym.Space, action_space: gym.Space) -> tuple[int, int]:
    """``(obs_dim, act_dim)`` of supported spaces; a clear error otherwise."""
    if not isinstance(action_space, gym.spaces.Box):
        raise UnsupportedSpaceError(
            f"{type(action_space).__name__} action spaces are not supported: the world models take {SUPPORTED}."
        )
    if isinstance(observation_space, gym.spaces.Dict | gym.spaces.Tuple):
        raise UnsupportedSpaceError(
            f"{type(observation_space).__name__} observation spaces are not supported: the world models take "
            f"{SUPPORTED}. Flatten them into one Box with gymnasium.wrappers.FlattenObservation."
        )
    if not isinstance(observation_space, gym.spaces.Box):
        # Discrete, MultiDiscrete, MultiBinary, ...: labels, not a state that evolves continuously
        raise UnsupportedSpaceError(
            f"{type(observation_space).__name__} observation spaces are not supported: the world models take "
            f"{SUPPORTED}, and a {type(observation_space).__name__} observation is a label, not a state whose "
            "dynamics they could learn. Use a model-free agent (stable_baselines3's PPO or DQN) on such a task."
        )
    if len(observation_space.shape) != 1 or np.issubdtype(observation_space.dtype, np.integer):
        raise UnsupportedSpaceError(
            f"observations of shape {observation_space.shape} and dtype {observation_space.dtype} look like images; "
            f"the state world models take {SUPPORTED}. Frame stacks of the seven systems "
            "(sb3_achgn.data.make_pixel_env) go to a pixel world model: world_model='pixel_achgn' "
            "(or 'pixel_hgn', 'pixel_dnn')."
        )
    if len(action_space.shape) != 1:
        raise UnsupportedSpaceError(f"actions of shape {action_space.shape} are not flat: {SUPPORTED} is needed.")
    return int(observation_space.shape[0]), int(action_space.shape[0])


def check_pixel_spaces(observation_space: gym.Space, action_space: gym.Space) -> tuple[int, int, int]:
    """``(n_frames, frame_size, act_dim)`` of a stack of k RGB frames, uint8 ``(3k, S, S)`` channels first (what
    :func:`sb3_achgn.data.make_pixel_env` gives), and a flat Box action space; a clear error otherwise."""
    if not isinstance(action_space, gym.spaces.Box) or len(action_space.shape) != 1:
        raise UnsupportedSpaceError(f"the pixel world models need a flat Box action space, got {action_space}")
    shape = getattr(observation_space, "shape", None)
    is_stack = (
        isinstance(observation_space, gym.spaces.Box) and observation_space.dtype == np.uint8 and len(shape) == 3
        and shape[0] % 3 == 0 and shape[1] == shape[2]
    )  # fmt: skip
    if not is_stack:
        raise UnsupportedSpaceError(
            f"the pixel world models take stacks of RGB frames, uint8 (3k, S, S) channels first, as "
            f"sb3_achgn.data.make_pixel_env gives; got {observation_space}. State observations go to a state world "
            "model (world_model='achgn', 'dnn_residual', ...)."
        )
    return shape[0] // 3, shape[1], int(action_space.shape[0])

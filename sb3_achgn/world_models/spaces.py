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
    if not isinstance(observation_space, gym.spaces.Box):
        raise UnsupportedSpaceError(
            f"{type(observation_space).__name__} observation spaces are not supported: the world models take "
            f"{SUPPORTED}. Flatten Dict observations with gymnasium.wrappers.FlattenObservation."
        )
    if len(observation_space.shape) != 1 or np.issubdtype(observation_space.dtype, np.integer):
        raise UnsupportedSpaceError(
            f"observations of shape {observation_space.shape} and dtype {observation_space.dtype} look like images; "
            f"the world models take {SUPPORTED}."
        )
    if len(action_space.shape) != 1:
        raise UnsupportedSpaceError(f"actions of shape {action_space.shape} are not flat: {SUPPORTED} is needed.")
    return int(observation_space.shape[0]), int(action_space.shape[0])

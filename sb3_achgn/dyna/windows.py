"""Training windows for the world models, cut from an SB3 replay buffer.

A window of T steps is T consecutive transitions of one env column: observations ``(T + 1, obs_dim)``,
actions ``(T, act_dim)`` and rewards ``(T,)``. It never crosses an episode end (a termination or a timeout:
SB3 stores both in ``dones``, and the next observation of such a transition is the episode's terminal one),
nor the write head of the circular buffer, where the newest data meets the oldest. Actions are as SB3 stores
them (for SAC: rescaled to [-1, 1]).
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_achgn.data.dataset import Windows


def _time_order(buffer: ReplayBuffer) -> np.ndarray:
    """Buffer indices from the oldest stored transition to the newest, ``(n_stored,)``."""
    if buffer.full:
        return (buffer.pos + np.arange(buffer.buffer_size)) % buffer.buffer_size
    return np.arange(buffer.pos)


def valid_window_starts(buffer: ReplayBuffer, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """``(ages, envs)`` of every window start: positions in time order and env columns, each ``(n_valid,)``.

    A start at age j is valid when transitions j .. j + steps - 1 are stored and none of j .. j + steps - 2 ends an
    episode (the last one may: its next observation is the terminal one). With ``optimize_memory_usage`` SB3 keeps
    no terminal observations, so no transition of the window may end an episode, and once the buffer is full the
    oldest transition has lost its observation to the newest next observation.
    """
    order = _time_order(buffer)
    compact = buffer.optimize_memory_usage
    if compact and buffer.full:
        order = order[1:]
    n_stored = len(order)
    if n_stored < steps:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ends = buffer.dones[order] > 0.5  # (n_stored, n_envs), in time order
    # episode ends among transitions [j, j + steps - 2] via a cumulative sum: (n_stored + 1, n_envs)
    cumulative = np.concatenate([np.zeros((1, buffer.n_envs), dtype=np.int64), np.cumsum(ends, axis=0)])
    n_starts = n_stored - steps + 1
    starts = np.arange(n_starts)
    checked = steps if compact else steps - 1
    inner_ends = cumulative[starts + checked] - cumulative[starts]  # (n_starts, n_envs)
    ages, envs = np.nonzero(inner_ends == 0)
    return ages + (1 if compact and buffer.full else 0), envs


def sample_buffer_windows(buffer: ReplayBuffer, n: int, steps: int, rng: np.random.Generator) -> Windows:
    """``n`` windows of ``steps`` steps, uniformly among the valid starts (with replacement)."""
    ages, envs = valid_window_starts(buffer, steps)
    if len(ages) == 0:
        raise ValueError(
            f"the replay buffer holds no window of {steps} consecutive steps within one episode yet; "
            "collect more steps first (model_learning_starts) or use a shorter model_window"
        )
    chosen = rng.integers(len(ages), size=n)
    order = _time_order(buffer)  # ages count from the oldest stored transition, as in valid_window_starts
    # (n, 1) + (steps,) -> buffer indices (n, steps) of each window's transitions
    index = order[ages[chosen, None] + np.arange(steps)]
    column = envs[chosen, None]
    first = buffer.observations[index[:, 0], column[:, 0]]  # (n, obs_dim)
    if buffer.optimize_memory_usage:
        following = buffer.observations[(index + 1) % buffer.buffer_size, column]
    else:
        following = buffer.next_observations[index, column]  # (n, steps, obs_dim)
    observations = np.concatenate([first[:, None], following], axis=1)
    actions = buffer.actions[index, column]
    rewards = buffer.rewards[index, column]
    return Windows(observations.astype(np.float64), actions.astype(np.float32), rewards.astype(np.float64))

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


class NoWindowsError(ValueError):
    """The replay buffer holds no (or too few) windows of the steps asked for: too little data yet, or episodes
    shorter than the window."""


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
        raise NoWindowsError(
            f"the replay buffer holds no window of {steps} consecutive steps within one episode yet; "
            "collect more steps first (model_learning_starts) or use a shorter model_window"
        )
    chosen = rng.integers(len(ages), size=n)
    return _gather(buffer, ages[chosen], envs[chosen], steps)


def _gather(buffer: ReplayBuffer, ages: np.ndarray, envs: np.ndarray, steps: int) -> Windows:
    """The windows starting at ``ages`` (time-order positions) of env columns ``envs``, each ``(n,)``."""
    order = _time_order(buffer)
    # (n, 1) + (steps,) -> buffer indices (n, steps) of each window's transitions
    index = order[ages[:, None] + np.arange(steps)]
    column = envs[:, None]
    first = buffer.observations[index[:, 0], column[:, 0]]  # (n, obs_dim)
    if buffer.optimize_memory_usage:
        following = buffer.observations[(index + 1) % buffer.buffer_size, column]
    else:
        following = buffer.next_observations[index, column]  # (n, steps, obs_dim)
    observations = np.concatenate([first[:, None], following], axis=1)
    actions = buffer.actions[index, column]
    rewards = buffer.rewards[index, column]
    if observations.dtype != np.uint8:  # frame stacks stay uint8 (a pixel model's windows are converted later)
        observations = observations.astype(np.float64)
    return Windows(observations, actions.astype(np.float32), rewards.astype(np.float64))


def sample_refit_windows(
    buffer: ReplayBuffer,
    steps: int,
    max_windows: int,
    holdout_fraction: float,
    max_holdout: int,
    rng: np.random.Generator,
) -> tuple[Windows, Windows]:
    """``(train, holdout)`` windows for one refit, the valid starts computed once.

    The held-out windows are the newest ones: they start in the last ``holdout_fraction`` of the stored
    transitions, and no training window overlaps them, so their error is an error on data the model has not
    trained on (random held-out windows of one buffer share transitions with training ones). The newest data is
    also where the current policy goes, where imagination branches. At most ``max_windows`` training windows (drawn
    without replacement among the valid starts) and ``max_holdout`` held-out ones: the cost of a refit is bounded
    by its steps, not by the buffer's size.
    """
    ages, envs = valid_window_starts(buffer, steps)
    n_stored = len(_time_order(buffer))
    cut = int(n_stored * (1.0 - holdout_fraction))
    held = np.nonzero(ages >= cut)[0]
    kept = np.nonzero(ages + steps <= cut)[0]  # a training window ends before the held-out part begins
    if len(held) < 2 or len(kept) == 0:
        raise NoWindowsError(
            f"the replay buffer holds {len(kept)} training and {len(held)} held-out windows of {steps} steps; "
            "collect more steps first (model_learning_starts) or use a shorter model_window"
        )
    held = rng.choice(held, size=min(len(held), max_holdout), replace=False)
    kept = rng.choice(kept, size=min(len(kept), max_windows), replace=False)
    return _gather(buffer, ages[kept], envs[kept], steps), _gather(buffer, ages[held], envs[held], steps)


def longest_refit_window(n_stored: int, n_envs: int, holdout_fraction: float) -> int:
    """The longest window a refit can ever cut from a full buffer of ``n_stored`` transitions per env column (0:
    none), with no episode end anywhere: a training window must end before the newest ``holdout_fraction`` of the
    buffer begins, and at least 2 held-out windows must start within it (:func:`sample_refit_windows`)."""
    cut = int(n_stored * (1.0 - holdout_fraction))
    # A training window of s steps ends by the cut: s <= cut. The held-out starts are [cut, n_stored - s] in each
    # column, n_envs * (n_stored - s - cut + 1) of them, and at least 2 are needed.
    held_starts_needed = 2 if n_envs == 1 else 1
    return max(0, min(cut, n_stored - cut + 1 - held_starts_needed))


def longest_episode(buffer: ReplayBuffer) -> int:
    """The most consecutive stored transitions of one env column within one episode (a window of at most this many
    steps can be cut; the write head of a full buffer splits a run as an episode end does)."""
    order = _time_order(buffer)
    if len(order) == 0:
        return 0
    ends = buffer.dones[order] > 0.5  # (n_stored, n_envs), in time order
    longest = 0
    for column in ends.T:
        # a run ends at each episode end (inclusive) and at the newest transition
        stops = np.flatnonzero(np.append(column[:-1], True))
        lengths = np.diff(np.concatenate([[-1], stops]))
        longest = max(longest, int(lengths.max()))
    return longest


def cut_refit_windows(
    buffer: ReplayBuffer,
    steps: int,
    min_steps: int | None,
    max_windows: int,
    holdout_fraction: float,
    max_holdout: int,
    rng: np.random.Generator,
) -> tuple[Windows, Windows, int]:
    """:func:`sample_refit_windows` of ``steps`` steps, else (with ``min_steps``) of the longest length the buffer
    gives, down to ``min_steps``: at most the longest episode's. Returns ``(train, holdout, steps used)``; raises
    :class:`NoWindowsError` where none can be cut.

    A length that cannot be cut draws nothing from ``rng``: where ``steps`` can be cut, the windows are those of
    :func:`sample_refit_windows` alone.
    """
    lengths = [steps]
    if min_steps is not None and min_steps < steps:
        lengths += list(range(min(longest_episode(buffer), steps - 1), min_steps - 1, -1))
    first_error = None
    for length in lengths:
        try:
            train, holdout = sample_refit_windows(buffer, length, max_windows, holdout_fraction, max_holdout, rng)
        except NoWindowsError as error:
            first_error = first_error or error
            continue
        return train, holdout, length
    shorter = f", nor of {min_steps} steps or more" if min_steps is not None and min_steps < steps else ""
    raise NoWindowsError(f"{first_error}{shorter}")

"""World-model windows from an SB3 replay buffer: never across an episode end or the write head."""

import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_achgn.dyna import sample_buffer_windows, valid_window_starts

# Observations encode where they come from: (episode id, time step, env column, terminal flag).
OBS_SPACE = spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
ACT_SPACE = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)


def filled_buffer(size: int, n_envs: int, n_adds: int, seed: int, optimize_memory_usage: bool = False):
    """Random episode lengths per env column; returns the buffer and every transition's (episode, t) per env."""
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(
        size, OBS_SPACE, ACT_SPACE, n_envs=n_envs, optimize_memory_usage=optimize_memory_usage,
        handle_timeout_termination=not optimize_memory_usage,
    )  # fmt: skip
    episode = np.arange(n_envs) * 1000.0
    t = np.zeros(n_envs)
    remaining = rng.integers(3, 12, size=n_envs)
    for _ in range(n_adds):
        obs = np.stack([episode, t, np.arange(n_envs), np.zeros(n_envs)], -1).astype(np.float32)
        done = remaining == 1
        next_obs = np.stack([episode, t + 1, np.arange(n_envs), done.astype(float)], -1).astype(np.float32)
        infos = [{"TimeLimit.truncated": bool(d and rng.random() < 0.5)} for d in done]
        buffer.add(obs, next_obs, t[:, None].astype(np.float32) / 100, t.astype(np.float32), done, infos)
        t, remaining = t + 1, remaining - 1
        episode = np.where(done, episode + 1, episode)
        t = np.where(done, 0.0, t)
        remaining = np.where(done, rng.integers(3, 12, size=n_envs), remaining)
    return buffer


@pytest.mark.parametrize(("size", "n_envs", "n_adds"), [(200, 1, 120), (50, 2, 130), (37, 2, 37), (64, 3, 500)])
def test_windows_are_consecutive_steps_of_one_episode(size, n_envs, n_adds):
    buffer = filled_buffer(size, n_envs, n_adds, seed=size)
    windows = sample_buffer_windows(buffer, 400, 5, np.random.default_rng(0))
    obs = windows.observations  # (400, 6, 4)
    assert obs.shape == (400, 6, 4) and windows.actions.shape == (400, 5, 1) and windows.rewards.shape == (400, 5)
    assert np.all(obs[:, :, 0] == obs[:, :1, 0])  # one episode
    assert np.all(obs[:, :, 2] == obs[:, :1, 2])  # one env column
    np.testing.assert_array_equal(np.diff(obs[:, :, 1], axis=1), 1.0)  # consecutive time steps
    assert np.all(obs[:, :-1, 3] == 0)  # only the last observation may be terminal
    np.testing.assert_allclose(windows.rewards, obs[:, :-1, 1])  # rewards and actions travel with their steps
    np.testing.assert_allclose(windows.actions[..., 0], obs[:, :-1, 1] / 100, rtol=1e-6)
    if buffer.full:  # wrapped: windows only from what the buffer still holds
        stored = {tuple(row) for row in buffer.observations.reshape(-1, 4)[:, :3]}
        assert all(tuple(o) in stored for o in obs[:, 0, :3])


def test_every_valid_start_is_found_and_none_crosses_the_write_head():
    buffer = filled_buffer(60, 2, 47, seed=3)  # SB3 keeps 60 // 2 = 30 rows of 2 envs: wrapped
    rows = buffer.buffer_size
    assert buffer.full and rows == 30
    ages, envs = valid_window_starts(buffer, 4)
    order = (buffer.pos + np.arange(rows)) % rows
    expected = set()
    for env in range(2):
        for age in range(rows - 4 + 1):
            index = order[age : age + 4]
            if not buffer.dones[index[:-1], env].any():
                expected.add((age, env))
    assert set(zip(ages.tolist(), envs.tolist(), strict=True)) == expected
    assert len(expected) > 10


def test_memory_optimized_buffers_drop_windows_that_need_lost_observations():
    buffer = filled_buffer(40, 2, 90, seed=5, optimize_memory_usage=True)
    windows = sample_buffer_windows(buffer, 300, 4, np.random.default_rng(1))
    obs = windows.observations
    assert np.all(obs[:, :, 0] == obs[:, :1, 0]) and np.all(obs[:, :, 3] == 0)
    np.testing.assert_array_equal(np.diff(obs[:, :, 1], axis=1), 1.0)


def test_too_little_data_is_a_clear_error():
    buffer = filled_buffer(100, 1, 2, seed=0)
    with pytest.raises(ValueError, match="no window of 16 consecutive steps"):
        sample_buffer_windows(buffer, 4, 16, np.random.default_rng(0))

"""The closed-form task functions against the real Gymnasium envs: rewards, terminations, batching, dtypes, ids."""

from functools import cache
from typing import NamedTuple

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_achgn.envs.task_functions import TASK_FUNCTIONS, TaskFunctions, task_functions

REWARD_TASKS = ["Pendulum-v1", "InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Reacher-v5"]
TERMINATION_ONLY_TASKS = ["Hopper-v5", "Walker2d-v5"]
TERMINATING_TASKS = ["InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Hopper-v5", "Walker2d-v5"]
ALL_TASKS = REWARD_TASKS + TERMINATION_ONLY_TASKS
STEPS = 300


class Transitions(NamedTuple):
    """What the env did on ``STEPS`` random steps, in float64."""

    obs: th.Tensor  # (N, obs_dim)
    action: th.Tensor  # (N, act_dim), as passed to env.step
    next_obs: th.Tensor  # (N, obs_dim)
    reward: th.Tensor  # (N,)
    terminated: th.Tensor  # (N,) bool


@cache
def rollout(env_id: str, seed: int = 0) -> Transitions:
    """Seeded random actions, resetting at episode ends, so that terminating steps are included."""
    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    # 1.5 times the action box: Pendulum's reward clips u, Reacher's charges the action as given.
    low, high = 1.5 * env.action_space.low, 1.5 * env.action_space.high
    rows: list[tuple[np.ndarray, np.ndarray, np.ndarray, float, bool]] = []
    for _ in range(STEPS):
        action = rng.uniform(low, high)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, next_obs, float(reward), bool(terminated)))
        obs = env.reset()[0] if terminated or truncated else next_obs
    env.close()
    obs_, action_, next_obs_, reward_, terminated_ = (np.asarray(column) for column in zip(*rows, strict=True))
    float64 = [th.as_tensor(x, dtype=th.float64) for x in (obs_, action_, next_obs_, reward_)]
    return Transitions(*float64, th.as_tensor(terminated_))


def near_tip_boundary(next_obs: th.Tensor, margin: float = 5e-3) -> th.Tensor:
    """InvertedDoublePendulum rows ``(N,)`` whose tip height, from the two hinge angles, is within margin of 1."""
    q1 = th.atan2(next_obs[:, 1], next_obs[:, 3])
    q2 = th.atan2(next_obs[:, 2], next_obs[:, 4])
    tip_height = 0.6 * (th.cos(q1) + th.cos(q1 + q2))  # inverted_double_pendulum.xml: poles of 0.6
    return (tip_height - 1.0).abs() < margin


def task(env_id: str) -> TaskFunctions:
    found = task_functions(env_id)
    assert found is not None, env_id
    return found


@pytest.mark.parametrize("env_id", REWARD_TASKS)
def test_reward_matches_env(env_id: str) -> None:
    data = rollout(env_id)
    reward_fn = task(env_id).reward
    assert reward_fn is not None
    reward = reward_fn(data.obs, data.action, data.next_obs)  # (N,)
    assert reward.shape == (STEPS,) and reward.dtype == th.float64
    scale = max(1.0, data.reward.abs().max().item())
    error = (reward - data.reward).abs()  # (N,)
    if env_id == "InvertedDoublePendulum-v5":
        # Off by MuJoCo's RK4 stage lag (the function's docstring): tight on most rows, within 1e-3 on all rows
        # away from the termination boundary and from the +-10 velocity clip, an upper bound past the clip.
        clipped = (data.next_obs[:, 6:8].abs() >= 10.0).any(-1)
        rows = ~clipped & ~near_tip_boundary(data.next_obs)
        assert rows.float().mean() > 0.9
        assert error[rows].median() < 1e-5 * scale and error[rows].max() < 1e-3 * scale
        assert (reward[clipped] >= data.reward[clipped]).all()
        return
    # Pendulum's observations are float32, so float32 precision; the MuJoCo envs' are float64 and agree to ~1e-12.
    assert error.max() < 1e-5 * scale


@pytest.mark.parametrize("env_id", ALL_TASKS)
def test_termination_matches_env(env_id: str) -> None:
    data = rollout(env_id)
    terminated = task(env_id).termination(data.obs, data.action, data.next_obs)  # (N,)
    assert terminated.dtype == th.bool and terminated.shape == (STEPS,)
    rows = th.ones(STEPS, dtype=th.bool)
    if env_id == "InvertedDoublePendulum-v5":
        rows = ~near_tip_boundary(data.next_obs)  # the env's tip height lags by at most ~5e-3 m
        assert rows.float().mean() > 0.95
    assert th.equal(terminated[rows], data.terminated[rows])
    if env_id in TERMINATING_TASKS:
        assert data.terminated.any() and not data.terminated.all()  # both outcomes were checked
    else:
        assert not data.terminated.any()


@pytest.mark.parametrize("env_id", TERMINATION_ONLY_TASKS)
def test_health_check_on_random_states(env_id: str) -> None:
    """Hopper's and Walker2d's ``is_healthy`` on states set directly, far past every default range."""
    env = gym.make(env_id).unwrapped
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    termination = task(env_id).termination
    outcomes = []
    for _ in range(200):
        qpos = rng.uniform(-120.0, 120.0, env.model.nq)  # joint angles past Hopper's (-100, 100) state range
        qpos[1] = rng.uniform(0.5, 2.2)  # torso height, across both envs' healthy_z_range
        qpos[2] = rng.uniform(-1.5, 1.5)  # torso angle, across both healthy_angle_range
        # Velocities within +-100: past that Hopper's check needs the unclipped qvel the observation lacks.
        qvel = rng.uniform(-50.0, 50.0, env.model.nv)
        env.set_state(qpos, qvel)
        next_obs = th.as_tensor(env._get_obs())[None]  # (1, obs_dim)
        terminated = termination(next_obs, th.zeros(1, env.model.nu, dtype=th.float64), next_obs)
        assert terminated.item() == (not env.is_healthy)
        outcomes.append(terminated.item())
    env.close()
    assert any(outcomes) and not all(outcomes)


@pytest.mark.parametrize("env_id", TERMINATION_ONLY_TASKS)
def test_termination_only_tasks_have_no_reward(env_id: str) -> None:
    assert task(env_id).reward is None


@pytest.mark.parametrize("env_id", ALL_TASKS)
def test_batched_equals_per_row(env_id: str) -> None:
    data = rollout(env_id)
    functions = task(env_id)
    for fn in (functions.reward, functions.termination):
        if fn is None:
            continue
        batched = fn(data.obs, data.action, data.next_obs)  # (N,)
        per_row = th.cat([fn(data.obs[i : i + 1], data.action[i : i + 1], data.next_obs[i : i + 1]) for i in range(50)])
        assert per_row.shape == (50,)
        th.testing.assert_close(batched[:50], per_row, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("env_id", ALL_TASKS)
def test_float32_and_device(env_id: str) -> None:
    data = rollout(env_id)
    functions = task(env_id)
    single = [x.float() for x in (data.obs, data.action, data.next_obs)]
    terminated = functions.termination(*single)
    assert terminated.dtype == th.bool
    assert th.equal(terminated, functions.termination(data.obs, data.action, data.next_obs))
    if functions.reward is not None:
        reward = functions.reward(*single)
        assert reward.dtype == th.float32
        th.testing.assert_close(
            reward.double(), functions.reward(data.obs, data.action, data.next_obs), rtol=1e-4, atol=1e-4
        )
    # A tensor made without the input's device would come out on the CPU, not on "meta".
    meta = [x.to("meta") for x in (data.obs, data.action, data.next_obs)]
    for fn in (functions.reward, functions.termination):
        if fn is not None:
            out = fn(*meta)
            assert out.device.type == "meta" and out.shape == (STEPS,)


def test_lookup() -> None:
    assert task_functions("Unknown-v0") is None
    assert task_functions(None) is None
    # A namespaced id is another registry entry (this package's own Pendulum has its own reward).
    assert task_functions("sb3_achgn/Pendulum-v0") is None
    assert sorted(TASK_FUNCTIONS) == sorted(ALL_TASKS)
    for env_id, functions in TASK_FUNCTIONS.items():
        assert functions.env_id == env_id and env_id in gym.registry
        assert task_functions(env_id) is functions


def test_wrong_observation_size_raises() -> None:
    """Hopper built with ``exclude_current_positions_from_observation=False`` has 12 entries, shifted by one."""
    obs = th.zeros(4, 12)
    with pytest.raises(ValueError, match="11 entries"):
        task("Hopper-v5").termination(obs, th.zeros(4, 3), obs)


def test_pendulum_whole_range_draws_are_the_env_observations_of_every_reachable_state() -> None:
    draws = task("Pendulum-v1").whole_range(2000, np.random.default_rng(3))
    again = task("Pendulum-v1").whole_range(2000, np.random.default_rng(3))
    np.testing.assert_array_equal(draws, again)
    env = gym.make("Pendulum-v1")
    env.reset(seed=0)
    assert draws.dtype == np.float32 and draws.shape == (2000, 3)
    assert all(env.observation_space.contains(row) for row in draws)
    for row in draws[:20]:  # each is the observation of the state (theta, theta_dot) it was drawn from
        env.unwrapped.state = np.array([np.arctan2(row[1], row[0]), row[2]], dtype=np.float64)
        np.testing.assert_allclose(env.unwrapped._get_obs(), row, atol=1e-6)
    # falling from upright at rest reaches sqrt(3 g / l * 2) = 7.7 rad/s at the bottom (g = 10, l = 1); resets stay
    # within 1 rad/s; the draws cover the circle and speeds beyond the fall's
    env.unwrapped.state = np.array([1e-3, 0.0])
    fastest = max(abs(env.step(np.zeros(1))[0][2]) for _ in range(100))
    assert 7.0 < fastest < 8.0
    assert np.abs(draws[:, 2]).max() > fastest and np.histogram(np.arctan2(draws[:, 1], draws[:, 0]), 8)[0].min() > 180
    assert all(functions.whole_range is None for env_id, functions in TASK_FUNCTIONS.items() if env_id != "Pendulum-v1")

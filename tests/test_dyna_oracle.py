"""The Dyna imagining through the true dynamics: exact against the environments' own step, and in the benchmark."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from test_dyna import agent

from sb3_achgn.benchmarks.rl import RLPreset, run_one, split_algo
from sb3_achgn.dyna import TrueDynamicsModelEnv, true_dynamics
from sb3_achgn.envs.systems import SYSTEMS

LAYOUT_TASKS = ["InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Reacher-v5"]


@pytest.mark.parametrize("env_id", ["Pendulum-v1", *(spec.env_id for spec in SYSTEMS.values()), *LAYOUT_TASKS])
def test_true_dynamics_equal_the_environments_own_step(env_id):
    env = gym.make(env_id)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=1)
    observations, actions, next_observations = [], [], []
    for _ in range(200):
        action = env.action_space.sample()
        next_obs, _, terminated, truncated, _ = env.step(action)
        observations.append(obs), actions.append(action), next_observations.append(next_obs)
        obs = env.reset()[0] if terminated or truncated else next_obs  # the inverted pendulums fall in a few steps
    predicted = true_dynamics(env_id)(np.array(observations, np.float64), np.array(actions, np.float64))
    tolerance = 1e-6 if env_id == "Pendulum-v1" else 1e-12  # Pendulum-v1 observes float32
    np.testing.assert_allclose(predicted, np.array(next_observations), rtol=0, atol=tolerance)


def test_unknown_dynamics_are_refused_with_the_known_ones():
    known = r"knows Pendulum-v1, pendulum, reacher.*Reacher-v5"
    with pytest.raises(ValueError, match=rf"no exact dynamics for 'Hopper-v5'.*{known}"):
        true_dynamics("Hopper-v5")


def test_a_dyna_with_the_true_dynamics_imagines_exact_transitions_and_rewards():
    model = agent("pendulum", world_model="dnn_residual", rollout_horizon=3)
    model.model_env = TrueDynamicsModelEnv(
        "pendulum", model.world_model, model._imagined_reward, model._imagined_done, model._to_env_action
    )
    model.learn(150)
    rollout = model.imagine(20)
    assert len(rollout) == 60  # no branch dropped: exact states are never out of bounds
    obs, actions = rollout.observations.double().numpy(), rollout.actions.double().numpy()
    env = gym.make(SYSTEMS["pendulum"].env_id).unwrapped
    env.reset(seed=0)
    for i in range(0, 60, 7):  # each transition against the env stepped from the same state
        q, q_dot = env.physics_spec.obs_to_generalized(obs[i])
        env.set_state(q, q_dot)
        env._obs = obs[i]
        next_obs, reward, *_ = env.step(actions[i])  # the actions are in [-1, 1], the env's units here
        np.testing.assert_allclose(rollout.next_observations[i].double().numpy(), next_obs, atol=1e-6)
        assert rollout.rewards[i].item() == pytest.approx(reward, abs=1e-5)
    # branches continue from their own imagined states: step t + 1 starts where step t ended
    th.testing.assert_close(rollout.observations[20:40], rollout.next_observations[:20])


def test_the_benchmark_names_the_oracle_and_refuses_it_on_frames(tmp_path):
    assert split_algo("oracle") == ("sac", "oracle") and split_algo("crossq:oracle") == ("crossq", "oracle")
    with pytest.raises(ValueError, match="unknown algorithm 'dreamer:oracle'"):
        split_algo("dreamer:oracle")
    preset = RLPreset(("pendulum",), ("oracle",), (0,), timesteps=100, eval_freq=50, eval_episodes=1, frame_size=32)
    with pytest.raises(ValueError, match="the true dynamics step state vectors, not frames; drop --frame-size"):
        run_one("pendulum", "oracle", 0, preset, tmp_path)

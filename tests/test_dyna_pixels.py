"""ACHGNDyna on rendered frames: stacks to the pixel models' frames and back, windows of a replay buffer of stacks,
imagined stacks that are the model's own prediction, the agent's save and load, and clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_achgn.benchmarks.rl_presets import PRESETS, split_algo
from sb3_achgn.data import make_pixel_env, render_frames
from sb3_achgn.dreamer import ACHGNDreamer
from sb3_achgn.dyna import ACHGNDyna, sample_buffer_windows
from sb3_achgn.dyna.pixels import PixelFeatures, PixelModelEnv
from sb3_achgn.world_models import UnsupportedSpaceError
from sb3_achgn.world_models.pixels import (
    frames_to_observations,
    frames_to_stack_channels,
    make_pixel_world_model,
    stack_windows,
    stacks_to_frames,
)

SIZE = 16
TINY_MODEL = {"conv_width": 8, "hidden_size": 32, "hamiltonian_sizes": (32, 32)}
FAST = dict(
    learning_starts=40, batch_size=16, gradient_steps=1, buffer_size=400, model_learning_starts=60,
    model_train_freq=60, model_gradient_steps=10, model_eval_every=5, model_batch_size=4, model_window=3,
    model_max_windows=100, branches_per_step=2, rollout_freq=20, imagined_buffer_steps=50, ensemble_size=1,
    n_elites=1, seed=0, world_model_kwargs=TINY_MODEL,
    policy_kwargs={"features_extractor_class": PixelFeatures, "features_extractor_kwargs": {"width": 8},
                   "net_arch": [32, 32]},
)  # fmt: skip


def pixel_agent(**kwargs) -> ACHGNDyna:
    env = make_pixel_env("pendulum", SIZE, max_episode_steps=50)
    return ACHGNDyna("CnnPolicy", env, world_model="pixel_achgn", **{**FAST, **kwargs})


def rollout_stacks(steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stacks ``(steps + 1, 9, S, S)``, actions ``(steps, 1)`` and poses ``(steps + 1, nq)`` of one pendulum run."""
    env = make_pixel_env("pendulum", SIZE)
    stack, _ = env.reset(seed=0)
    stacks, poses, actions = [stack], [env.unwrapped.data.qpos.copy()], []
    for t in range(steps):
        action = np.array([np.sin(0.3 * t)], dtype=np.float32)
        stack, *_ = env.step(action)
        stacks.append(stack), poses.append(env.unwrapped.data.qpos.copy()), actions.append(action)
    env.close()
    return np.array(stacks), np.array(actions), np.array(poses)


def test_stacks_become_the_pixel_models_frames_and_back():
    stacks, _, poses = rollout_stacks(4)
    frames = stacks_to_frames(th.as_tensor(stacks))  # (5, 3, S * S * 3)
    assert frames.shape == (5, 3, SIZE * SIZE * 3) and frames.dtype == th.float32
    # the newest frame of a stack is the rendering of the state it was taken at, as the pixel models read frames
    rendered = frames_to_observations(render_frames("pendulum", poses, SIZE))
    np.testing.assert_array_equal(frames[:, -1].numpy(), rendered)
    np.testing.assert_array_equal(frames_to_stack_channels(frames[:, -1], SIZE).numpy(), stacks[:, -3:])


def test_windows_of_a_buffer_of_stacks_are_the_rendered_frames_in_order():
    stacks, actions, poses = rollout_stacks(8)
    env = make_pixel_env("pendulum", SIZE)
    buffer = ReplayBuffer(20, env.observation_space, env.action_space)
    for t in range(8):
        buffer.add(stacks[t][None], stacks[t + 1][None], actions[t][None], np.zeros(1), np.zeros(1), [{}])
    windows = sample_buffer_windows(buffer, 16, 4, np.random.default_rng(0))
    assert windows.observations.dtype == np.uint8  # stacks stay uint8 until the model's windows are cut
    model_windows = stack_windows(windows, n_frames=3)
    assert model_windows.observations.shape == (16, 3 + 4, SIZE * SIZE * 3)
    rendered = frames_to_observations(render_frames("pendulum", poses, SIZE))
    first_actions = windows.actions[:, 0, 0]
    pairs = zip(windows.observations, model_windows.observations, model_windows.actions, strict=True)
    for window, frames_of, acts in pairs:
        # the time step of its first stack (the pendulum starts at rest: match the whole window, not its first stack)
        start = next(t for t in range(5) if np.array_equal(stacks[t : t + 5], window))
        # the seed's frames are those of t-2, t-1, t (clamped at the reset, whose stack repeats its first frame)
        expected = [rendered[max(start + j, 0)] for j in range(-2, 5)]
        np.testing.assert_array_equal(frames_of, np.array(expected))
        np.testing.assert_array_equal(acts[2:], actions[start : start + 4])  # the models act from entry k - 1
        np.testing.assert_array_equal(acts[:2], 0.0)
    assert len(set(first_actions.tolist())) > 1  # windows from several starts


def test_an_imagined_stack_is_the_models_next_frame_shifted_in():
    model = make_pixel_world_model("pixel_achgn", system="pendulum", frame_size=SIZE, **TINY_MODEL)
    stacks, actions, _ = rollout_stacks(5)
    env = PixelModelEnv(model, reward_fn=lambda o, a, n: th.zeros(len(o)))
    obs, act = th.as_tensor(stacks[2:5]).float(), th.as_tensor(actions[2:5])
    next_stacks, spread = env.predict(obs, act)
    assert spread is None and next_stacks.shape == obs.shape
    np.testing.assert_array_equal(next_stacks[:, :6].numpy(), obs[:, 3:].numpy())  # the two newer frames move up
    with th.no_grad():
        frame = model.decode(model.step(model.encode(stacks_to_frames(obs)), act))
    expected = (frame.reshape(3, SIZE, SIZE, 3).permute(0, 3, 1, 2) * 255.0).round()
    np.testing.assert_array_equal(next_stacks[:, 6:].numpy(), expected.numpy())
    rollout = env.rollout(obs, lambda o: th.zeros(len(o), 1), horizon=3)
    assert len(rollout) == 9 and rollout.observations.shape == (9, 9, SIZE, SIZE)
    np.testing.assert_array_equal(rollout.observations[3:6].numpy(), rollout.next_observations[:3].numpy())


def test_the_agent_on_frames_imagines_stacks_and_loads_without_its_env(tmp_path):
    agent = pixel_agent()
    agent.learn(130)
    assert agent.reward_source == "learned" and agent.termination_source == "never"
    assert agent.last_refit is not None and agent.last_refit.best_val_mae < agent.last_refit.initial_val_mae
    imagined = agent.imagined_buffer
    n = imagined.size()
    assert n > 0 and imagined.observations.dtype == np.uint8
    # an imagined transition shifts its stack by one frame, as a real one does
    np.testing.assert_array_equal(imagined.next_observations[:n, 0, :6], imagined.observations[:n, 0, 3:])
    agent.save(tmp_path / "pixels")
    loaded = ACHGNDyna.load(tmp_path / "pixels")  # no env: the frame size and stack come from the archive
    assert loaded.pixel_model and isinstance(loaded.model_env, PixelModelEnv)
    stacks = th.as_tensor(rollout_stacks(3)[0])
    with th.no_grad():
        latents = [m.world_model.encode(stacks_to_frames(stacks.float())) for m in (agent, loaded)]
    th.testing.assert_close(latents[0], latents[1], rtol=0, atol=0)
    np.testing.assert_array_equal(
        agent.predict(stacks.numpy(), deterministic=True)[0], loaded.predict(stacks.numpy(), deterministic=True)[0]
    )


def test_the_latent_reward_head_fits_the_buffers_rewards():
    agent = pixel_agent()
    agent.learn(130)
    batch = agent.replay_buffer.sample(256)
    obs, act, nxt = batch.observations.float(), batch.actions.float(), batch.next_observations.float()

    def error() -> float:
        with th.no_grad():
            return float(((agent._imagined_reward(obs, act, nxt) - batch.rewards.flatten()) ** 2).mean())

    start = error()
    agent._train_heads(300)
    assert error() < 0.3 * start


def test_wrong_pairs_of_observations_and_models_are_refused_with_the_fix():
    with pytest.raises(UnsupportedSpaceError, match="pixel world model: world_model='pixel_achgn'"):
        ACHGNDyna("CnnPolicy", make_pixel_env("pendulum", SIZE), world_model="achgn")
    with pytest.raises(UnsupportedSpaceError, match="State observations go to a state world model"):
        ACHGNDyna("MlpPolicy", "pendulum", world_model="pixel_achgn", ensemble_size=1, n_elites=1)
    with pytest.raises(ValueError, match="pass ensemble_size=1, n_elites=1"):
        ACHGNDyna("CnnPolicy", make_pixel_env("pendulum", SIZE), world_model="pixel_dnn", ensemble_size=2)
    # left to its default, a pixel model's ensemble is the single model it can be
    single = pixel_agent(ensemble_size=None, n_elites=None)
    assert (single.ensemble_size, single.n_elites) == (1, 1) and single.world_model.name == "pixel_achgn"
    with pytest.raises(ValueError, match="ACHGNDreamer trains its actor through a state world model"):
        ACHGNDreamer("CnnPolicy", make_pixel_env("pendulum", SIZE), world_model="pixel_achgn")
    with pytest.raises(ValueError, match="power of two"):
        PixelFeatures(make_pixel_env("pendulum", 24).observation_space)


def test_the_rl_benchmark_runs_pixel_agents():
    assert split_algo("pixel_achgn") == ("sac", "pixel_achgn")
    preset = PRESETS["pixels-cpu"]
    assert preset.frame_size == 32 and preset.algos == ("sac", "pixel_achgn")
    # its Dyna settings build an agent (a pixel model is a single model: ensemble_size 1)
    agent = ACHGNDyna(
        "CnnPolicy", make_pixel_env("pendulum", 32), world_model="pixel_achgn", **preset.dyna_kwargs,
        policy_kwargs={"features_extractor_class": PixelFeatures}, **preset.sac_kwargs,
    )  # fmt: skip
    assert agent.world_model.frame_size == 32 and agent.world_model.n_encoder_frames == 3
    assert agent.imagined_buffer.buffer_size == 10 * 250

"""The pixel observation wrapper: Gymnasium's checker, frames that are the renderings of the states visited, in order,
determinism for a seed, an image space SB3 accepts as it is, and clear errors."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first

from sb3_achgn.data import PixelObservations, make_pixel_env, render_frames


@pytest.mark.filterwarnings("ignore:.*is different from the unwrapped version")
def test_gymnasium_accepts_it_and_sb3_takes_it_as_a_channels_first_image() -> None:
    env = make_pixel_env("cartpole", frame_size=16, n_frames=2)
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (6, 16, 16)
    assert is_image_space(env.observation_space) and is_image_space_channels_first(env.observation_space)
    env.close()


def test_the_stack_holds_the_renderings_of_the_last_states_oldest_first() -> None:
    env = make_pixel_env("pendulum", frame_size=16, n_frames=3)
    observation, _ = env.reset(seed=0)
    poses = [env.unwrapped.data.qpos.copy()]
    # After a reset: three copies of the first frame
    first = render_frames("pendulum", poses[0], 16).transpose(2, 0, 1)
    np.testing.assert_array_equal(observation, np.tile(first, (3, 1, 1)))
    for _ in range(4):
        observation, *_ = env.step(np.array([1.0]))
        poses.append(env.unwrapped.data.qpos.copy())
    expected = render_frames("pendulum", np.array(poses[-3:]), 16)  # (3, S, S, 3), oldest first
    np.testing.assert_array_equal(observation, expected.transpose(0, 3, 1, 2).reshape(9, 16, 16))
    assert not np.array_equal(observation[:3], observation[6:])  # the pendulum moved
    env.close()


def test_the_same_seed_gives_the_same_frames() -> None:
    def episode() -> np.ndarray:
        env = make_pixel_env("acrobot", frame_size=16)
        env.action_space.seed(1)
        frames = [env.reset(seed=3)[0]]
        frames += [env.step(env.action_space.sample())[0] for _ in range(5)]
        env.close()
        return np.stack(frames)

    np.testing.assert_array_equal(episode(), episode())


def test_other_envs_and_bad_stacks_are_refused() -> None:
    import gymnasium as gym

    with pytest.raises(TypeError, match="not one of them"):
        PixelObservations(gym.make("Pendulum-v1"))
    with pytest.raises(ValueError, match="n_frames must be at least 1"):
        make_pixel_env("pendulum", n_frames=0)

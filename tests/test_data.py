"""Batched trajectories: equal to the env.step loop, deterministic, saved and loaded whole, cut into windows."""

import json

import numpy as np
import pytest

from sb3_achgn.data import (
    GENERATOR_VERSION,
    DatasetFileError,
    TrajectoryDataset,
    generate_trajectories,
    generate_with_env_loop,
    uniform_actions,
)
from sb3_achgn.data.preview import main as preview_main
from sb3_achgn.envs import UnknownEnvironmentError, get_physics_spec


def test_batched_generator_equals_the_env_step_loop(system):
    spec = get_physics_spec(system)
    batched = generate_trajectories(system, 6, 60, seed=11, n_threads=2, chunk_size=4)
    loop = generate_with_env_loop(system, 6, 60, seed=11)
    assert batched.observations.shape == (6, 61, spec.obs_dim)
    assert batched.actions.shape == (6, 60, spec.act_dim) and batched.rewards.shape == (6, 60)
    # Same MuJoCo steps from the same states: bit for bit, not merely close.
    np.testing.assert_array_equal(batched.observations, loop.observations)
    np.testing.assert_array_equal(batched.actions, loop.actions)
    np.testing.assert_array_equal(batched.rewards, loop.rewards)


def test_given_actions_are_applied_and_clipped():
    actions = np.random.default_rng(0).uniform(-3, 3, size=(3, 40, 2))
    batched = generate_trajectories("acro3bot", 3, 40, seed=1, actions=actions)
    loop = generate_with_env_loop("acro3bot", 3, 40, seed=1, actions=actions)
    np.testing.assert_array_equal(batched.observations, loop.observations)
    np.testing.assert_array_equal(batched.actions, np.clip(actions, -1, 1))
    assert batched.actions_source == "given"
    pushed = generate_trajectories("acro3bot", 3, 40, seed=1, actions=np.clip(actions, -1, 1))
    np.testing.assert_array_equal(batched.observations, pushed.observations)


def test_same_seed_same_arrays_any_thread_count():
    a = generate_trajectories("cart3pole", 9, 50, seed=5, n_threads=1)
    b = generate_trajectories("cart3pole", 9, 50, seed=5, n_threads=2, chunk_size=2)
    c = generate_trajectories("cart3pole", 9, 50, seed=6)
    np.testing.assert_array_equal(a.observations, b.observations)
    assert not np.array_equal(a.observations, c.observations)
    assert not np.array_equal(a.actions, c.actions)


def test_uniform_actions_cover_the_box():
    actions = uniform_actions(50, 200, 2, seed=0)
    assert actions.dtype == np.float32 and actions.min() >= -1 and actions.max() <= 1
    assert np.mean(actions) == pytest.approx(0.0, abs=0.02)
    assert np.var(actions) == pytest.approx(1 / 3, rel=0.03)  # variance of U(-1, 1)


def test_first_observations_follow_the_reset_distribution():
    dataset = generate_trajectories("cartpole", 500, 1, seed=0)
    q, q_dot = get_physics_spec("cartpole").obs_to_generalized(dataset.observations[:, 0])
    np.testing.assert_array_equal(q_dot, 0.0)
    assert np.std(q[:, 0]) == pytest.approx(0.01, rel=0.15)
    assert np.mean(np.abs(np.abs(q[:, 1]) - np.pi)) == pytest.approx(0.01 * np.sqrt(2 / np.pi), rel=0.15)


def test_bad_arguments_raise_clear_errors():
    with pytest.raises(UnknownEnvironmentError, match="Valid systems"):
        generate_trajectories("cartpol", 2, 10)
    with pytest.raises(ValueError, match=r"shape \(n, length, act_dim\) = \(2, 10, 1\)"):
        generate_trajectories("cartpole", 2, 10, actions=np.zeros((2, 10, 2)))
    with pytest.raises(ValueError, match="NaN or inf"):
        generate_trajectories("cartpole", 1, 2, actions=np.array([[[0.0], [np.nan]]]))
    with pytest.raises(ValueError, match="must be positive"):
        generate_trajectories("cartpole", 0, 10)


def test_save_load_round_trip(tmp_path):
    dataset = generate_trajectories("reacher", 4, 30, seed=2)
    loaded = TrajectoryDataset.load(dataset.save(tmp_path / "sub" / "reacher.npz"))
    for field in ("observations", "actions", "rewards"):
        np.testing.assert_array_equal(getattr(loaded, field), getattr(dataset, field))
        assert getattr(loaded, field).dtype == getattr(dataset, field).dtype
    assert loaded.metadata == dataset.metadata
    assert loaded.metadata == {
        "system": "reacher",
        "dt": 0.02,
        "seed": 2,
        "actions_source": "uniform",
        "generator_version": GENERATOR_VERSION,
    }


def test_load_refuses_foreign_and_outdated_files(tmp_path):
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(DatasetFileError, match="not a sb3_achgn trajectory dataset"):
        TrajectoryDataset.load(tmp_path / "other.npz")
    dataset = generate_trajectories("pendulum", 2, 5)
    old = {**dataset.metadata, "generator_version": GENERATOR_VERSION - 1}
    np.savez(
        tmp_path / "old.npz",
        observations=dataset.observations,
        actions=dataset.actions,
        rewards=dataset.rewards,
        metadata=np.array(json.dumps(old)),
    )
    with pytest.raises(DatasetFileError, match="regenerate it"):
        TrajectoryDataset.load(tmp_path / "old.npz")


def test_windows_are_contiguous_slices():
    dataset = generate_trajectories("pendulum", 3, 40, seed=0)
    windows = dataset.windows(16, stride=4)
    starts = list(range(0, 40 - 16 + 1, 4))
    assert len(windows) == 3 * len(starts)
    assert windows.observations.shape == (len(windows), 17, 3)
    assert windows.actions.shape == (len(windows), 16, 1) and windows.rewards.shape == (len(windows), 16)
    for k, (trajectory, start) in enumerate((i, s) for i in range(3) for s in starts):
        np.testing.assert_array_equal(windows.observations[k], dataset.observations[trajectory, start : start + 17])
        np.testing.assert_array_equal(windows.actions[k], dataset.actions[trajectory, start : start + 16])
        np.testing.assert_array_equal(windows.rewards[k], dataset.rewards[trajectory, start : start + 16])


def test_sampled_windows_are_slices_of_some_trajectory():
    dataset = generate_trajectories("cartpole", 5, 50, seed=0)
    windows = dataset.sample_windows(64, 8, np.random.default_rng(0))
    all_windows = dataset.windows(8, stride=1)
    for observations, actions in zip(windows.observations, windows.actions, strict=True):
        match = np.flatnonzero(np.all(all_windows.observations == observations, axis=(1, 2)))
        assert len(match) == 1
        np.testing.assert_array_equal(all_windows.actions[match[0]], actions)


def test_test_windows_have_32_steps_and_split_holds_out_trajectories():
    dataset = generate_trajectories("acrobot", 10, 100, seed=0)
    train, test = dataset.split(0.3, seed=0)
    assert (train.n_trajectories, test.n_trajectories) == (7, 3)
    train_starts = {tuple(obs) for obs in train.observations[:, 0]}
    assert not train_starts & {tuple(obs) for obs in test.observations[:, 0]}
    windows = test.test_windows()
    assert windows.observations.shape == (3 * 3, 33, 6) and windows.actions.shape == (9, 32, 1)
    chosen = test.test_windows(n=4, seed=1)
    assert len(chosen) == 4
    assert all(np.any(np.all(windows.observations == w, axis=(1, 2))) for w in chosen.observations)
    with pytest.raises(ValueError, match="do not fit"):
        dataset.windows(101)


def test_preview_writes_datasets_and_pictures(tmp_path, capsys):
    output = preview_main(
        ["--systems", "pendulum,cartpole", "--n-trajectories", "3", "--length", "20", "--output", str(tmp_path)]
    )
    assert output == tmp_path
    saved = TrajectoryDataset.load(tmp_path / "cartpole.npz")
    np.testing.assert_array_equal(saved.observations, generate_trajectories("cartpole", 3, 20, seed=0).observations)
    from matplotlib.image import imread

    picture = imread(tmp_path / "pendulum.png")
    assert picture.ndim == 3 and picture.std() > 0.05
    printed = capsys.readouterr().out
    assert "pendulum" in printed and "cartpole" in printed and f"{saved.rewards.mean():.4f}" in printed

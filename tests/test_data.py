"""Batched trajectories: equal to the env.step loop, deterministic, saved and loaded whole, cut into windows;
whole-range initial states and the true energy of states."""

import json
import math

import numpy as np
import pytest

from sb3_achgn.data import (
    CART_RANGE,
    GENERATOR_VERSION,
    DatasetFileError,
    TrajectoryDataset,
    generate_trajectories,
    generate_with_env_loop,
    sample_initial_states,
    system_energy,
    uniform_actions,
)
from sb3_achgn.data.preview import main as preview_main
from sb3_achgn.envs import SYSTEMS, ControlSystemEnv, UnknownEnvironmentError, get_physics_spec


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


def test_given_initial_states_are_used_exactly(system):
    spec = get_physics_spec(system)
    states = sample_initial_states(system, 5, seed=3)
    batched = generate_trajectories(system, 5, 40, seed=3, n_threads=2, chunk_size=2, initial_states=states)
    np.testing.assert_array_equal(batched.observations[:, 0], spec.generalized_to_obs(*states))
    loop = generate_with_env_loop(system, 5, 40, seed=3, initial_states=states)
    np.testing.assert_array_equal(batched.observations, loop.observations)
    np.testing.assert_array_equal(batched.rewards, loop.rewards)
    # The actions still come from the seed alone.
    np.testing.assert_array_equal(batched.actions, generate_trajectories(system, 5, 40, seed=3).actions)


def test_paper_states_are_the_default_path(system):
    """Naming the paper's distribution gives bit for bit what the generator does when given no states."""
    default = generate_trajectories(system, 4, 20, seed=7)
    named = generate_trajectories(system, 4, 20, seed=7, initial_states=sample_initial_states(system, 4, 7, "paper"))
    np.testing.assert_array_equal(default.observations, named.observations)


def test_whole_range_states_cover_the_state_space(system):
    spec = get_physics_spec(system)
    qpos, qvel = sample_initial_states(system, 400, seed=0)
    assert qpos.shape == (400, spec.n) and qvel.shape == (400, spec.n)
    for i, kind in enumerate(spec.coordinates):
        if kind == "hinge":
            assert np.all((qpos[:, i] >= -math.pi) & (qpos[:, i] < math.pi))
            quadrants = np.floor(qpos[:, i] / (math.pi / 2))
            assert set(quadrants) == {-2.0, -1.0, 0.0, 1.0}
        else:
            assert np.all(np.abs(qpos[:, i]) <= CART_RANGE) and np.ptp(qpos[:, i]) > 1.8 * CART_RANGE
        speed = spec.typical_velocity[i]
        assert np.all(np.abs(qvel[:, i]) <= speed) and np.abs(qvel[:, i]).max() > 0.95 * speed
        assert np.mean(qvel[:, i] > 0) == pytest.approx(0.5, abs=0.1)
    again = sample_initial_states(system, 400, seed=0)
    np.testing.assert_array_equal(qpos, again[0])
    np.testing.assert_array_equal(qvel, again[1])
    other = sample_initial_states(system, 400, seed=1)
    assert not np.array_equal(qpos, other[0]) and not np.array_equal(qvel, other[1])


def test_velocity_and_cart_ranges_can_be_overridden():
    qpos, qvel = sample_initial_states("cartpole", 300, seed=0, velocity_range=(0.5, 20.0), cart_range=0.25)
    assert np.abs(qpos[:, 0]).max() <= 0.25 and np.abs(qvel[:, 0]).max() <= 0.5
    assert np.abs(qvel[:, 1]).max() > 15.0


def test_typical_velocities_follow_their_stated_rule(system):
    """Each range is max(sqrt(2 dV / M_ii), sqrt(2 d scale / M_ii)) rounded up to 0.1, as the table beside it says."""
    spec = get_physics_spec(system)
    hanging, rest = np.array(spec.init_qpos), np.zeros(spec.n)
    rise = system_energy(system, rest, rest) - system_energy(system, hanging, rest)  # V(upright) - V(hanging)
    # M_ii = 2 T at the unit velocity of coordinate i: (n, n) velocities, one per row
    mass_diagonal = 2 * (
        system_energy(system, np.tile(hanging, (spec.n, 1)), np.eye(spec.n)) - system_energy(system, hanging, rest)
    )
    speeds = np.sqrt(2 * rise / mass_diagonal)
    for j, i in enumerate(spec.actuated):
        distance = 1.0 if spec.coordinates[i] == "slide" else math.pi
        speeds[i] = max(speeds[i], math.sqrt(2 * distance * spec.action_scale[j] / mass_diagonal[i]))
    np.testing.assert_allclose(spec.typical_velocity, np.ceil(speeds * 10 - 1e-9) / 10, rtol=0, atol=1e-12)


def test_bad_initial_states_raise_clear_errors():
    with pytest.raises(ValueError, match="one of paper, whole_range"):
        sample_initial_states("pendulum", 3, distribution="uniform")
    with pytest.raises(ValueError, match=r"velocity_range must be 2 .* \('q1', 'q2'\)"):
        sample_initial_states("reacher", 3, velocity_range=(1.0,))
    with pytest.raises(ValueError, match="velocity_range"):
        sample_initial_states("pendulum", 3, velocity_range=(-1.0,))
    with pytest.raises(ValueError, match="n must be positive"):
        sample_initial_states("pendulum", 0)
    qpos, qvel = sample_initial_states("cartpole", 3)
    with pytest.raises(ValueError, match=r"shapes \(2, 2\) and \(3, 2\).*sample_initial_states\(system, 3\)"):
        generate_trajectories("cartpole", 3, 5, initial_states=(qpos[:2], qvel))
    with pytest.raises(ValueError, match="pair of arrays"):
        generate_trajectories("cartpole", 3, 5, initial_states=qpos)
    qvel[1, 0] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        generate_trajectories("cartpole", 3, 5, initial_states=(qpos, qvel))


def test_system_energy_equals_the_env_energy(system):
    spec = get_physics_spec(system)
    qpos, qvel = sample_initial_states(system, 6, seed=4)
    env = ControlSystemEnv(system)
    expected = []
    for q, v in zip(qpos, qvel, strict=True):
        env.set_state(q, v)
        expected.append(sum(env.energy()))
    env.close()
    np.testing.assert_allclose(system_energy(system, qpos, qvel), expected, rtol=0, atol=1e-12)
    # Leading dimensions are kept: (2, 3, n) -> (2, 3)
    batched = system_energy(system, qpos.reshape(2, 3, spec.n), qvel.reshape(2, 3, spec.n))
    np.testing.assert_array_equal(batched, system_energy(system, qpos, qvel).reshape(2, 3))


def test_system_energy_matches_closed_forms():
    """Closed forms (as in tests/test_physics.py): pendulum E = v^2 / 2 + 9.8 cos q; cartpole T = v' M v / 2 with
    M = [[1.1, c/20], [., 1/30]], V = 0.49 cos theta; acrobot V = 1.47 c(q1) + 0.49 c(q1 + q2). No constant
    offset: every pivot is at height 0."""
    rng = np.random.default_rng(0)
    q, v = rng.uniform(-np.pi, np.pi, (20, 1)), rng.normal(0, 3, (20, 1))
    np.testing.assert_allclose(system_energy("pendulum", q, v), 0.5 * v[:, 0] ** 2 + 9.8 * np.cos(q[:, 0]), atol=1e-12)
    q, v = rng.uniform(-np.pi, np.pi, (20, 2)), rng.normal(0, 3, (20, 2))
    mass = np.stack([[np.full(20, 1.1), np.cos(q[:, 1]) / 20], [np.cos(q[:, 1]) / 20, np.full(20, 1 / 30)]])
    kinetic = 0.5 * np.einsum("in,ijn,jn->n", v.T, mass, v.T)
    np.testing.assert_allclose(system_energy("cartpole", q, v), kinetic + 0.49 * np.cos(q[:, 1]), atol=1e-12)
    rest = np.zeros((20, 2))
    potential = 1.47 * np.cos(q[:, 0]) + 0.49 * np.cos(q[:, 0] + q[:, 1])
    np.testing.assert_allclose(system_energy("acrobot", q, rest), potential, atol=1e-12)
    with pytest.raises(ValueError, match=r"one shape \(\.\.\., 2\)"):
        system_energy("cartpole", q, v[:, :1])


def test_whole_range_energy_is_conserved_without_actions():
    """Unforced trajectories keep the energy of their whole-range initial state (RK4 drift only)."""
    for system in ("pendulum", "cartpole", "acrobot"):
        spec = SYSTEMS[system]
        states = sample_initial_states(system, 8, seed=2)
        zeros = np.zeros((8, 100, spec.act_dim))
        dataset = generate_trajectories(system, 8, 100, seed=2, actions=zeros, initial_states=states)
        energy = system_energy(system, *spec.obs_to_generalized(dataset.observations))
        np.testing.assert_allclose(energy[:, 0], system_energy(system, *states), rtol=0, atol=1e-12)
        assert np.abs(energy - energy[:, :1]).max() < 1e-3 * np.ptp(energy[:, 0])


def test_initial_states_by_name_are_the_sampled_ones():
    named = generate_trajectories("cartpole", 3, 10, seed=4, initial_states="whole_range")
    given = generate_trajectories("cartpole", 3, 10, seed=4, initial_states=sample_initial_states("cartpole", 3, 4))
    np.testing.assert_array_equal(named.observations, given.observations)
    paper = generate_trajectories("cartpole", 3, 10, seed=4, initial_states="paper")
    np.testing.assert_array_equal(paper.observations, generate_trajectories("cartpole", 3, 10, seed=4).observations)

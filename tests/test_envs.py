"""The Gymnasium side of the seven systems: registration, names, spaces, seeding, truncation, errors, rendering."""

import ast
import warnings
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import sb3_achgn
from sb3_achgn.envs import ASSETS, SYSTEMS, UnknownEnvironmentError, get_physics_spec, make, resolve_env_id

# docs/environments.md, "Per system": (obs dim, action dim, action scale, actuated coordinates, dt)
TABLE = {
    "pendulum": (3, 1, (2.0,), (0,), 0.02),
    "reacher": (6, 2, (0.1, 0.1), (0, 1), 0.02),
    "cartpole": (5, 1, (10.0,), (0,), 0.01),
    "cart2pole": (8, 1, (10.0,), (0,), 0.01),
    "acrobot": (6, 1, (1.75,), (1,), 0.01),
    "cart3pole": (11, 2, (10.0, 1.0), (0, 3), 0.01),
    "acro3bot": (9, 2, (0.5, 2.0), (0, 2), 0.01),
}
IDS = {
    "pendulum": "sb3_achgn/Pendulum-v0",
    "reacher": "sb3_achgn/Reacher-v0",
    "cartpole": "sb3_achgn/CartPole-v0",
    "cart2pole": "sb3_achgn/Cart2Pole-v0",
    "acrobot": "sb3_achgn/Acrobot-v0",
    "cart3pole": "sb3_achgn/Cart3Pole-v0",
    "acro3bot": "sb3_achgn/Acro3Bot-v0",
}


def rollout(env: gym.Env, seed: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    observations, rewards = [obs], []
    for _ in range(steps):
        obs, reward, *_ = env.step(env.action_space.sample())
        observations.append(obs)
        rewards.append(reward)
    return np.array(observations), np.array(rewards)


def test_importing_the_package_registers_all_seven():
    assert list(SYSTEMS) == list(IDS)
    for name, env_id in IDS.items():
        assert env_id in gym.registry
        assert gym.registry[env_id].max_episode_steps == 1000
        assert resolve_env_id(name) == env_id
        assert resolve_env_id(name.upper()) == env_id
        assert resolve_env_id(env_id) == env_id
        assert get_physics_spec(env_id).name == name


def test_spaces_dt_and_model_match_the_spec(system):
    obs_dim, act_dim, scale, actuated, dt = TABLE[system]
    env = make(system)
    spec = env.unwrapped.physics_spec
    assert env.observation_space.shape == (obs_dim,) and env.observation_space.dtype == np.float64
    assert env.action_space.shape == (act_dim,)
    np.testing.assert_array_equal(env.action_space.low, -1.0)
    np.testing.assert_array_equal(env.action_space.high, 1.0)
    assert (spec.action_scale, spec.actuated, spec.dt) == (scale, actuated, dt)
    assert env.unwrapped.dt == pytest.approx(dt, abs=1e-15)
    # Gymnasium's MuJoCo convention: the model and data are exposed on the unwrapped env.
    assert env.unwrapped.model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert env.unwrapped.model.nu == act_dim and env.unwrapped.data.qpos.shape == (spec.n,)


def test_gymnasium_env_checker_passes(system):
    # Render modes are checked in test_rgb_array_frame: check_env would also try "human", which needs a display.
    check_env(make(system, render_mode="rgb_array").unwrapped, skip_render_check=True)


def test_stable_baselines3_env_checker_passes_without_warnings(system):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # SB3 warns about spaces and dtypes its algorithms handle badly
        sb3_check_env(make(system))


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(UnknownEnvironmentError, match=r"pendulum \(sb3_achgn/Pendulum-v0\).*acro3bot"):
        make("pendulumm")
    with pytest.raises(UnknownEnvironmentError, match="Valid systems: pendulum"):
        get_physics_spec("Pendulum-v1")  # a Gymnasium env, but not one of the seven
    assert resolve_env_id("Pendulum-v1") == "Pendulum-v1"  # other registered ids pass through


def test_reset_hangs_down_at_rest_with_seeded_noise(system):
    spec = get_physics_spec(system)
    env = make(system)
    env.reset(seed=123)
    qpos, qvel = env.unwrapped.data.qpos.copy(), env.unwrapped.data.qvel.copy()
    expected_mean = np.zeros(spec.n)
    expected_mean[spec.link_coordinates[0]] = np.pi  # the first link hangs down; the others are aligned with it
    np.testing.assert_array_equal(qvel, 0.0)
    noise = qpos - expected_mean
    assert np.all(np.abs(noise) < 0.06) and np.any(noise != 0.0)  # 0.01 N, 6 sigma
    starts = np.array([(env.reset(seed=s), env.unwrapped.data.qpos.copy())[1] for s in range(400)])
    assert np.std(starts - expected_mean) == pytest.approx(0.01, rel=0.1)


def test_same_seed_same_trajectory_different_seed_different(system):
    obs_a, rew_a = rollout(make(system), seed=7, steps=50)
    obs_b, rew_b = rollout(make(system), seed=7, steps=50)
    obs_c, _ = rollout(make(system), seed=8, steps=50)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(rew_a, rew_b)
    assert not np.array_equal(obs_a, obs_c)


def test_episodes_truncate_at_1000_and_never_terminate():
    env = make("pendulum")
    env.reset(seed=0)
    for step in range(1, 1001):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated
        assert truncated == (step == 1000)


def test_out_of_range_actions_are_clipped(system):
    act_dim = TABLE[system][1]
    big, edge = make(system), make(system)
    big.reset(seed=3)
    edge.reset(seed=3)
    pattern = np.array([5.0, -7.0])[:act_dim]
    for _ in range(20):
        obs_big, reward_big, *_ = big.step(pattern)
        obs_edge, reward_edge, *_ = edge.step(np.sign(pattern))
    np.testing.assert_array_equal(obs_big, obs_edge)
    assert reward_big == reward_edge
    np.testing.assert_array_equal(big.unwrapped.data.ctrl, np.sign(pattern))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_actions_raise_and_leave_the_state_alone(bad):
    env = make("cart2pole")
    env.reset(seed=0)
    env.step(np.array([0.5]))
    qpos, qvel = env.unwrapped.data.qpos.copy(), env.unwrapped.data.qvel.copy()
    with pytest.raises(ValueError, match="non-finite action"):
        env.step(np.array([bad]))
    np.testing.assert_array_equal(env.unwrapped.data.qpos, qpos)
    np.testing.assert_array_equal(env.unwrapped.data.qvel, qvel)


@pytest.mark.parametrize("action", [np.zeros(2), np.zeros((1, 1)), 0.0, np.zeros(0)])
def test_wrong_action_shapes_raise(action):
    env = make("pendulum")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions of shape \(1,\)"):
        env.step(action)


def test_rgb_array_frame(system):
    env = make(system, render_mode="rgb_array", width=160, height=120)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    assert frame.std() > 5.0  # not blank
    # The frame shows the system: moving it (first link upright, cart moved) changes the picture.
    spec = env.unwrapped.physics_spec
    env.unwrapped.set_state(np.full(spec.n, 0.5), np.zeros(spec.n))
    moved = env.render()
    assert np.mean(np.any(moved != frame, axis=-1)) > 0.005
    env.close()


def test_package_exports():
    assert sb3_achgn.__version__.count(".") == 2
    assert sb3_achgn.make is make and sb3_achgn.SYSTEMS is SYSTEMS


def envs_imports(module: Path) -> set[str]:
    """The ``sb3_achgn.envs`` modules that ``module`` imports anywhere in its body, functions included."""
    names = set()
    for node in ast.walk(ast.parse(module.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
    return {name.removeprefix("sb3_achgn.envs.") for name in names if name.startswith("sb3_achgn.envs.")}


def test_envs_modules_import_one_way():
    """Imports among the env modules form no cycle: physics specs use the rewards, never the reverse."""
    graph = {path.stem: envs_imports(path) for path in Path(sb3_achgn.envs.__file__).parent.glob("*.py")}
    assert graph["rewards"] == set() and "rewards" in graph["systems"]
    order: list[str] = []  # a topological order exists exactly when there is no cycle
    while len(order) < len(graph):
        ready = sorted(name for name, needs in graph.items() if name not in order and needs <= set(order))
        assert ready, f"import cycle among {sorted(set(graph) - set(order))}"
        order += ready


def test_assets_are_the_seven_models_and_the_shared_defaults():
    assert {path.name for path in ASSETS.iterdir()} == {spec.xml for spec in SYSTEMS.values()} | {"common.xml"}

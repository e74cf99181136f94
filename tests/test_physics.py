"""The seven systems against the analytic answers of ``docs/environments.md``.

Every closed form, observation layout and actuator table below is written out by hand from the spec
("Closed forms, for tests", "Per system", "Reward"), not taken from the package, so a test fails when
the MJCF models, :class:`~sb3_achgn.envs.systems.PhysicsSpec` or the reward disagree with the spec.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np
import pytest
import torch as th

from sb3_achgn.envs import SYSTEMS, ControlSystemEnv

c, s = np.cos, np.sin
CART_SYSTEMS = ("cartpole", "cart2pole", "cart3pole")


def symmetric(upper: list[list[float]]) -> np.ndarray:
    """A symmetric matrix from its upper triangle (entries below the diagonal are ignored)."""
    a = np.triu(np.array(upper, dtype=np.float64))
    return a + np.triu(a, 1).T


def mass_pendulum(q: np.ndarray) -> np.ndarray:
    return np.array([[1.0]])


def mass_two_link(q: np.ndarray) -> np.ndarray:
    """Reacher and acrobot."""
    return symmetric([[c(q[1]) / 10 + 1 / 6, c(q[1]) / 20 + 1 / 30], [0, 1 / 30]])


def mass_cartpole(q: np.ndarray) -> np.ndarray:
    return symmetric([[1.1, c(q[1]) / 20], [0, 1 / 30]])


def mass_cart2pole(q: np.ndarray) -> np.ndarray:
    _, t1, t2 = q
    return symmetric(
        [
            [1.2, 3 * c(t1) / 20 + c(t1 + t2) / 20, c(t1 + t2) / 20],
            [0, c(t2) / 10 + 1 / 6, c(t2) / 20 + 1 / 30],
            [0, 0, 1 / 30],
        ]
    )


def mass_acro3bot(q: np.ndarray) -> np.ndarray:
    _, q2, q3 = q
    return symmetric(
        [
            [
                3 * c(q2) / 10 + c(q3) / 10 + c(q2 + q3) / 10 + 2 / 5,
                3 * c(q2) / 20 + c(q3) / 10 + c(q2 + q3) / 20 + 1 / 6,
                c(q3) / 20 + c(q2 + q3) / 20 + 1 / 30,
            ],
            [0, c(q3) / 10 + 1 / 6, c(q3) / 20 + 1 / 30],
            [0, 0, 1 / 30],
        ]
    )


def mass_cart3pole(q: np.ndarray) -> np.ndarray:
    _, t1, t2, t3 = q
    m = np.zeros((4, 4))
    m[0] = [
        1.3,
        c(t1) / 4 + 3 * c(t1 + t2) / 20 + c(t1 + t2 + t3) / 20,
        3 * c(t1 + t2) / 20 + c(t1 + t2 + t3) / 20,
        c(t1 + t2 + t3) / 20,
    ]
    m[1:, 1:] = mass_acro3bot(q[1:])  # the links' block is the acro3bot's
    return symmetric(m.tolist())


MASS = {
    "pendulum": mass_pendulum,
    "reacher": mass_two_link,
    "cartpole": mass_cartpole,
    "cart2pole": mass_cart2pole,
    "acrobot": mass_two_link,
    "cart3pole": mass_cart3pole,
    "acro3bot": mass_acro3bot,
}

POTENTIAL = {
    "pendulum": lambda q: 9.8 * c(q[0]),
    "reacher": lambda q: 0.0,
    "cartpole": lambda q: 0.49 * c(q[1]),
    "cart2pole": lambda q: 1.47 * c(q[1]) + 0.49 * c(q[1] + q[2]),
    "acrobot": lambda q: 1.47 * c(q[0]) + 0.49 * c(q[0] + q[1]),
    "cart3pole": lambda q: 2.45 * c(q[1]) + 1.47 * c(q[1] + q[2]) + 0.49 * c(q[1] + q[2] + q[3]),
    "acro3bot": lambda q: 2.45 * c(q[0]) + 1.47 * c(q[0] + q[1]) + 0.49 * c(q[0] + q[1] + q[2]),
}

# The spec's observation table, entry by entry.
LAYOUT = {
    "pendulum": lambda q, v: [c(q[0]), s(q[0]), v[0]],
    "reacher": lambda q, v: [c(q[0]), s(q[0]), c(q[1]), s(q[1]), v[0], v[1]],
    "cartpole": lambda q, v: [q[0], c(q[1]), s(q[1]), v[0], v[1]],
    "cart2pole": lambda q, v: [q[0], c(q[1]), s(q[1]), c(q[2]), s(q[2]), v[0], v[1], v[2]],
    "acrobot": lambda q, v: [c(q[0]), s(q[0]), c(q[1]), s(q[1]), v[0], v[1]],
    "cart3pole": lambda q, v: [q[0], c(q[1]), s(q[1]), c(q[2]), s(q[2]), c(q[3]), s(q[3]), v[0], v[1], v[2], v[3]],
    "acro3bot": lambda q, v: [c(q[0]), s(q[0]), c(q[1]), s(q[1]), c(q[2]), s(q[2]), v[0], v[1], v[2]],
}

# Action dimension j -> (actuated coordinate, action scale).
ACTUATORS = {
    "pendulum": [(0, 2.0)],
    "reacher": [(0, 0.1), (1, 0.1)],
    "cartpole": [(0, 10.0)],
    "cart2pole": [(0, 10.0)],
    "acrobot": [(1, 1.75)],
    "cart3pole": [(0, 10.0), (3, 1.0)],
    "acro3bot": [(0, 0.5), (2, 2.0)],
}

# RK4 at the env dt conserves energy to 1e-5 (measured: at most ~1e-6) while the systems swing about the hanging
# position. From random states of high energy the light links whip round at up to ~45 rad/s and the drift at the
# env dt reaches 2e-4 (cart2pole, acrobot) to 6e-3 (cart3pole, acro3bot) over 1000 steps, falling 100-1000x at
# dt / 4: integrator truncation error at the spec's dt, not a modelling error (test_energy_drift_shrinks_with_timestep).
ENERGY_SEEDS = (0, 1, 2)


def random_state(name: str, rng: np.random.Generator, x_max: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Angles uniform in [-pi, pi], the cart's x uniform in [-x_max, x_max], velocities N(0, 1)."""
    n = SYSTEMS[name].n
    q = rng.uniform(-np.pi, np.pi, n)
    if name in CART_SYSTEMS:
        q[0] = rng.uniform(-x_max, x_max)
    return q, rng.standard_normal(n)


def expected_obs(name: str, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.array(LAYOUT[name](q, v), dtype=np.float64)


def to_torch(array: np.ndarray) -> th.Tensor:
    return th.as_tensor(array, dtype=th.float64)


def tol(v: float, m: float) -> float:
    """dm_control's gaussian tolerance with bounds (0, 0) and value_at_margin 0.1."""
    return 0.1 ** ((v / m) ** 2)


def expected_reward(name: str, q: np.ndarray, v: np.ndarray) -> float:
    """The spec's reward of state (q, v): upright x small_velocity [x centered], with absolute link angles."""
    links = slice(1, None) if name in CART_SYSTEMS else slice(None)
    theta_abs, omega_abs = np.cumsum(q[links]), np.cumsum(v[links])
    upright = np.mean([(math.cos(t) + 1) / 2 for t in theta_abs])
    small_velocity = (1 + min(tol(w, 20.0) for w in omega_abs)) / 2
    centered = 1.0
    if name in CART_SYSTEMS:
        centered = (1 + tol(q[0], 2.0)) / 2 if abs(q[0]) <= 2 else 0.1
    return upright * small_velocity * centered


@pytest.fixture
def env(name: str):
    """The unwrapped env (no TimeLimit), reset with a fixed seed."""
    environment = ControlSystemEnv(name)
    environment.reset(seed=0)
    yield environment
    environment.close()


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_mass_matrix(name: str, env: ControlSystemEnv, full_mass_matrix) -> None:
    rng = np.random.default_rng(1)
    model, data = env.model, env.data
    for _ in range(5):
        q, v = random_state(name, rng)
        env.set_state(q, v)
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(full_mass_matrix(model, data), MASS[name](q), rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_energy_matches_closed_forms(name: str, env: ControlSystemEnv) -> None:
    """V is defined up to a constant: V_mujoco - V_closed must be one constant; T = q_dot' M(q) q_dot / 2."""
    rng = np.random.default_rng(2)
    offsets = []
    for _ in range(6):
        q, v = random_state(name, rng)
        env.set_state(q, v)
        potential, kinetic = env.energy()
        offsets.append(potential - POTENTIAL[name](q))
        assert kinetic == pytest.approx(0.5 * v @ MASS[name](q) @ v, rel=0, abs=1e-9)
    np.testing.assert_allclose(offsets, offsets[0], rtol=0, atol=1e-9)


def swinging_state(name: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Within 0.5 rad (0.5 m) of the hanging rest state on every coordinate, velocities N(0, 0.5^2)."""
    spec = SYSTEMS[name]
    return np.array(spec.init_qpos) + rng.uniform(-0.5, 0.5, spec.n), 0.5 * rng.standard_normal(spec.n)


def energy_drift(
    env: ControlSystemEnv, name: str, seed: int, substeps: int = 1, start: Callable = random_state
) -> float:
    """Relative drift max_t |E_t - E_0| / max_t (|V_t| + T_t) of 1000 unactuated env steps from a random state.

    The scale is the largest |V| + T along the run, not |E_0|: V is defined up to a constant and E_0 can be
    near 0 (the pendulum's 9.8 cos q changes sign), while |V| + T is the size of the energies the integrator
    trades back and forth. ``substeps`` > 1 divides the timestep by that factor and steps as many times more.
    """
    q, v = start(name, np.random.default_rng(seed))
    env.set_state(q, v)
    env.model.opt.timestep = SYSTEMS[name].dt / substeps
    zeros = np.zeros(SYSTEMS[name].act_dim)
    totals, scales = [], []
    for t in range(1000 * substeps + 1):
        if t:
            env.step(zeros)
        potential, kinetic = env.energy()
        totals.append(potential + kinetic)
        scales.append(abs(potential) + kinetic)
    return float(np.max(np.abs(np.array(totals) - totals[0])) / max(scales))


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_energy_conservation(name: str, env: ControlSystemEnv) -> None:
    """Unactuated, swinging about the hanging position for 1000 steps, energy drifts by at most 1e-5 (relative)."""
    assert max(energy_drift(env, name, seed, start=swinging_state) for seed in ENERGY_SEEDS) <= 1e-5


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_energy_drift_shrinks_with_timestep(name: str, env: ControlSystemEnv) -> None:
    """From random states of high energy, at dt / 4 every system conserves energy to 1e-5 and drifts over 30x less.

    RK4 is 4th order, so the truncation error should fall about 256x.

    A non-conservative modelling error (damping, a wrong force) would not vanish with the timestep.
    """
    for seed in ENERGY_SEEDS:
        coarse = energy_drift(env, name, seed)
        fine = energy_drift(env, name, seed, substeps=4)
        assert fine <= 1e-5
        assert fine <= coarse / 30


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_observation_layout(name: str, env: ControlSystemEnv) -> None:
    spec = SYSTEMS[name]
    rng = np.random.default_rng(4)
    q, v = random_state(name, rng)
    env.set_state(q, v)
    np.testing.assert_allclose(env._get_obs(), expected_obs(name, q, v), rtol=0, atol=1e-15)

    # Round trip, angles beyond (-pi, pi] included: they come back wrapped.
    q = rng.uniform(-3 * np.pi, 3 * np.pi, (8, spec.n))
    if name in CART_SYSTEMS:
        q[:, 0] = rng.uniform(-3, 3, 8)
    v = rng.normal(0, 5, (8, spec.n))
    wrapped = q.copy()
    links = slice(1, None) if name in CART_SYSTEMS else slice(None)
    wrapped[:, links] = np.remainder(q[:, links] + np.pi, 2 * np.pi) - np.pi
    for to_array in (np.asarray, to_torch):
        q_back, v_back = spec.obs_to_generalized(spec.generalized_to_obs(to_array(q), to_array(v)))
        np.testing.assert_allclose(np.asarray(q_back), wrapped, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(v_back), v, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_reward_values(name: str) -> None:
    spec, n = SYSTEMS[name], SYSTEMS[name].n
    first = 1 if name in CART_SYSTEMS else 0  # the first link's coordinate

    def reward(q: np.ndarray, v: np.ndarray) -> float:
        """spec.reward of the state (q, v); the reward depends on the state reached only."""
        return float(spec.reward(None, None, expected_obs(name, q, v)))

    assert reward(np.zeros(n), np.zeros(n)) == 1.0
    horizontal = np.zeros(n)
    horizontal[first] = np.pi / 2  # every link horizontal, at rest: upright = 1/2
    assert reward(horizontal, np.zeros(n)) == pytest.approx(0.5, rel=0, abs=1e-12)
    whipping = np.zeros(n)
    whipping[first] = 20.0  # upright, every link turning at the margin: small_velocity = (1 + 0.1) / 2
    assert reward(np.zeros(n), whipping) == pytest.approx(0.55, rel=0, abs=1e-12)

    q, v = np.array([0.3, -0.7, 1.1, 2.9])[:n], np.array([1.5, -4.0, 7.0, -12.0])[:n]
    states = [(q, v)]
    if name in CART_SYSTEMS:
        states += [(np.r_[1.2, q[1:]], v), (np.r_[-2.5, q[1:]], v)]  # centered: (1 + tol(1.2, 2)) / 2 and 0.1
    for q, v in states:
        assert reward(q, v) == pytest.approx(expected_reward(name, q, v), rel=0, abs=1e-12)


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_step_reward_and_torch_reward(name: str, env: ControlSystemEnv) -> None:
    spec = SYSTEMS[name]
    rng = np.random.default_rng(5)
    obs = env._get_obs()
    for _ in range(20):
        action = rng.uniform(-1.5, 1.5, spec.act_dim)
        next_obs, reward, *_ = env.step(action)
        assert reward == spec.reward(obs, action, next_obs)
        assert 0.0 <= reward <= 1.0
        obs = next_obs

    q = rng.uniform(-np.pi, np.pi, (64, spec.n))
    if name in CART_SYSTEMS:
        q[:, 0] = rng.uniform(-3, 3, 64)
    v = rng.normal(0, 10, (64, spec.n))
    batch = np.stack([expected_obs(name, qi, vi) for qi, vi in zip(q, v, strict=True)])
    actions = rng.uniform(-1, 1, (64, spec.act_dim))
    expected = spec.reward(batch, actions, batch)
    rewards = spec.reward(to_torch(batch), to_torch(actions), to_torch(batch))
    assert rewards.dtype == th.float64 and rewards.shape == (64,)
    np.testing.assert_allclose(rewards.numpy(), expected, rtol=0, atol=1e-12)
    assert np.all((expected >= 0) & (expected <= 1))


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_generalized_force(name: str, env: ControlSystemEnv) -> None:
    spec = SYSTEMS[name]
    actions = np.random.default_rng(6).uniform(-2, 2, (16, spec.act_dim))
    expected = np.zeros((16, spec.n))
    for j, (coordinate, scale) in enumerate(ACTUATORS[name]):
        expected[:, coordinate] = np.clip(actions[:, j], -1, 1) * scale
    np.testing.assert_allclose(spec.generalized_force(actions), expected, rtol=0, atol=1e-15)
    forces = spec.generalized_force(to_torch(actions))
    np.testing.assert_allclose(forces.numpy(), expected, rtol=0, atol=1e-15)
    # The simulator applies the same force: MuJoCo's actuator force after a step.
    env.step(actions[0])
    np.testing.assert_allclose(env.data.qfrc_actuator, expected[0], rtol=0, atol=1e-12)

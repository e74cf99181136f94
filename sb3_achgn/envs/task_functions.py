"""Closed-form reward and termination functions of Gymnasium tasks, batched, in torch.

A Dyna agent imagines transitions ``(obs, action, next_obs)`` with a learned dynamics model and needs their reward
and ``terminated`` flag. Where the task defines them in closed form, computing them beats learning them: MBPO
(Janner et al. 2019, "When to Trust Your Model: Model-Based Policy Optimization") ships termination functions for
its MuJoCo tasks, and mbrl-lib does the same in ``mbrl/env/termination_fns.py`` and ``mbrl/env/reward_fns.py``.
The functions here were written from the installed Gymnasium's own ``step`` methods (gymnasium 1.x,
``gymnasium/envs/classic_control/pendulum.py`` and ``gymnasium/envs/mujoco/*_v5.py`` with their XML assets) and with
each env's default keyword arguments; ``tests/test_task_functions.py`` checks them against the real envs.

Every function takes ``obs (B, obs_dim)``, ``action (B, act_dim)`` in the env's own units (not SAC's [-1, 1]) and
``next_obs (B, obs_dim)``, in any float dtype on any device, and returns ``(B,)``: the reward in the input's dtype,
or ``terminated`` as bool. A reward is given where those three tensors determine it: exactly, except for
InvertedDoublePendulum's, which is off by MuJoCo's integrator lag (see ``double_pendulum_reward``); where they do
not, ``reward=None``, and the comment above ``TASK_FUNCTIONS`` says why. Where the task's reachable states have a
closed form, ``whole_range`` draws observations over them (numpy, for a Dyna's ``branch_starts="whole_range"``).
Where the observation is the task's generalized coordinates and velocities (cos and sin of an angle, then its
speed), ``coordinates`` describes them as a :class:`~sb3_achgn.envs.systems.PhysicsSpec`, for the world models that
need one (the LNN).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch as th

from sb3_achgn.envs.systems import PhysicsSpec

RewardFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]
"""``(obs (B, o), action (B, a) in the env's units, next_obs (B, o)) -> reward (B,)``."""
TerminationFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]
"""``(obs (B, o), action (B, a) in the env's units, next_obs (B, o)) -> terminated (B,)``, bool."""
StateDraw = Callable[[int, np.random.Generator], np.ndarray]
"""``(n, rng) -> (n, obs_dim)`` raw observations drawn over the task's whole reachable state range, float32."""


@dataclass(frozen=True)
class TaskFunctions:
    """The closed forms of one Gymnasium task, as its ``step`` computes them."""

    env_id: str
    """The Gymnasium id, such as ``"Pendulum-v1"``, with the env's default keyword arguments."""
    reward: RewardFn | None
    """Exact reward of a transition; None where the observations do not determine it (the task says why)."""
    termination: TerminationFn
    """Gymnasium's ``terminated`` flag of a transition; all False for tasks that never terminate."""
    whole_range: StateDraw | None = None
    """Observations over every state the task can reach (a Dyna's ``branch_starts="whole_range"``); None where the
    task has no such closed-form range."""
    coordinates: PhysicsSpec | None = None
    """The task's generalized coordinates, actuation and time step, for the world models that read (q, q_dot) off
    an observation (``needs_physics_spec``: the LNN); None where the observation is not ordered as a
    :class:`PhysicsSpec`'s (positions, then velocities). Only its mechanics are meant: its ``reward`` is the seven
    systems' swing-up reward, not the task's (``reward`` above is)."""


def _check_obs_dim(next_obs: th.Tensor, obs_dim: int, env_id: str) -> None:
    """Fail loudly rather than index the wrong entries of an observation from another env or other env kwargs."""
    if next_obs.shape[-1] != obs_dim:
        raise ValueError(f"{env_id} observations have {obs_dim} entries, got shape {tuple(next_obs.shape)}")


def never_terminates(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """All False ``(B,)``: the task has no terminal states, only the ``TimeLimit`` truncation."""
    del obs, action
    return th.zeros(next_obs.shape[:-1], dtype=th.bool, device=next_obs.device)


# -- Pendulum-v1 (classic_control/pendulum.py) -----------------------------------------------------------------------
PENDULUM_MAX_TORQUE = 2.0  # PendulumEnv.max_torque; step clips u to [-max_torque, max_torque]


def pendulum_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """``-(angle_normalize(theta)^2 + 0.1 theta_dot^2 + 0.001 u^2)`` on the state *before* the step.

    The observation is ``(cos theta, sin theta, theta_dot)``; atan2 returns theta in (-pi, pi], which is
    ``angle_normalize(theta)`` up to the sign at +-pi, and the cost squares it. The env's observations are float32,
    so the reward matches the env's (computed on its float64 state) to float32 precision.
    """
    _check_obs_dim(next_obs, 3, "Pendulum-v1")
    theta = th.atan2(obs[..., 1], obs[..., 0])  # (B,)
    u = action[..., 0].clamp(-PENDULUM_MAX_TORQUE, PENDULUM_MAX_TORQUE)  # (B,)
    return -(theta**2 + 0.1 * obs[..., 2] ** 2 + 0.001 * u**2)  # PendulumEnv.step's cost weights


PENDULUM_MAX_SPEED = 8.0  # PendulumEnv.max_speed; step clips theta_dot to [-max_speed, max_speed]


# Pendulum-v1's mechanics as a PhysicsSpec: one hinge, theta = 0 upright (the spec's convention too), observed as
# (cos theta, sin theta, theta_dot), the spec's layout; the torque u = 2 a for SAC's a in [-1, 1]; dt = 0.05 s. Its
# step, theta_dot += (3 g / (2 l) sin theta + 3 u / (m l^2)) dt with g = 10, m = l = 1, is a Lagrangian system with
# M = m l^2 / 3 and V = (m g l / 2) cos theta; the semi-implicit Euler step and the speed clip are not, and an LNN
# learns them only approximately. The spec's reset fields (init_qpos hanging, episode_steps) mirror the env's.
PENDULUM_COORDINATES = PhysicsSpec(
    "Pendulum-v1", "Pendulum-v1", "", 0.05, ("hinge",), (0,), (PENDULUM_MAX_TORQUE,), gravity=10.0,
    init_qpos=(math.pi,), episode_steps=200,
)  # fmt: skip


def pendulum_whole_range(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` observations ``(cos theta, sin theta, theta_dot)`` with theta uniform on the circle and theta_dot uniform
    on ``[-max_speed, max_speed]``, float32 ``(n, 3)``.

    The env's resets draw theta over the whole circle too, but theta_dot only within [-1, 1]; falling from upright
    at rest reaches sqrt(60) = 7.7 rad/s at the bottom, so the speed clip bounds what a swing can reach.
    """
    theta = rng.uniform(-math.pi, math.pi, size=n)
    theta_dot = rng.uniform(-PENDULUM_MAX_SPEED, PENDULUM_MAX_SPEED, size=n)
    return np.stack([np.cos(theta), np.sin(theta), theta_dot], axis=-1).astype(np.float32)


# -- InvertedPendulum-v5 (mujoco/inverted_pendulum_v5.py) ------------------------------------------------------------
INVERTED_PENDULUM_MAX_ANGLE = 0.2  # step: terminated when |qpos[1]| > 0.2 rad (obs = qpos, qvel)


def inverted_pendulum_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """``terminated = not isfinite(next_obs).all() or |pole angle| > 0.2``, the angle being ``next_obs[1]``."""
    del obs, action
    _check_obs_dim(next_obs, 4, "InvertedPendulum-v5")
    return ~th.isfinite(next_obs).all(-1) | (next_obs[..., 1].abs() > INVERTED_PENDULUM_MAX_ANGLE)  # (B,)


def inverted_pendulum_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """``1`` while the pole stays up after the step, ``0`` on the terminating step."""
    return (~inverted_pendulum_termination(obs, action, next_obs)).to(next_obs.dtype)  # (B,)


# -- InvertedDoublePendulum-v5 (mujoco/inverted_double_pendulum_v5.py) -----------------------------------------------
# inverted_double_pendulum.xml: pole2 sits 0.6 up the first pole, and the "tip" site 0.6 up pole2.
DOUBLE_PENDULUM_POLE_LENGTH = 0.6
DOUBLE_PENDULUM_HEALTHY_REWARD = 10.0  # the `healthy_reward` keyword's default
DOUBLE_PENDULUM_MIN_TIP_HEIGHT = 1.0  # step: terminated when the tip's height y <= 1


def _double_pendulum_tip(next_obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """The tip site's ``(x, height)``, each ``(B,)``, from ``obs = (x, sin q1, sin q2, cos q1, cos q2, ...)``.

    Both hinges turn about the y axis, which maps ``(0, 0, L)`` to ``(L sin q, 0, L cos q)``; q2 is relative to the
    first pole, so the second pole's absolute angle is q1 + q2, expanded by the angle-addition formulas.

    This is the tip of the observed state. The env reads ``data.site_xpos`` after ``mj_step``, which MuJoCo's RK4
    integrator left at its last intermediate stage, a fraction of a 0.01 s substep behind the returned qpos: the
    two differ by a median 4e-6 m and at most ~5e-3 m in fast falls (20,000 random steps). No function of the
    observations recovers that stage, so reward and termination below are the task's as defined on the observed
    state, and agree with the env's to that lag.
    """
    x, sin1, sin2, cos1, cos2 = next_obs[..., :5].unbind(-1)  # (B, 5) -> 5 x (B,)
    sin12 = sin1 * cos2 + cos1 * sin2
    cos12 = cos1 * cos2 - sin1 * sin2
    tip_x = x + DOUBLE_PENDULUM_POLE_LENGTH * (sin1 + sin12)
    tip_height = DOUBLE_PENDULUM_POLE_LENGTH * (cos1 + cos12)
    return tip_x, tip_height


def double_pendulum_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """``terminated = tip height <= 1`` after the step.

    It differs from the env's flag when the tip is within the integrator lag of height 1 (``_double_pendulum_tip``):
    1 of 3,500 terminations over 20,000 random steps.
    """
    del obs, action
    _check_obs_dim(next_obs, 9, "InvertedDoublePendulum-v5")
    _, tip_height = _double_pendulum_tip(next_obs)
    return tip_height <= DOUBLE_PENDULUM_MIN_TIP_HEIGHT  # (B,)


def double_pendulum_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """``10 [not terminated] - (0.01 x_tip^2 + (y_tip - 2)^2) - (1e-3 q1_dot^2 + 5e-3 q2_dot^2)`` after the step.

    Not exact, in two ways, and given all the same because both errors are far below a learned reward's:

    - the tip comes from the observed state, not from the integrator stage the env reads
      (``_double_pendulum_tip``): over 20,000 random steps a median error of 8e-6, 99% within 1e-4 and the worst
      1e-2, on rewards near 9;
    - the velocity penalty uses the observed hinge velocities ``next_obs[6:8]``, which the env clips to
      [-10, 10], while its penalty uses the unclipped ``qvel[1:3]``. Past the clip, reached only in fast falls
      (0.1% of random steps), this reward overestimates the env's.
    """
    terminated = double_pendulum_termination(obs, action, next_obs)  # (B,)
    tip_x, tip_height = _double_pendulum_tip(next_obs)
    # _get_rew's weights; 2.0 is the tip's height with both poles upright
    distance_penalty = 0.01 * tip_x**2 + (tip_height - 2.0) ** 2
    velocity_penalty = 1e-3 * next_obs[..., 6] ** 2 + 5e-3 * next_obs[..., 7] ** 2
    alive_bonus = DOUBLE_PENDULUM_HEALTHY_REWARD * (~terminated).to(next_obs.dtype)
    return alive_bonus - distance_penalty - velocity_penalty


# -- Reacher-v5 (mujoco/reacher_v5.py) -------------------------------------------------------------------------------
def reacher_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """``-|fingertip - target| - |action|^2`` with the fingertip after the step and the action as given, unclipped.

    v5 computes the distance after ``do_simulation`` (v4 did it before). ``next_obs[8:10]`` is the vector's x, y;
    its z is 0 because the fingertip and the target both sit at height 0.01 (reacher.xml) and the arm turns about z.
    """
    del obs
    _check_obs_dim(next_obs, 10, "Reacher-v5")
    distance = th.linalg.vector_norm(next_obs[..., 8:10], dim=-1)  # (B, 2) -> (B,)
    return -distance - (action**2).sum(-1)  # reward_dist_weight = reward_control_weight = 1, the defaults


# -- Hopper-v5 and Walker2d-v5 (mujoco/hopper_v5.py, walker2d_v5.py) -------------------------------------------------
# With exclude_current_positions_from_observation=True, obs = (qpos[1:], clip(qvel, -10, 10)): obs[0] is the torso
# height qpos[1] and obs[1] its angle qpos[2]. The ranges are the keywords' defaults, open intervals as in is_healthy.
HOPPER_HEALTHY_Z_RANGE = (0.7, math.inf)
HOPPER_HEALTHY_ANGLE_RANGE = (-0.2, 0.2)
HOPPER_HEALTHY_STATE_RANGE = (-100.0, 100.0)
WALKER_HEALTHY_Z_RANGE = (0.8, 2.0)
WALKER_HEALTHY_ANGLE_RANGE = (-1.0, 1.0)


def _inside(value: th.Tensor, bounds: tuple[float, float]) -> th.Tensor:
    """``low < value < high``, False for NaN as in Gymnasium's numpy comparisons."""
    return (value > bounds[0]) & (value < bounds[1])


def hopper_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """``not is_healthy`` after the step: height in (0.7, inf), angle in (-0.2, 0.2), state in (-100, 100).

    Gymnasium checks the state range on ``state_vector()[2:]`` = (qpos[2:], qvel), with qvel unclipped; here it is
    checked on ``next_obs[1:]`` = (qpos[2:], qvel clipped to +-10), as mbrl-lib does, so a joint velocity beyond
    +-100 rad/s (a diverged simulation) is the one unhealthy state these observations cannot show.
    """
    del obs, action
    _check_obs_dim(next_obs, 11, "Hopper-v5")
    healthy = (
        _inside(next_obs[..., 0], HOPPER_HEALTHY_Z_RANGE)
        & _inside(next_obs[..., 1], HOPPER_HEALTHY_ANGLE_RANGE)
        & _inside(next_obs[..., 1:], HOPPER_HEALTHY_STATE_RANGE).all(-1)  # (B, 10) -> (B,)
    )
    return ~healthy


def walker_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """``not is_healthy`` after the step: torso height in (0.8, 2.0) and angle in (-1, 1)."""
    del obs, action
    _check_obs_dim(next_obs, 17, "Walker2d-v5")
    healthy = _inside(next_obs[..., 0], WALKER_HEALTHY_Z_RANGE) & _inside(next_obs[..., 1], WALKER_HEALTHY_ANGLE_RANGE)
    return ~healthy


# Hopper and Walker2d reward forward progress (x_after - x_before) / dt of the root's x = qpos[0], which the default
# observation leaves out; the observed x velocity qvel[0] is the one at the end of the step (not the mean over its
# 4 frames) and clipped to +-10. No exact closed form exists, so their reward is None and a Dyna agent learns it.
TASK_FUNCTIONS: dict[str, TaskFunctions] = {
    task.env_id: task
    for task in (
        TaskFunctions("Pendulum-v1", pendulum_reward, never_terminates, pendulum_whole_range, PENDULUM_COORDINATES),
        TaskFunctions("InvertedPendulum-v5", inverted_pendulum_reward, inverted_pendulum_termination),
        TaskFunctions("InvertedDoublePendulum-v5", double_pendulum_reward, double_pendulum_termination),
        TaskFunctions("Reacher-v5", reacher_reward, never_terminates),
        TaskFunctions("Hopper-v5", None, hopper_termination),
        TaskFunctions("Walker2d-v5", None, walker_termination),
    )
}


WHOLE_RANGE_TASKS = tuple(env_id for env_id, task in TASK_FUNCTIONS.items() if task.whole_range is not None)
"""The Gymnasium tasks with a closed-form whole-range draw (``TaskFunctions.whole_range``)."""


def task_functions(env_id: str | None) -> TaskFunctions | None:
    """The closed forms of a Gymnasium task by its exact id, or None for any other id or None.

    Namespaced ids are not stripped: ``sb3_achgn/Pendulum-v0`` is this package's own task with its own reward,
    and a namespace in general names a different registry entry than the bare id.
    """
    if env_id is None:
        return None
    return TASK_FUNCTIONS.get(env_id)

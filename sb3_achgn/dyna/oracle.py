"""Imagination through the true dynamics instead of a world model: what a perfect model would give a Dyna.

:class:`TrueDynamicsModelEnv` is :class:`~sb3_achgn.dyna.imagination.ModelEnv` with its prediction replaced by
the simulator's own step (:func:`true_dynamics`): MuJoCo's ``mujoco.rollout`` for the seven systems, the closed form
of Gymnasium's ``Pendulum-v1``. A Dyna agent given one (``agent.model_env = TrueDynamicsModelEnv(...)``; the RL
benchmark's ``oracle`` algorithm does this) imagines exact transitions from the states it branches from, so its
learning curve bounds what any world model can add to the same Dyna at the same number of updates per step
(docs/dyna.md, "An exact model as the bound").
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np
import torch as th
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from mujoco import rollout

from sb3_achgn.data.generate import physics_state_layout
from sb3_achgn.dyna.imagination import ModelEnv, TransitionFn
from sb3_achgn.envs.control_env import ControlSystemEnv
from sb3_achgn.envs.registration import resolve_env_id
from sb3_achgn.envs.systems import SYSTEMS

StepFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``(observations (B, obs_dim), actions in the env's units (B, act_dim)) -> next observations (B, obs_dim)``."""


def pendulum_v1_step() -> StepFn:
    """``Pendulum-v1``'s step on batches (semi-implicit Euler, the speed and the torque clipped), with the constants of
    Gymnasium's own ``PendulumEnv`` (g, m, l, dt, max_speed, max_torque)."""
    c = PendulumEnv()

    def step(observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        theta, theta_dot = np.arctan2(observations[:, 1], observations[:, 0]), observations[:, 2]
        u = np.clip(actions[:, 0], -c.max_torque, c.max_torque)
        acceleration = 3.0 * c.g / (2.0 * c.l) * np.sin(theta) + 3.0 / (c.m * c.l**2) * u
        new_theta_dot = np.clip(theta_dot + acceleration * c.dt, -c.max_speed, c.max_speed)
        new_theta = theta + new_theta_dot * c.dt
        return np.stack([np.cos(new_theta), np.sin(new_theta), new_theta_dot], -1)

    return step


def system_step(name: str) -> StepFn:
    """One environment step of one of the seven systems on batches, with ``mujoco.rollout`` (one thread).

    Observations become ``(qpos, qvel)`` through :meth:`PhysicsSpec.obs_to_generalized` (angles by arctan2, which
    MuJoCo's hinges take modulo 2 pi), the actions are clipped to [-1, 1] as the env's ``step`` clips them.
    """
    env = ControlSystemEnv(name)
    spec, model = env.physics_spec, env.model
    data = mujoco.MjData(model)
    nstate, qpos_slice, qvel_slice = physics_state_layout(model)

    def step(observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        qpos, qvel = spec.obs_to_generalized(np.asarray(observations, dtype=np.float64))
        initial = np.zeros((len(observations), nstate))
        initial[:, qpos_slice], initial[:, qvel_slice] = qpos, qvel
        control = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)[:, None]  # (B, nstep=1, nu)
        state, _ = rollout.rollout(model, data, initial, control, nstep=1)
        return spec.generalized_to_obs(state[:, 0, qpos_slice], state[:, 0, qvel_slice])

    return step


def true_dynamics(env: str) -> StepFn:
    """The exact step of ``env``: one of the seven systems (short name or id) or ``Pendulum-v1``."""
    env_id = resolve_env_id(env)
    if env_id == "Pendulum-v1":
        return pendulum_v1_step()
    for spec in SYSTEMS.values():
        if env_id == spec.env_id:
            return system_step(spec.name)
    known = ", ".join(["Pendulum-v1", *SYSTEMS])
    raise ValueError(f"no exact dynamics for {env!r}: the true-dynamics imagination knows {known}")


class TrueDynamicsModelEnv(ModelEnv):
    """:class:`ModelEnv` whose next observations come from the simulator, not from the world model.

    Rewards and terminations are the agent's own functions, as for a learned model. Only non-finite states are
    rejected (the exact states need no ``clip_sigma``). ``world_model`` gives the device and the action size; its
    predictions are not used.

    :param env: the environment whose dynamics to use (see :func:`true_dynamics`).
    :param world_model: the agent's world model (device, ``act_dim``).
    :param reward_fn: ``(obs, action, next_obs) -> reward`` with the policy's actions, e.g. the Dyna's
        ``_imagined_reward``.
    :param termination_fn: ``(obs, action, next_obs) -> terminated``; None: never.
    :param to_env_action: the policy's actions ([-1, 1]) to the env's units (the Dyna's ``_to_env_action``).
    """

    def __init__(
        self,
        env: str,
        world_model: th.nn.Module,
        reward_fn: TransitionFn,
        termination_fn: TransitionFn | None,
        to_env_action: Callable[[th.Tensor], th.Tensor],
    ) -> None:
        super().__init__(world_model, reward_fn, termination_fn)
        self.step_fn, self.to_env_action = true_dynamics(env), to_env_action

    @th.no_grad()
    def predict(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, None]:
        env_actions = self.to_env_action(actions).cpu().double().numpy()
        next_obs = self.step_fn(observations.cpu().double().numpy(), env_actions)
        return th.as_tensor(next_obs, dtype=observations.dtype, device=observations.device), None

    def _in_bounds(self, next_observations: th.Tensor) -> th.Tensor:
        return th.isfinite(next_observations).all(-1)

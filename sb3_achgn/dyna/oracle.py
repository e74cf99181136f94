"""Imagination through the true dynamics instead of a world model: what a perfect model would give a Dyna.

:class:`TrueDynamicsModelEnv` is :class:`~sb3_achgn.dyna.imagination.ModelEnv` with its prediction replaced by
the simulator's own step (:func:`true_dynamics`): MuJoCo's ``mujoco.rollout`` for the seven systems, the closed form
of Gymnasium's ``Pendulum-v1``, and the env's own MuJoCo step for a Gymnasium MuJoCo task with an observation layout
(:func:`sb3_achgn.envs.declare_layout`: InvertedPendulum-v5, InvertedDoublePendulum-v5, Reacher-v5). A Dyna agent
given one (``agent.model_env = TrueDynamicsModelEnv(...)``; the RL
benchmark's ``oracle`` algorithm does this) imagines exact transitions from the states it branches from, so its
learning curve bounds what any world model can add to the same Dyna at the same number of updates per step
(docs/dyna.md, "An exact model as the bound").
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import mujoco
import numpy as np
import torch as th
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from mujoco import rollout

from sb3_achgn.data.generate import physics_state_layout
from sb3_achgn.data.tasks import task_layout
from sb3_achgn.dyna.imagination import ModelEnv, TransitionFn
from sb3_achgn.envs.control_env import ControlSystemEnv
from sb3_achgn.envs.layouts import declared_layouts, find_layout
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


EXOGENOUS_JOINTS: dict[str, dict[str, int]] = {"Reacher-v5": {"target_x": 4, "target_y": 5}}
"""Joints outside a layout's coordinates that the observation shows, by env id: joint name -> the observation entry
that holds its position (Reacher-v5's target; its velocity is 0, as the env's ``reset`` sets it). The exact step must
put them back into the simulator; a learned model only carries them."""


def layout_step(env_id: str) -> StepFn:
    """One step of a Gymnasium MuJoCo task with an observation layout, on batches, through the env's own MuJoCo model.

    Each row's ``(qpos, qvel)`` is set from the observation (the layout's coordinates, and :data:`EXOGENOUS_JOINTS`),
    then the env's own ``do_simulation(action, frame_skip)`` and ``_get_obs()`` give the next observation, exogenous
    entries (a fingertip-to-target vector, a constraint force) included. A velocity the env clips in its observation
    (InvertedDoublePendulum-v5's, at +-10) starts the step clipped.

    :raises ValueError: a model joint that neither the layout nor :data:`EXOGENOUS_JOINTS` places.
    """
    layout = task_layout(env_id)  # its error names declare_layout
    env = gym.make(env_id).unwrapped
    model, spec, mechanics = env.model, layout.spec, layout.mechanics
    exogenous = EXOGENOUS_JOINTS.get(env_id, {})
    extra_qpos = [(int(model.jnt_qposadr[model.joint(name).id]), index) for name, index in exogenous.items()]
    placed = set(mechanics.qpos_index) | {address for address, _ in extra_qpos}
    unplaced = [model.joint(j).name for j in range(model.njnt) if int(model.jnt_qposadr[j]) not in placed]
    if unplaced:
        raise ValueError(
            f"the exact step of {env_id} cannot set joints {unplaced} from an observation: its layout names them in "
            "no coordinate (an exogenous joint's position would have to be read off the observation)"
        )
    qpos_index, dof_index = list(mechanics.qpos_index), list(mechanics.dof_index)

    def step(observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        observations = np.asarray(observations, dtype=np.float64)
        q, q_dot = spec.obs_to_generalized(observations)
        next_observations = np.empty_like(observations)
        for row in range(len(observations)):
            qpos, qvel = np.array(env.init_qpos, dtype=np.float64), np.zeros(model.nv)
            qpos[qpos_index], qvel[dof_index] = q[row], q_dot[row]
            for address, index in extra_qpos:
                qpos[address] = observations[row, index]
            env.set_state(qpos, qvel)
            env.do_simulation(np.asarray(actions[row], dtype=np.float64), env.frame_skip)
            next_observations[row] = env._get_obs()
        return next_observations

    return step


def true_dynamics(env: str) -> StepFn:
    """The exact step of ``env``: one of the seven systems (short name or id), ``Pendulum-v1``, or a Gymnasium MuJoCo
    task with an observation layout (:func:`layout_step`)."""
    env_id = resolve_env_id(env)
    if env_id == "Pendulum-v1":
        return pendulum_v1_step()
    for spec in SYSTEMS.values():
        if env_id == spec.env_id:
            return system_step(spec.name)
    if find_layout(env_id) is not None:
        return layout_step(env_id)
    known = ", ".join(["Pendulum-v1", *SYSTEMS, *declared_layouts()])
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

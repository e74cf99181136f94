"""Trajectories of Gymnasium MuJoCo tasks with an observation layout (:func:`sb3_achgn.envs.declare_layout`).

:func:`sb3_achgn.data.generate_trajectories` comes here for such a task's id. The task's own ``step`` makes the
observations (a fingertip-to-target vector or a constraint force is whatever the env computes), with uniform
random actions in [-1, 1] mapped onto the action space, as SB3 maps a policy's; termination is ignored, so every
trajectory has its full length. Whole-range initial states are :func:`sample_task_states`: the coordinates drawn
as a Dyna's whole-range branch starts are (:func:`sb3_achgn.envs.layouts.draw_coordinates`), every other joint (a
target) from the env's reset.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from sb3_achgn.data.dataset import TrajectoryDataset
from sb3_achgn.data.inputs import checked_actions, checked_initial_states
from sb3_achgn.envs.layouts import VELOCITY_WIDENING, TaskLayout, draw_coordinates, find_layout

_STATE_STREAM = 2  # as sb3_achgn.data.generate's: whole-range states apart from the reset and action streams
REFERENCE_TRAJECTORIES = 16
"""Random-action trajectories from the env's resets whose velocities give the whole-range velocity ranges when no
real data are given (the supervised protocol's stand-in for a replay buffer)."""
REFERENCE_STEPS = 200


def task_layout(env_id: str) -> TaskLayout:
    layout = find_layout(env_id)
    if layout is None:
        raise ValueError(f"{env_id} has no observation layout; declare one with sb3_achgn.envs.declare_layout")
    return layout


def _observe(env: Any) -> np.ndarray:
    """The env's observation of its current state (MuJoCo envs' ``_get_obs``, after ``set_state``'s forward pass)."""
    if not hasattr(env, "_get_obs"):
        raise ValueError(f"{type(env).__name__} has no _get_obs: initial states can be set only on MuJoCo envs")
    return np.asarray(env._get_obs(), dtype=np.float64)


def _env_action(env: Any, action: np.ndarray) -> np.ndarray:
    """SAC's action in [-1, 1] on the env's Box action space (``policy.unscale_action``)."""
    low, high = env.action_space.low, env.action_space.high
    return low + 0.5 * (action + 1.0) * (high - low)


def sample_task_states(
    env_id: str,
    n: int,
    seed: int = 0,
    reference: np.ndarray | None = None,
    widening: float = VELOCITY_WIDENING,
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` whole-range initial states ``(qpos (n, nq), qvel (n, nv))`` of a task with a layout, MuJoCo's full state.

    The layout's coordinates come from :func:`~sb3_achgn.envs.layouts.draw_coordinates` (joint ranges, the circle,
    velocities over ``reference``'s range widened by ``widening``), the other joints from the env's seeded resets.

    :param reference: real observations ``(..., obs_dim)`` for the velocity ranges; default: those of
        :data:`REFERENCE_TRAJECTORIES` random-action trajectories of :data:`REFERENCE_STEPS` steps from the resets.
    """
    layout = task_layout(env_id)
    if reference is None:
        reference = generate_task_trajectories(env_id, REFERENCE_TRAJECTORIES, REFERENCE_STEPS, seed).observations
    q, q_dot = draw_coordinates(layout, n, np.random.default_rng([seed, _STATE_STREAM]), reference, widening)
    env = gym.make(env_id).unwrapped
    qpos, qvel = np.empty((n, env.model.nq)), np.empty((n, env.model.nv))
    for i in range(n):
        env.reset(seed=seed if i == 0 else None)
        qpos[i], qvel[i] = env.data.qpos, env.data.qvel
    env.close()
    qpos[:, list(layout.mechanics.qpos_index)] = q
    qvel[:, list(layout.mechanics.dof_index)] = q_dot
    return qpos, qvel


def generate_task_trajectories(
    env_id: str,
    n_trajectories: int,
    length: int,
    seed: int = 0,
    actions: np.ndarray | None = None,
    initial_states: tuple[np.ndarray, np.ndarray] | str | None = None,
    progress: bool = False,
) -> TrajectoryDataset:
    """:func:`sb3_achgn.data.generate_trajectories` for a task with a layout, by a loop over the env's ``step``.

    :param initial_states: None or ``"paper"`` (the env's resets), ``"whole_range"`` (:func:`sample_task_states`
        with ``seed``) or MuJoCo's full ``(qpos (N, nq), qvel (N, nv))``.
    """
    layout = task_layout(env_id)
    if n_trajectories < 1 or length < 1:
        raise ValueError(f"n_trajectories and length must be positive, got {n_trajectories} and {length}")
    given = actions is not None
    actions = checked_actions(actions, n_trajectories, length, layout.spec.act_dim, seed)
    if isinstance(initial_states, str):
        if initial_states not in ("paper", "whole_range"):
            raise ValueError(f"initial_states must be 'paper' or 'whole_range', got {initial_states!r}")
        initial_states = sample_task_states(env_id, n_trajectories, seed) if initial_states == "whole_range" else None
    env = gym.make(env_id).unwrapped  # no TimeLimit or termination: every trajectory has its full length
    if initial_states is not None:
        initial_states = checked_initial_states(initial_states, n_trajectories, env.model.nq, env.model.nv)
    observations = np.empty((n_trajectories, length + 1, layout.spec.obs_dim))
    rewards = np.empty((n_trajectories, length))
    for i in tqdm(range(n_trajectories), desc=f"{env_id}: rollout", disable=not progress, leave=False):
        observations[i, 0], _ = env.reset(seed=seed if i == 0 else None)
        if initial_states is not None:
            env.set_state(initial_states[0][i], initial_states[1][i])
            observations[i, 0] = _observe(env)
        for t in range(length):
            observations[i, t + 1], rewards[i, t], *_ = env.step(_env_action(env, actions[i, t]))
    env.close()
    source = "given" if given else "uniform"
    return TrajectoryDataset(observations, actions, rewards, env_id, layout.spec.dt, seed, source)

"""Batched trajectories of the seven systems with MuJoCo's multi-threaded ``mujoco.rollout``.

Initial states come from the environment's own seeded reset distribution (``env.reset(seed=seed)``,
then ``env.reset()`` for each further trajectory), actions are i.i.d. uniform in [-1, 1] and held
for one step (or given). :func:`generate_with_env_loop` produces the same arrays with a plain loop
over ``env.step``; it is the reference the tests and the speed benchmark compare with.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np
from mujoco import rollout
from tqdm.auto import tqdm

from sb3_achgn.data.dataset import TrajectoryDataset
from sb3_achgn.envs import ControlSystemEnv, get_physics_spec, make

_ACTION_STREAM = 1  # seeds the action generator apart from the environment's reset generator
_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


def uniform_actions(n: int, length: int, act_dim: int, seed: int) -> np.ndarray:
    """Actions ``(n, length, act_dim)``, uniform in [-1, 1], float32 like the environments' action space."""
    rng = np.random.default_rng([seed, _ACTION_STREAM])
    return rng.uniform(-1.0, 1.0, size=(n, length, act_dim)).astype(np.float32)


def reset_states(env: ControlSystemEnv, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` initial states ``(qpos (n, nq), qvel (n, nv))`` drawn by the environment's seeded resets."""
    qpos = np.empty((n, env.model.nq))
    qvel = np.empty((n, env.model.nv))
    for i in range(n):
        env.reset(seed=seed if i == 0 else None)
        qpos[i], qvel[i] = env.data.qpos, env.data.qvel
    return qpos, qvel


def _checked_actions(actions: np.ndarray | None, n: int, length: int, act_dim: int, seed: int) -> np.ndarray:
    if actions is None:
        return uniform_actions(n, length, act_dim, seed)
    actions = np.asarray(actions)
    if actions.shape != (n, length, act_dim):
        raise ValueError(f"actions must have shape (n, length, act_dim) = {(n, length, act_dim)}, got {actions.shape}")
    if not np.all(np.isfinite(actions)):
        raise ValueError("actions contain NaN or inf; the simulators would be poisoned")
    return np.clip(actions, -1.0, 1.0)


def generate_trajectories(
    system: str,
    n_trajectories: int,
    length: int,
    seed: int = 0,
    actions: np.ndarray | None = None,
    n_threads: int | None = None,
    chunk_size: int = 128,
    progress: bool = False,
) -> TrajectoryDataset:
    """Simulate ``n_trajectories`` trajectories of ``length`` steps with ``mujoco.rollout``.

    :param system: short name or Gymnasium id of one of the seven systems.
    :param n_trajectories: N.
    :param length: L, steps per trajectory.
    :param seed: seeds the reset distribution and the uniform actions; the same seed gives the same arrays.
    :param actions: ``(N, L, act_dim)`` actions to apply instead of uniform ones (clipped to [-1, 1]).
    :param n_threads: threads of MuJoCo's rollout pool (default: the machine's CPU count).
    :param chunk_size: trajectories simulated per call, which bounds the memory of MuJoCo's state output.
    :param progress: show a progress bar over chunks.
    """
    spec = get_physics_spec(system)
    if n_trajectories < 1 or length < 1:
        raise ValueError(f"n_trajectories and length must be positive, got {n_trajectories} and {length}")
    given = actions is not None
    actions = _checked_actions(actions, n_trajectories, length, spec.act_dim, seed)
    env = ControlSystemEnv(spec.name)
    model = env.model
    qpos, qvel = reset_states(env, n_trajectories, seed)
    n_threads = n_threads or os.cpu_count() or 1
    thread_data = [mujoco.MjData(model) for _ in range(n_threads)]

    # Offsets of qpos and qvel in MuJoCo's full physics state vector (time comes first).
    nstate = mujoco.mj_stateSize(model, _STATE_SPEC)
    qpos_start = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME)
    qvel_start = qpos_start + model.nq
    initial = np.empty((n_trajectories, nstate))
    data = env.data
    for i in range(n_trajectories):
        data.qpos[:], data.qvel[:] = qpos[i], qvel[i]
        mujoco.mj_getState(model, data, initial[i], _STATE_SPEC)

    observations = np.empty((n_trajectories, length + 1, spec.obs_dim))
    observations[:, 0] = spec.generalized_to_obs(qpos, qvel)
    control = actions.astype(np.float64)
    with rollout.Rollout(nthread=n_threads) as pool:
        starts = range(0, n_trajectories, chunk_size)
        for start in tqdm(starts, desc=f"{spec.name}: rollout", disable=not progress, leave=False):
            stop = min(start + chunk_size, n_trajectories)
            state, _ = pool.rollout(model, thread_data, initial[start:stop], control[start:stop], nstep=length)
            # (chunk, L, nstate) -> qpos (chunk, L, nq), qvel (chunk, L, nv)
            observations[start:stop, 1:] = spec.generalized_to_obs(
                state[..., qpos_start:qvel_start], state[..., qvel_start : qvel_start + model.nv]
            )
    rewards = spec.reward(observations[:, :-1], actions, observations[:, 1:])
    return TrajectoryDataset(observations, actions, rewards, spec.name, spec.dt, seed, "given" if given else "uniform")


def generate_with_env_loop(
    system: str, n_trajectories: int, length: int, seed: int = 0, actions: np.ndarray | None = None
) -> TrajectoryDataset:
    """The same trajectories as :func:`generate_trajectories`, by a Python loop over ``env.step``.

    The environment is made with ``gymnasium.make`` (with its wrappers), as a user would make it.
    """
    spec = get_physics_spec(system)
    given = actions is not None
    actions = _checked_actions(actions, n_trajectories, length, spec.act_dim, seed)
    env = make(spec.name, max_episode_steps=max(length, spec.episode_steps))
    observations = np.empty((n_trajectories, length + 1, spec.obs_dim))
    rewards = np.empty((n_trajectories, length))
    for i in range(n_trajectories):
        observations[i, 0], _ = env.reset(seed=seed if i == 0 else None)
        for t in range(length):
            observations[i, t + 1], rewards[i, t], *_ = env.step(actions[i, t])
    env.close()
    return TrajectoryDataset(observations, actions, rewards, spec.name, spec.dt, seed, "given" if given else "uniform")

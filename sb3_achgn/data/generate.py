"""Batched trajectories of the seven systems with MuJoCo's multi-threaded ``mujoco.rollout``.

Initial states come from the environment's own seeded reset distribution (``env.reset(seed=seed)``,
then ``env.reset()`` for each further trajectory) unless they are given, e.g. drawn over the whole state
space by :func:`sample_initial_states`; actions are i.i.d. uniform in [-1, 1] and held for one step (or
given). :func:`generate_with_env_loop` produces the same arrays with a plain loop over ``env.step``; it is
the reference the tests and the speed benchmark compare with. :func:`system_energy` is the true energy of states.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import mujoco
import numpy as np
from mujoco import rollout
from tqdm.auto import tqdm

from sb3_achgn.data.dataset import TrajectoryDataset
from sb3_achgn.data.inputs import InitialStates, checked_actions, checked_initial_states
from sb3_achgn.data.render import checked_view, render_frames
from sb3_achgn.data.tasks import generate_task_trajectories
from sb3_achgn.envs import ControlSystemEnv, get_physics_spec, make
from sb3_achgn.envs.layouts import find_layout
from sb3_achgn.envs.rewards import CART_MARGIN
from sb3_achgn.envs.systems import find_system

_STATE_STREAM = 2  # seeds the whole-range initial states apart from both
_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS

INITIAL_STATE_DISTRIBUTIONS = ("paper", "whole_range")
"""``"paper"``: the environment's resets (hanging at rest, 0.01 noise); ``"whole_range"``: see
:func:`sample_initial_states`."""

CART_RANGE = CART_MARGIN
"""Half-width (m) of the whole-range cart positions. The reward's centring term is shaped on |x| <= 2 m (margin 2)
and constant beyond, so this is where the cart's position matters to the task; the physics is the same at any x."""


def reset_states(env: ControlSystemEnv, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` initial states ``(qpos (n, nq), qvel (n, nv))`` drawn by the environment's seeded resets."""
    qpos = np.empty((n, env.model.nq))
    qvel = np.empty((n, env.model.nv))
    for i in range(n):
        env.reset(seed=seed if i == 0 else None)
        qpos[i], qvel[i] = env.data.qpos, env.data.qvel
    return qpos, qvel


def sample_initial_states(
    system: str,
    n: int,
    seed: int = 0,
    distribution: str = "whole_range",
    velocity_range: Sequence[float] | None = None,
    cart_range: float = CART_RANGE,
) -> InitialStates:
    """``n`` seeded initial states ``(qpos (n, nq), qvel (n, nv))`` of ``system`` for :func:`generate_trajectories`.

    - ``"whole_range"``: every hinge angle uniform on the circle, [-pi, pi); the cart's x uniform in
      [-cart_range, cart_range]; each velocity uniform in [-v_i, v_i], with v_i from ``velocity_range`` or else the
      system's :attr:`~sb3_achgn.envs.PhysicsSpec.typical_velocity` (per coordinate, the speed that carries a
      swing-up's energy or that full actuation gives over a half turn). All coordinates independent. Drawn from a
      generator of its own (``default_rng([seed, 2])``), apart from the reset and action streams.
    - ``"paper"``: the environment's own resets, hanging at rest with 0.01 noise: exactly the states
      :func:`generate_trajectories` starts from when it is given none, with the same seed.

    :param system: short name or Gymnasium id of one of the seven systems.
    :param n: number of states.
    :param seed: the same seed gives the same states.
    :param distribution: one of :data:`INITIAL_STATE_DISTRIBUTIONS`.
    :param velocity_range: v_i per coordinate (nv non-negative numbers), overriding the system's typical velocity.
    :param cart_range: half-width of the cart positions in m (systems with a cart).
    """
    spec = get_physics_spec(system)
    if distribution not in INITIAL_STATE_DISTRIBUTIONS:
        valid = ", ".join(INITIAL_STATE_DISTRIBUTIONS)
        raise ValueError(f"distribution must be one of {valid}, got {distribution!r}")
    if n < 1:
        raise ValueError(f"n must be positive, got {n}")
    if distribution == "paper":
        env = ControlSystemEnv(spec.name)
        states = reset_states(env, n, seed)
        env.close()
        return states
    speeds = np.asarray(spec.typical_velocity if velocity_range is None else velocity_range, dtype=np.float64)
    if speeds.shape != (spec.n,) or not np.all(np.isfinite(speeds) & (speeds >= 0)):
        raise ValueError(
            f"velocity_range must be {spec.n} finite non-negative speeds, one per coordinate of {spec.name} "
            f"{spec.coordinate_names}, got {velocity_range!r}"
        )
    if not (math.isfinite(cart_range) and cart_range >= 0):
        raise ValueError(f"cart_range must be a finite non-negative distance in m, got {cart_range}")
    half_widths = np.array([cart_range if kind == "slide" else math.pi for kind in spec.coordinates])
    rng = np.random.default_rng([seed, _STATE_STREAM])
    # (n, nq) and (n, nv), each column scaled to its coordinate's half-width
    qpos = rng.uniform(-1.0, 1.0, size=(n, spec.n)) * half_widths
    qvel = rng.uniform(-1.0, 1.0, size=(n, spec.n)) * speeds
    return qpos, qvel


def system_energy(system: str, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """The true energy E = T + V ``(...)`` of states ``qpos (..., nq)``, ``qvel (..., nv)``, computed by MuJoCo.

    The same numbers as :meth:`ControlSystemEnv.energy` summed. T = q_dot' M(q) q_dot / 2 and V, the gravitational
    potential with every pivot at height 0, equal the closed forms of Ramesh & Ravindran (arXiv 2212.02179) to about
    1e-12: e.g. the pendulum's E = q_dot^2 / 2 + 9.8 cos q runs from -9.8 hanging at rest to 9.8 upright at rest.
    Conserved along unforced trajectories, up to RK4's truncation error at the env dt.
    """
    spec = get_physics_spec(system)
    qpos, qvel = np.asarray(qpos, dtype=np.float64), np.asarray(qvel, dtype=np.float64)
    if qpos.shape[-1:] != (spec.n,) or qvel.shape != qpos.shape:
        raise ValueError(
            f"{spec.name} states must be qpos and qvel of one shape (..., {spec.n}); got {qpos.shape} and {qvel.shape}"
        )
    env = ControlSystemEnv(spec.name)
    # (..., n) -> (N, n) and back to (...)
    flat_qpos, flat_qvel = qpos.reshape(-1, spec.n), qvel.reshape(-1, spec.n)
    energy = np.empty(len(flat_qpos))
    for i in range(len(flat_qpos)):
        env.set_state(flat_qpos[i], flat_qvel[i])
        energy[i] = sum(env.energy())
    env.close()
    return energy.reshape(qpos.shape[:-1])


def physics_state_layout(model: mujoco.MjModel) -> tuple[int, slice, slice]:
    """The size of MuJoCo's full physics state vector (``mjSTATE_FULLPHYSICS``, what ``mujoco.rollout`` takes and
    returns) and where qpos and qvel lie in it (time comes first)."""
    qpos_start = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME)
    qvel_start = qpos_start + model.nq
    return (
        mujoco.mj_stateSize(model, _STATE_SPEC),
        slice(qpos_start, qvel_start),
        slice(qvel_start, qvel_start + model.nv),
    )


def generate_trajectories(
    system: str,
    n_trajectories: int,
    length: int,
    seed: int = 0,
    actions: np.ndarray | None = None,
    n_threads: int | None = None,
    chunk_size: int = 128,
    progress: bool = False,
    initial_states: InitialStates | str | None = None,
    render: int | None = None,
    render_extent: float | None = None,
) -> TrajectoryDataset:
    """Simulate ``n_trajectories`` trajectories of ``length`` steps with ``mujoco.rollout``.

    :param system: short name or Gymnasium id of one of the seven systems, or of a task with a layout (below).
    :param n_trajectories: N.
    :param length: L, steps per trajectory.
    :param seed: seeds the reset distribution and the uniform actions; the same seed gives the same arrays.
    :param actions: ``(N, L, act_dim)`` actions to apply instead of uniform ones (clipped to [-1, 1]).
    :param n_threads: threads of MuJoCo's rollout pool (default: the machine's CPU count).
    :param chunk_size: trajectories simulated per call, which bounds the memory of MuJoCo's state output.
    :param progress: show a progress bar over chunks.
    :param initial_states: ``(qpos (N, nq), qvel (N, nv))`` to start from instead of the environment's resets,
        e.g. ``sample_initial_states(system, N, seed)``, or the name of one of :data:`INITIAL_STATE_DISTRIBUTIONS`
        (drawn by :func:`sample_initial_states` with ``seed``; ``"paper"`` is the same as None). The dataset's
        metadata does not record them: keep the arguments that drew them to reproduce it.
    :param render: also render every state, the initial one included, into ``dataset.frames``
        ``(N, L + 1, render, render, 3)`` uint8 frames of this size (:class:`~sb3_achgn.data.FrameRenderer`: about
        0.5 to 2 ms a frame on the CPU, so rendering, not simulation, sets the pace). The states are the same.
    :param render_extent: half-height of the rendered view in m (default :func:`~sb3_achgn.data.default_extent`).

    A Gymnasium MuJoCo task with an observation layout (``"Reacher-v5"``, :func:`sb3_achgn.envs.declare_layout`)
    is simulated by its own ``step`` instead (:func:`sb3_achgn.data.tasks.generate_task_trajectories`, no
    rendering), its whole-range states drawn by :func:`sb3_achgn.data.tasks.sample_task_states`.
    """
    if find_system(system) is None and find_layout(system) is not None:
        if render is not None:
            raise ValueError(f"render= draws the seven systems; {system} is a Gymnasium task (render it with its env)")
        return generate_task_trajectories(system, n_trajectories, length, seed, actions, initial_states, progress)
    spec = get_physics_spec(system)
    if n_trajectories < 1 or length < 1:
        raise ValueError(f"n_trajectories and length must be positive, got {n_trajectories} and {length}")
    if render is not None:
        checked_view(spec.name, render, render_extent)  # before simulating
    given = actions is not None
    actions = checked_actions(actions, n_trajectories, length, spec.act_dim, seed)
    env = ControlSystemEnv(spec.name)
    model = env.model
    if isinstance(initial_states, str):
        initial_states = sample_initial_states(spec.name, n_trajectories, seed, initial_states)
    if initial_states is None:
        qpos, qvel = reset_states(env, n_trajectories, seed)
    else:
        qpos, qvel = checked_initial_states(initial_states, n_trajectories, model.nq, model.nv)
    n_threads = n_threads or os.cpu_count() or 1
    thread_data = [mujoco.MjData(model) for _ in range(n_threads)]

    nstate, qpos_slice, qvel_slice = physics_state_layout(model)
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
            observations[start:stop, 1:] = spec.generalized_to_obs(state[..., qpos_slice], state[..., qvel_slice])
    rewards = spec.reward(observations[:, :-1], actions, observations[:, 1:])
    frames = None
    if render is not None:
        # Drawn from the stored observations' coordinates (angles through arctan2, the same poses as the simulated
        # qpos to rounding), so re-rendering a dataset's observations reproduces its frames bit for bit.
        q, _ = spec.obs_to_generalized(observations)  # (N, L + 1, nq)
        frames = render_frames(spec.name, q, render, render_extent, progress)
    source = "given" if given else "uniform"
    return TrajectoryDataset(observations, actions, rewards, spec.name, spec.dt, seed, source, frames=frames)


def generate_with_env_loop(
    system: str,
    n_trajectories: int,
    length: int,
    seed: int = 0,
    actions: np.ndarray | None = None,
    initial_states: InitialStates | None = None,
) -> TrajectoryDataset:
    """The same trajectories as :func:`generate_trajectories`, by a Python loop over ``env.step``.

    The environment is made with ``gymnasium.make`` (with its wrappers), as a user would make it. Given initial
    states are set after each reset with ``set_state``, as a user would set them.
    """
    spec = get_physics_spec(system)
    given = actions is not None
    actions = checked_actions(actions, n_trajectories, length, spec.act_dim, seed)
    env = make(spec.name, max_episode_steps=max(length, spec.episode_steps))
    if initial_states is not None:
        initial_states = checked_initial_states(initial_states, n_trajectories, spec.n, spec.n)
    observations = np.empty((n_trajectories, length + 1, spec.obs_dim))
    rewards = np.empty((n_trajectories, length))
    for i in range(n_trajectories):
        observations[i, 0], _ = env.reset(seed=seed if i == 0 else None)
        if initial_states is not None:
            # The reward depends on the state reached only, so the reset observation the env keeps for it is harmless.
            unwrapped = env.unwrapped
            unwrapped.set_state(initial_states[0][i], initial_states[1][i])
            observations[i, 0] = spec.generalized_to_obs(unwrapped.data.qpos.copy(), unwrapped.data.qvel.copy())
        for t in range(length):
            observations[i, t + 1], rewards[i, t], *_ = env.step(actions[i, t])
    env.close()
    return TrajectoryDataset(observations, actions, rewards, spec.name, spec.dt, seed, "given" if given else "uniform")

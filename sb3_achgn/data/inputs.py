"""What the trajectory generators take, checked: uniform random actions, given actions and initial states."""

from __future__ import annotations

import numpy as np

_ACTION_STREAM = 1  # seeds the action generator apart from the environment's reset generator

InitialStates = tuple[np.ndarray, np.ndarray]
"""``(qpos (N, nq), qvel (N, nv))`` in MuJoCo's order: generalized coordinates and their velocities."""


def uniform_actions(n: int, length: int, act_dim: int, seed: int) -> np.ndarray:
    """Actions ``(n, length, act_dim)``, uniform in [-1, 1], float32 like the environments' action space."""
    rng = np.random.default_rng([seed, _ACTION_STREAM])
    return rng.uniform(-1.0, 1.0, size=(n, length, act_dim)).astype(np.float32)


def checked_initial_states(initial_states: InitialStates, n: int, nq: int, nv: int) -> InitialStates:
    fix = f"pass (qpos (N, nq), qvel (N, nv)) = ({(n, nq)}, {(n, nv)}), e.g. from sample_initial_states(system, {n})"
    if not isinstance(initial_states, tuple | list) or len(initial_states) != 2:
        raise ValueError(f"initial_states must be a pair of arrays: {fix}")
    qpos, qvel = (np.array(array, dtype=np.float64) for array in initial_states)
    if qpos.shape != (n, nq) or qvel.shape != (n, nv):
        raise ValueError(f"initial_states have shapes {qpos.shape} and {qvel.shape}; {fix}")
    if not (np.all(np.isfinite(qpos)) and np.all(np.isfinite(qvel))):
        raise ValueError("initial_states contain NaN or inf; the simulators would be poisoned")
    return qpos, qvel


def checked_actions(actions: np.ndarray | None, n: int, length: int, act_dim: int, seed: int) -> np.ndarray:
    if actions is None:
        return uniform_actions(n, length, act_dim, seed)
    actions = np.asarray(actions)
    if actions.shape != (n, length, act_dim):
        raise ValueError(f"actions must have shape (n, length, act_dim) = {(n, length, act_dim)}, got {actions.shape}")
    if not np.all(np.isfinite(actions)):
        raise ValueError("actions contain NaN or inf; the simulators would be poisoned")
    return np.clip(actions, -1.0, 1.0)

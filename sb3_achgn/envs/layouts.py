"""Observation layouts of MuJoCo envs: which observation entry is which coordinate, declared once, as data.

The physics world models (``lnn``, ``achgn_coords``, ``achgn_mech``) read (q, q_dot) off an observation through a
:class:`~sb3_achgn.envs.systems.PhysicsSpec`. For a Gymnasium MuJoCo env, the spec's mechanics come from the
simulator (:mod:`sb3_achgn.envs.mujoco_model`) and its observation layout from one call::

    from sb3_achgn.envs import declare_layout

    declare_layout(
        "Reacher-v5",
        positions={"joint0": (0, 2), "joint1": (1, 3)},  # (cos index, sin index) of a hinge, or the raw value's index
        velocities={"joint0": 6, "joint1": 7},
        carried=(4, 5),  # the target: constant over an episode
        predicted=(8, 9),  # fingertip minus target: a function of the state, learned by a small head
    )

after which ``ACHGNDyna("MlpPolicy", "Reacher-v5", world_model="lnn")`` finds it by the env's id. Every observation
entry must be named once. InvertedPendulum-v5, InvertedDoublePendulum-v5 and Reacher-v5 come declared
(:data:`BUILTIN_LAYOUTS`). :func:`whole_range_observations` draws observations over a task's whole state range
for a Dyna's ``branch_starts="whole_range"``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_achgn.envs.mujoco_model import Mechanics, read_mechanics
from sb3_achgn.envs.systems import ObsEntry, PhysicsSpec

Position = int | tuple[int, int]
"""A coordinate's position entries: the index of its raw value (a slide, or an angle observed as itself) or the
indices ``(cos, sin)`` of a hinge angle observed through its cosine and sine."""

VELOCITY_WIDENING = 1.5
"""Whole-range draws take each velocity (and each unlimited slide's position) uniform over the range the real data
show, ``[min, max]`` of the replay buffer, widened about its centre by this factor: an imagined branch starts a
little beyond what the agent has seen, where a physics model is still right and a learned one guesses."""


@dataclass(frozen=True)
class TaskLayout:
    """A declared MuJoCo env: its spec (mechanics and observation layout) and what whole-range draws need."""

    env_id: str | None
    spec: PhysicsSpec
    mechanics: Mechanics
    frame_skip: int
    obs_low: tuple[float, ...]
    """The observation space's bounds (``-inf`` / ``inf`` where unbounded, as MuJoCo envs' usually are), narrowed by
    :func:`declare_layout`'s ``bounds``."""
    obs_high: tuple[float, ...]


BUILTIN_LAYOUTS: dict[str, dict[str, Any]] = {
    # obs = (qpos, qvel): cart x, raw pole angle, then their velocities
    "InvertedPendulum-v5": {"positions": {"slider": 0, "hinge": 1}, "velocities": {"slider": 2, "hinge": 3}},
    # obs = (x, sin q1, sin q2, cos q1, cos q2, clip(qvel, +-10), clip(qfrc_constraint[0], +-10))
    "InvertedDoublePendulum-v5": {
        "positions": {"slider": 0, "hinge": (3, 1), "hinge2": (4, 2)},
        "velocities": {"slider": 5, "hinge": 6, "hinge2": 7},
        "predicted": (8,),
        "bounds": {index: (-10.0, 10.0) for index in (5, 6, 7, 8)},
    },
    # obs = (cos q, sin q, target xy, qvel of the arm, (fingertip - target) xy)
    "Reacher-v5": {
        "positions": {"joint0": (0, 2), "joint1": (1, 3)},
        "velocities": {"joint0": 6, "joint1": 7},
        "carried": (4, 5),
        "predicted": (8, 9),
    },
}
"""The layouts this package declares, as :func:`declare_layout`'s keywords, read from each env's ``_get_obs``
(gymnasium 1.x, default keywords)."""

_DECLARED: dict[str, TaskLayout] = {}


def _entries(
    obs_dim: int,
    joints: Sequence[str],
    positions: Mapping[str, Position],
    velocities: Mapping[str, int],
    carried: Sequence[int],
    predicted: Sequence[int],
    what: str,
) -> tuple[ObsEntry, ...]:
    """The layout's entries in observation order; every entry named exactly once, every index in range."""
    named: dict[int, ObsEntry] = {}

    def name(index: int, entry: ObsEntry) -> None:
        if not isinstance(index, int | np.integer) or not 0 <= index < obs_dim:
            raise ValueError(
                f"{what}: the layout names observation entry {index!r} ({entry.label}), but the observation has "
                f"{obs_dim} entries (0 to {obs_dim - 1}): the layout does not match the observation's size"
            )
        if int(index) in named:
            raise ValueError(
                f"{what}: observation entry {index} is named twice: {named[int(index)].label}, {entry.label}"
            )
        named[int(index)] = entry

    for coordinate, joint in enumerate(joints):
        position = positions[joint]
        if isinstance(position, tuple | list):
            cos_index, sin_index = position
            name(cos_index, ObsEntry("cos", coordinate, f"cos {joint}"))
            name(sin_index, ObsEntry("sin", coordinate, f"sin {joint}"))
        else:
            name(position, ObsEntry("position", coordinate, joint))
        name(velocities[joint], ObsEntry("velocity", coordinate, f"d{joint}/dt"))
    for kind, indices in (("carried", carried), ("predicted", predicted)):
        for index in indices:
            name(index, ObsEntry(kind, -1, f"{kind} {index}"))  # type: ignore[arg-type]
    missing = [index for index in range(obs_dim) if index not in named]
    if missing:
        raise ValueError(
            f"{what}: observation entries {missing} are named by no layout entry; name each in positions=, "
            "velocities=, carried= (constant over a rollout) or predicted= (a learned function of the state)"
        )
    return tuple(named[index] for index in range(obs_dim))


def declare_layout(
    env: str | gym.Env,
    positions: Mapping[str, Position],
    velocities: Mapping[str, int],
    carried: Sequence[int] = (),
    predicted: Sequence[int] = (),
    *,
    bounds: Mapping[int, tuple[float, float]] | None = None,
    env_id: str | None = None,
    register: bool = True,
) -> PhysicsSpec:
    """Declare which observation entries of a MuJoCo env are its coordinates; returns the env's :class:`PhysicsSpec`.

    The mechanics (coordinate kinds, actuators, damping, gravity, ``dt = frame_skip x timestep``) are read from the
    env's ``env.unwrapped.model`` for the joints named here; every other joint (a target's slides) is outside the
    model's coordinates, and its observation entries are exogenous.

    :param env: a Gymnasium id (made with ``gymnasium.make`` and its default keywords) or a MuJoCo env instance.
    :param positions: joint name -> the index of its raw value in the observation, or ``(cos index, sin index)``
        for a hinge observed through its cosine and sine.
    :param velocities: joint name -> the index of its velocity; the same joints as ``positions``.
    :param carried: indices of exogenous entries a model carries unchanged through a rollout (a target).
    :param predicted: indices of exogenous entries a model predicts from the state with a small learned head (a
        fingertip-to-target vector, a constraint force).
    :param bounds: index -> ``(low, high)`` for entries the env clips where its observation space does not say so
        (InvertedDoublePendulum-v5's velocities, clipped to +-10): whole-range draws stay within them.
    :param env_id: the id to register the layout under (default: the env's ``spec.id``).
    :param register: register it, so that the agents and ``make_world_model(env=...)`` find it by the env's id.
    :raises ValueError: a layout that does not match the observation (an index out of range, an entry named twice
        or by nothing, a joint without a velocity).
    :raises NonSmoothMechanicsError: free or ball joints, contacts, equality constraints
        (:func:`~sb3_achgn.envs.mujoco_model.check_smooth_mechanics`).
    """
    made = isinstance(env, str)
    instance = gym.make(env) if made else env
    try:
        env_id = env_id or (instance.spec.id if instance.spec is not None else None)
        layout = _declare(instance, env_id, positions, velocities, carried, predicted, bounds or {})
    finally:
        if made:
            instance.close()
    if register:
        if env_id is None:
            raise ValueError("the env has no Gymnasium id (env.spec is None): pass env_id= to register its layout")
        _DECLARED[env_id] = layout
    return layout.spec


def _declare(
    env: gym.Env,
    env_id: str | None,
    positions: Mapping[str, Position],
    velocities: Mapping[str, int],
    carried: Sequence[int],
    predicted: Sequence[int],
    bounds: Mapping[int, tuple[float, float]],
) -> TaskLayout:
    what = env_id or type(env.unwrapped).__name__
    model = getattr(env.unwrapped, "model", None)
    if model is None or not hasattr(model, "jnt_type"):
        raise ValueError(f"{what}: a layout reads the mechanics off a MuJoCo env's model (env.unwrapped.model)")
    space = env.observation_space
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"{what}: a layout describes a flat Box observation, got {space}")
    if set(positions) != set(velocities):
        raise ValueError(
            f"{what}: positions= and velocities= must name the same joints, got {sorted(positions)} and "
            f"{sorted(velocities)}"
        )
    mechanics = read_mechanics(model, list(positions), int(getattr(env.unwrapped, "frame_skip", 1)), what)
    for joint, kind in zip(mechanics.joints, mechanics.coordinates, strict=True):
        if kind == "slide" and isinstance(positions[joint], tuple | list):
            raise ValueError(f"{what}: {joint} is a slide joint; give the index of its raw position, not (cos, sin)")
    entries = _entries(space.shape[0], mechanics.joints, positions, velocities, carried, predicted, what)
    max_steps = env.spec.max_episode_steps if env.spec is not None else None
    spec = PhysicsSpec(
        what, env_id or what, "", mechanics.dt, mechanics.coordinates, mechanics.actuated, mechanics.action_scale,
        gravity=mechanics.gravity, init_qpos=tuple(float(model.qpos0[i]) for i in mechanics.qpos_index),
        episode_steps=int(max_steps or 1000), layout=entries, damping=mechanics.damping, joint_names=mechanics.joints,
    )  # fmt: skip
    low, high = np.array(space.low, dtype=np.float64), np.array(space.high, dtype=np.float64)
    for index, (entry_low, entry_high) in bounds.items():
        if not 0 <= index < len(low) or not entry_low < entry_high:
            raise ValueError(
                f"{what}: bounds must map observation indices to (low, high), got {index}: {entry_low, entry_high}"
            )
        low[index], high[index] = max(low[index], entry_low), min(high[index], entry_high)
    frame_skip = int(getattr(env.unwrapped, "frame_skip", 1))
    return TaskLayout(env_id, spec, mechanics, frame_skip, tuple(low.tolist()), tuple(high.tolist()))


def find_layout(env_id: str | None) -> TaskLayout | None:
    """The layout declared for ``env_id`` (a built-in one is declared on first use), or None."""
    if env_id is None:
        return None
    if env_id not in _DECLARED and env_id in BUILTIN_LAYOUTS:
        declare_layout(env_id, **BUILTIN_LAYOUTS[env_id])
    return _DECLARED.get(env_id)


def declared_layouts() -> tuple[str, ...]:
    """The ids with a layout: the built-in ones and those declared in this process."""
    return tuple(dict.fromkeys([*BUILTIN_LAYOUTS, *_DECLARED]))


def coordinate_bounds(
    layout: TaskLayout, reference: np.ndarray, widening: float = VELOCITY_WIDENING
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(q_low, q_high, v_low, v_high)``, each ``(n,)``: where whole-range draws take each coordinate.

    A position: its joint's range where the joint is limited, the full circle for an unlimited hinge, the
    observation space's bounds where they are finite, else the reference's range widened by ``widening``; a
    velocity: the observation space's bounds where finite, else the reference's range widened by ``widening``.

    :param reference: real observations ``(..., obs_dim)`` (a replay buffer's, read in place).
    """
    spec = layout.spec
    reference = np.asarray(reference).reshape(-1, spec.obs_dim)  # a view of a replay buffer's array: no copy
    if len(reference) == 0:
        raise ValueError("whole-range draws need real observations to take the velocity ranges from; got none")
    if not widening >= 1:
        raise ValueError(f"widening must be >= 1 (it widens the data's range), got {widening}")
    low, high = np.asarray(layout.obs_low), np.asarray(layout.obs_high)
    position = [spec.obs_index("position", i) if spec.coordinates[i] == "slide" else 0 for i in range(spec.n)]
    seen_low = reference.min(0).astype(np.float64)  # (obs_dim,)
    seen_high = reference.max(0).astype(np.float64)
    if not (np.all(np.isfinite(seen_low)) and np.all(np.isfinite(seen_high))):
        raise ValueError("whole-range draws need finite real observations; these contain NaN or inf")

    def widened(columns: list[int]) -> tuple[np.ndarray, np.ndarray]:
        centre, half = (seen_high[columns] + seen_low[columns]) / 2, (seen_high[columns] - seen_low[columns]) / 2
        return centre - widening * half, centre + widening * half

    q_low, q_high = widened(position)  # the slides' (the hinges' are replaced below)
    v_low, v_high = widened(list(spec.velocity_indices))
    for i, kind in enumerate(spec.coordinates):
        joint_range = layout.mechanics.ranges[i]
        if joint_range is not None:
            q_low[i], q_high[i] = joint_range
        elif kind == "hinge":
            q_low[i], q_high[i] = -math.pi, math.pi
        elif np.isfinite(low[position[i]]) and np.isfinite(high[position[i]]):
            q_low[i], q_high[i] = low[position[i]], high[position[i]]
        index = spec.velocity_indices[i]
        if np.isfinite(low[index]) and np.isfinite(high[index]):
            v_low[i], v_high[i] = low[index], high[index]
    return q_low, q_high, v_low, v_high


def draw_coordinates(
    layout: TaskLayout, n: int, rng: np.random.Generator, reference: np.ndarray, widening: float = VELOCITY_WIDENING
) -> tuple[np.ndarray, np.ndarray]:
    """``(q (n, n_coordinates), q_dot (n, n_coordinates))``, each coordinate independent and uniform over
    :func:`coordinate_bounds`."""
    q_low, q_high, v_low, v_high = coordinate_bounds(layout, reference, widening)
    return rng.uniform(q_low, q_high, size=(n, len(q_low))), rng.uniform(v_low, v_high, size=(n, len(v_low)))


def whole_range_observations(
    layout: TaskLayout, n: int, rng: np.random.Generator, reference: np.ndarray, widening: float = VELOCITY_WIDENING
) -> np.ndarray:
    """``n`` observations ``(n, obs_dim)`` over the task's whole state range, float32: coordinates from
    :func:`draw_coordinates`, exogenous entries from random rows of ``reference`` (real observations, a replay
    buffer's), all of a row's together (a target and what goes with it)."""
    reference = np.asarray(reference).reshape(-1, layout.spec.obs_dim)
    q, q_dot = draw_coordinates(layout, n, rng, reference, widening)
    rows = reference[rng.integers(len(reference), size=n)].astype(np.float64)
    return layout.spec.generalized_to_obs(q, q_dot, layout.spec.exogenous(rows)).astype(np.float32)

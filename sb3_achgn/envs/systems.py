"""Typed physics specifications of the seven control systems (``docs/environments.md``).

A :class:`PhysicsSpec` is what later code needs to know about a system without simulating it:
its time step, which generalized coordinates the actions push and how hard, and the layout of the
observation vector, with maps between observations and generalized coordinates ``(q, q_dot)``.
The physics itself (masses, lengths, integrator) lives in the MJCF files under ``assets/``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal, NamedTuple

import numpy as np

from sb3_achgn.envs.rewards import swing_up_reward
from sb3_achgn.utils import array_namespace

CoordinateKind = Literal["slide", "hinge"]
EntryKind = Literal["position", "cos", "sin", "velocity", "carried", "predicted"]
EXOGENOUS_KINDS = ("carried", "predicted")
"""Observation entries the mechanics does not evolve: ``"carried"`` ones (a target's position) stay as they are over
a model's rollout; ``"predicted"`` ones (a fingertip-to-target vector, a constraint force) are a learned function of
the state. Their ``coordinate`` is -1."""


class ObsEntry(NamedTuple):
    """One entry of the observation vector: what it is and which generalized coordinate it describes.

    ``"position"`` is the coordinate itself (a slide's x, or a raw hinge angle), ``"cos"`` and ``"sin"`` those of a
    hinge angle, ``"velocity"`` its time derivative; :data:`EXOGENOUS_KINDS` describe no coordinate (-1).
    """

    kind: EntryKind
    coordinate: int
    label: str


@dataclass(frozen=True)
class PhysicsSpec:
    """What is known about one of the seven systems (or a Gymnasium MuJoCo task with a declared layout,
    :func:`sb3_achgn.envs.declare_layout`), independent of the simulator.

    Generalized coordinates are in MuJoCo's ``qpos`` order: the cart's slide joint ``x`` first (where
    there is a cart), then the hinge angles, each relative to the previous link, with 0 = upright.

    :param name: short name, e.g. ``"cart2pole"``.
    :param env_id: Gymnasium id, e.g. ``"sb3_achgn/Cart2Pole-v0"``.
    :param xml: MJCF file name under ``sb3_achgn/envs/assets``.
    :param dt: environment time step in seconds (one RK4 step of MuJoCo).
    :param coordinates: kind of each generalized coordinate, ``"slide"`` (the cart) or ``"hinge"``.
    :param actuated: index of the generalized coordinate each action dimension pushes.
    :param action_scale: force (N) or torque (N m) of each action dimension at ``|a| = 1``.
    :param gravity: gravitational acceleration in m/s^2 (0 for the reacher, which moves in a horizontal plane).
    :param init_qpos: mean initial configuration (hanging down at rest).
    :param init_noise: standard deviation of the Gaussian noise added to every coordinate at reset.
    :param episode_steps: steps until truncation; the systems never terminate.
    :param layout: the observation's entries in order, where they are not the seven systems' (positions: x raw,
        cos and sin of each angle; then every velocity); empty for that canonical layout. Gymnasium tasks
        (:func:`sb3_achgn.envs.declare_layout`) have their own, exogenous entries included.
    :param damping: per coordinate, the viscous damping (N s/m or N m s/rad) of its joint, a known force
        ``-damping * q_dot``; empty for none (the seven systems).
    :param joint_names: per coordinate, the MuJoCo joint's name, where it is not the seven systems' naming.
    """

    name: str
    env_id: str
    xml: str
    dt: float
    coordinates: tuple[CoordinateKind, ...]
    actuated: tuple[int, ...]
    action_scale: tuple[float, ...]
    gravity: float = 9.8
    init_qpos: tuple[float, ...] = ()
    init_noise: float = 0.01
    episode_steps: int = 1000
    layout: tuple[ObsEntry, ...] = ()
    damping: tuple[float, ...] = ()
    joint_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if len(self.actuated) != len(self.action_scale):
            raise ValueError(f"{self.name}: one action scale per actuated coordinate is needed")
        if len(self.init_qpos) != self.n:
            raise ValueError(f"{self.name}: init_qpos needs {self.n} entries, got {len(self.init_qpos)}")
        for field_name in ("damping", "joint_names"):
            if getattr(self, field_name) and len(getattr(self, field_name)) != self.n:
                raise ValueError(f"{self.name}: {field_name} needs {self.n} entries, one per coordinate")
        if self.layout:
            self._check_layout()

    def _check_layout(self) -> None:
        """Every coordinate needs its velocity and either its raw position or both cos and sin (a hinge), once."""
        for i, name in enumerate(self.coordinate_names):
            kinds = sorted(entry.kind for entry in self.layout if entry.coordinate == i)
            if kinds not in (["position", "velocity"], ["cos", "sin", "velocity"]):
                raise ValueError(
                    f"{self.name}: coordinate {name} needs one velocity entry and either one position entry or a cos "
                    f"and a sin entry in the observation layout; it has {kinds or 'none'}"
                )
            if self.coordinates[i] == "slide" and "cos" in kinds:
                raise ValueError(f"{self.name}: coordinate {name} is a slide; it has no cos and sin entries")
        stray = [
            entry for entry in self.layout if entry.kind not in EXOGENOUS_KINDS and not 0 <= entry.coordinate < self.n
        ]
        if stray:
            raise ValueError(f"{self.name}: layout entries {stray} name no coordinate of {self.coordinate_names}")

    @property
    def n(self) -> int:
        """Number of generalized coordinates."""
        return len(self.coordinates)

    @property
    def act_dim(self) -> int:
        return len(self.actuated)

    @property
    def has_cart(self) -> bool:
        return "slide" in self.coordinates

    @cached_property
    def cart_coordinate(self) -> int | None:
        """Index of the cart's coordinate ``x`` in ``q``, or None."""
        return self.coordinates.index("slide") if self.has_cart else None

    @cached_property
    def link_coordinates(self) -> tuple[int, ...]:
        """Indices in ``q`` of the hinge angles, from the base to the tip of the chain."""
        return tuple(i for i, kind in enumerate(self.coordinates) if kind == "hinge")

    @cached_property
    def coordinate_names(self) -> tuple[str, ...]:
        """Names of the coordinates as in docs/environments.md and the MJCF joints: x, theta1.. or q1.. (or the
        MuJoCo joints' names, :attr:`joint_names`, where they are given)."""
        if self.joint_names:
            return self.joint_names
        angle = "theta" if self.has_cart else "q"
        names, links = [], 0
        for kind in self.coordinates:
            if kind == "slide":
                names.append("x")
            else:
                links += 1
                names.append(f"{angle}{links}")
        return tuple(names)

    @cached_property
    def observation_layout(self) -> tuple[ObsEntry, ...]:
        """Observation entries in order: :attr:`layout` where it is given, else :attr:`canonical_layout`."""
        return self.layout or self.canonical_layout

    @cached_property
    def canonical_layout(self) -> tuple[ObsEntry, ...]:
        """The seven systems' order: positions (x raw, cos and sin of each angle), then all velocities; also the
        features ``trig(q)`` the coordinate models' networks read, on any layout."""
        entries: list[ObsEntry] = []
        for i, name in enumerate(self.coordinate_names):
            if self.coordinates[i] == "slide":
                entries.append(ObsEntry("position", i, name))
            else:
                entries += [ObsEntry("cos", i, f"cos {name}"), ObsEntry("sin", i, f"sin {name}")]
        entries += [ObsEntry("velocity", i, f"d{name}/dt") for i, name in enumerate(self.coordinate_names)]
        return tuple(entries)

    @property
    def obs_dim(self) -> int:
        return len(self.observation_layout)

    def obs_index(self, kind: EntryKind, coordinate: int) -> int:
        """Position in the observation vector of the entry ``kind`` of coordinate ``coordinate``."""
        for index, entry in enumerate(self.observation_layout):
            if entry.kind == kind and entry.coordinate == coordinate:
                return index
        raise KeyError(f"{self.name} has no observation entry {kind!r} for coordinate {coordinate}")

    @cached_property
    def _position_sources(self) -> tuple[tuple[int | None, int | None, int | None], ...]:
        """Per coordinate, ``(raw index, None, None)`` or ``(None, cos index, sin index)`` in the observation."""
        sources = []
        for i in range(self.n):
            kinds = {entry.kind for entry in self.observation_layout if entry.coordinate == i}
            if "position" in kinds:
                sources.append((self.obs_index("position", i), None, None))
            else:
                sources.append((None, self.obs_index("cos", i), self.obs_index("sin", i)))
        return tuple(sources)

    def _indices(self, *kinds: str) -> tuple[int, ...]:
        return tuple(index for index, entry in enumerate(self.observation_layout) if entry.kind in kinds)

    @cached_property
    def velocity_indices(self) -> tuple[int, ...]:
        """Where q_dot's entries lie in the observation, in coordinate order."""
        return tuple(self.obs_index("velocity", i) for i in range(self.n))

    @cached_property
    def exogenous_indices(self) -> tuple[int, ...]:
        """Where the exogenous entries (:data:`EXOGENOUS_KINDS`) lie in the observation, in its order."""
        return self._indices(*EXOGENOUS_KINDS)

    @cached_property
    def carried_indices(self) -> tuple[int, ...]:
        return self._indices("carried")

    @cached_property
    def predicted_indices(self) -> tuple[int, ...]:
        return self._indices("predicted")

    def exogenous(self, obs: Any) -> Any:
        """The exogenous entries ``(..., n_exogenous)`` of observations ``(..., obs_dim)``, in their order."""
        return obs[..., list(self.exogenous_indices)]

    def obs_to_generalized(self, obs: Any) -> tuple[Any, Any]:
        """Map observations ``(..., obs_dim)`` to ``(q, q_dot)``, each ``(..., n)``; numpy or torch.

        Angles given by cos and sin come back through ``arctan2(sin, cos)``, so they lie in (-pi, pi]; raw ones as
        they are.
        """
        xp = array_namespace(obs)
        q = [
            obs[..., raw] if raw is not None else xp.arctan2(obs[..., sin], obs[..., cos])
            for raw, cos, sin in self._position_sources
        ]
        if not self.layout:  # the canonical layout: the velocities are the last n entries
            return xp.stack(q, -1), obs[..., self.n_positions :]
        return xp.stack(q, -1), obs[..., list(self.velocity_indices)]

    def generalized_to_obs(self, q: Any, q_dot: Any, exogenous: Any = None) -> Any:
        """Map ``(q, q_dot)``, each ``(..., n)``, to observations ``(..., obs_dim)``; numpy or torch.

        :param exogenous: ``(..., n_exogenous)`` values of the exogenous entries, in the observation's order; needed
            where the layout has some (:attr:`exogenous_indices`).
        """
        xp = array_namespace(q, q_dot)
        if self.exogenous_indices and exogenous is None:
            raise ValueError(
                f"{self.name}'s observation has exogenous entries {list(self.exogenous_indices)}: pass their values"
            )
        columns, n_exogenous = [], 0
        for entry in self.observation_layout:
            if entry.kind == "position":
                columns.append(q[..., entry.coordinate])
            elif entry.kind == "cos":
                columns.append(xp.cos(q[..., entry.coordinate]))
            elif entry.kind == "sin":
                columns.append(xp.sin(q[..., entry.coordinate]))
            elif entry.kind == "velocity":
                columns.append(q_dot[..., entry.coordinate])
            else:
                columns.append(exogenous[..., n_exogenous])
                n_exogenous += 1
        return xp.stack(columns, -1)

    @property
    def typical_velocity(self) -> tuple[float, ...]:
        """Per coordinate, a typical speed (m/s or rad/s) of the system: see :data:`TYPICAL_VELOCITY`."""
        return TYPICAL_VELOCITY[self.name]

    @property
    def n_positions(self) -> int:
        """Number of position entries (raw, cos or sin) of the observation: on the canonical layout, the entries
        before the velocities."""
        return len(self._indices("position", "cos", "sin"))

    @property
    def n_features(self) -> int:
        """Size of ``trig(q)``: one feature per slide, cos and sin per hinge (:attr:`canonical_layout`)."""
        return len(self.coordinates) + sum(kind == "hinge" for kind in self.coordinates)

    def damping_force(self, q_dot: Any) -> Any:
        """The joints' viscous forces ``-damping * q_dot`` ``(..., n)``; zero where the spec has no damping."""
        if not self.damping:
            return q_dot * 0.0
        if array_namespace(q_dot) is np:
            return -q_dot * np.asarray(self.damping)
        return -q_dot * q_dot.new_tensor(self.damping)  # torch, on q_dot's device and in its dtype

    def generalized_force(self, action: Any) -> Any:
        """Generalized forces ``(..., n)`` of actions ``(..., act_dim)``.

        Actions are clipped to [-1, 1], scaled by ``action_scale`` and placed on the actuated coordinates.
        """
        xp = array_namespace(action)
        clipped = xp.clip(action, -1.0, 1.0)
        zeros = clipped[..., 0] * 0.0
        columns = [zeros] * self.n
        for j, coordinate in enumerate(self.actuated):
            columns[coordinate] = clipped[..., j] * self.action_scale[j]
        return xp.stack(columns, -1)

    def reward(self, obs: Any, action: Any, next_obs: Any) -> Any:
        """Batched reward of transitions, numpy or torch: see :func:`sb3_achgn.envs.rewards.swing_up_reward`."""
        if self.layout:
            raise ValueError(
                f"{self.name}: a spec with its own observation layout (a Gymnasium task's) has no swing-up reward; the "
                "task's reward is its env's (closed forms: sb3_achgn.envs.task_functions)"
            )
        return swing_up_reward(self, obs, action, next_obs)


_PI = math.pi

SYSTEMS: dict[str, PhysicsSpec] = {
    spec.name: spec
    for spec in (
        PhysicsSpec("pendulum", "sb3_achgn/Pendulum-v0", "pendulum.xml", 0.02, ("hinge",), (0,), (2.0,),
                    init_qpos=(_PI,)),
        PhysicsSpec("reacher", "sb3_achgn/Reacher-v0", "reacher.xml", 0.02, ("hinge", "hinge"), (0, 1), (0.1, 0.1),
                    gravity=0.0, init_qpos=(_PI, 0.0)),
        PhysicsSpec("cartpole", "sb3_achgn/CartPole-v0", "cartpole.xml", 0.01, ("slide", "hinge"), (0,), (10.0,),
                    init_qpos=(0.0, _PI)),
        PhysicsSpec("cart2pole", "sb3_achgn/Cart2Pole-v0", "cart2pole.xml", 0.01, ("slide", "hinge", "hinge"),
                    (0,), (10.0,), init_qpos=(0.0, _PI, 0.0)),
        PhysicsSpec("acrobot", "sb3_achgn/Acrobot-v0", "acrobot.xml", 0.01, ("hinge", "hinge"), (1,), (1.75,),
                    init_qpos=(_PI, 0.0)),
        PhysicsSpec("cart3pole", "sb3_achgn/Cart3Pole-v0", "cart3pole.xml", 0.01,
                    ("slide", "hinge", "hinge", "hinge"), (0, 3), (10.0, 1.0), init_qpos=(0.0, _PI, 0.0, 0.0)),
        PhysicsSpec("acro3bot", "sb3_achgn/Acro3Bot-v0", "acro3bot.xml", 0.01, ("hinge", "hinge", "hinge"),
                    (0, 2), (0.5, 2.0), init_qpos=(_PI, 0.0, 0.0)),
    )
}  # fmt: skip
"""The seven systems by short name, in the paper's order."""


# Per coordinate i, the larger of two speeds, rounded up to 0.1, with M_ii the diagonal of the mass matrix at the
# straight pose (relative angles 0, as hanging and upright):
# - gravity: sqrt(2 dV / M_ii), where coordinate i's kinetic energy alone is dV = V(upright) - V(hanging), the energy
#   a swing-up must add. For the pendulum that is sqrt(4 g) = 6.26 rad/s, the speed of a fall from upright.
# - actuation: sqrt(2 a d), the speed full force gives coordinate i alone from rest, a = action scale / M_ii, over
#   d = a half turn (pi rad) for a hinge or 1 m for the cart (half the reward's centred range). It sets the carts'
#   speeds, the reacher's (no gravity, dV = 0) and the acrobot's q2.
# Why not the speeds the chains reach: released from upright at rest (E = the upright energy), the 99th percentile of
# |q_dot| is about (12, 28, 38) rad/s for the acro3bot's (q1, q2, q3), but the tip's fast relative speed comes with the
# middle link turning the other way. Drawn independently in such a box, half the states have E > 28 J against the
# upright energy's 4.41, and RK4 at the env dt drifts by over 1 J in 200 unforced steps. With the ranges below the
# acro3bot's median energy is 4.8 J and its median drift 0.01 J (500 states).
#   system     dV (J)  M_ii                      gravity              actuation          -> range
#   pendulum   19.6    1                         6.26                 3.54               -> 6.3
#   reacher    0       0.267, 0.0333             0, 0                 1.53, 4.34         -> 1.6, 4.4
#   cartpole   0.98    1.1, 0.0333               1.34, 7.67           4.26, -            -> 4.3, 7.7
#   cart2pole  3.92    1.2, 0.267, 0.0333        2.56, 5.42, 15.3     4.08, -, -         -> 4.1, 5.5, 15.4
#   acrobot    3.92    0.267, 0.0333             5.42, 15.3           -, 18.2            -> 5.5, 18.2
#   cart3pole  8.82    1.3, 0.9, 0.267, 0.0333   3.68, 4.43, 8.13, 23.0   3.92, -, -, 13.7   -> 4.0, 4.5, 8.2, 23.1
#   acro3bot   8.82    0.9, 0.267, 0.0333        4.43, 8.13, 23.0     1.87, -, 19.4      -> 4.5, 8.2, 23.1
TYPICAL_VELOCITY: dict[str, tuple[float, ...]] = {
    "pendulum": (6.3,),
    "reacher": (1.6, 4.4),
    "cartpole": (4.3, 7.7),
    "cart2pole": (4.1, 5.5, 15.4),
    "acrobot": (5.5, 18.2),
    "cart3pole": (4.0, 4.5, 8.2, 23.1),
    "acro3bot": (4.5, 8.2, 23.1),
}
"""Per system and coordinate (``qvel`` order), a typical speed in m/s (cart) or rad/s: the larger of the speed that
carries a swing-up's energy and the speed full actuation gives over a half turn (or 1 m); the source shows the numbers.

The velocity range of the whole-range initial states (:func:`sb3_achgn.data.sample_initial_states`).
"""


class UnknownEnvironmentError(ValueError):
    """An environment name that is neither one of the seven systems nor a registered Gymnasium id."""


def valid_names() -> str:
    return ", ".join(f"{name} ({spec.env_id})" for name, spec in SYSTEMS.items())


def find_system(name: str) -> PhysicsSpec | None:
    """The spec whose short name (any case) or Gymnasium id is ``name``, else None."""
    key = name.strip()
    return next((spec for spec in SYSTEMS.values() if key.lower() == spec.name or key == spec.env_id), None)


def get_physics_spec(name: str) -> PhysicsSpec:
    """The spec of one of the seven systems, by short name (any case) or Gymnasium id."""
    spec = find_system(name)
    if spec is None:
        raise UnknownEnvironmentError(f"Unknown system {name!r}. Valid systems: {valid_names()}.")
    return spec

"""World models by name: ``make_world_model("achgn", system="pendulum")`` and friends."""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any

import gymnasium as gym

from sb3_achgn.envs.layouts import declared_layouts, find_layout
from sb3_achgn.envs.systems import PhysicsSpec, get_physics_spec
from sb3_achgn.envs.task_functions import TASK_FUNCTIONS, task_functions
from sb3_achgn.world_models.base import WorldModel
from sb3_achgn.world_models.spaces import check_spaces

WORLD_MODELS: dict[str, tuple[type[WorldModel], dict[str, Any]]] = {}
"""name -> (class, preset keyword arguments); presets are overridden by the caller's keywords."""


class UnknownWorldModelError(ValueError):
    """A world-model name that is not registered."""


class WorldModelUnavailableError(ValueError):
    """A world model asked for an environment it cannot model (LNN or ``achgn_mech`` without a physics spec)."""


def register_world_model(name: str, cls: type[WorldModel], **preset: Any) -> None:
    """Make ``cls`` buildable as ``name``, with ``preset`` keywords under the caller's.

    Each model module calls this at its end, once per name, so that importing the module registers its models
    (one class can serve several names: ``achgn``, ``hgn`` and ``inp_hgn`` are presets of one network).
    """
    WORLD_MODELS[name] = (cls, preset)


def world_model_class(name: str) -> tuple[type[WorldModel], dict[str, Any]]:
    """The class and preset keywords registered as ``name``; :class:`UnknownWorldModelError` lists the valid names."""
    if name not in WORLD_MODELS:
        raise UnknownWorldModelError(f"Unknown world model {name!r}. Valid names: {', '.join(WORLD_MODELS)}.")
    return WORLD_MODELS[name]


def _from_env(env: gym.Env) -> tuple[int, int, float, PhysicsSpec | None]:
    obs_dim, act_dim = check_spaces(env.observation_space, env.action_space)
    unwrapped = env.unwrapped
    dt = float(getattr(unwrapped, "dt", 0.0) or 0.0)
    if dt <= 0:
        raise ValueError(f"{unwrapped} has no positive `dt`; pass dt= explicitly")
    return obs_dim, act_dim, dt, getattr(unwrapped, "physics_spec", None)


def coordinates_of(env_id: str | None) -> PhysicsSpec | None:
    """A Gymnasium task's coordinates: its closed forms' (``TaskFunctions.coordinates``, Pendulum-v1's) or its
    declared observation layout's (:func:`sb3_achgn.envs.declare_layout`, built in for InvertedPendulum-v5,
    InvertedDoublePendulum-v5 and Reacher-v5); None where it has neither."""
    task = task_functions(env_id)
    if task is not None and task.coordinates is not None:
        return task.coordinates
    layout = find_layout(env_id)
    return layout.spec if layout is not None else None


def tasks_with_coordinates() -> str:
    """The Gymnasium ids with coordinates, for messages."""
    tasks = [env_id for env_id, task in TASK_FUNCTIONS.items() if task.coordinates is not None]
    return ", ".join([*tasks, *declared_layouts()])


def task_coordinates(
    cls: type[WorldModel], env_id: str | None, params: Mapping[str, Any] | None = None
) -> PhysicsSpec | None:
    """A Gymnasium task's coordinates (:func:`coordinates_of`) for a model that needs a :class:`PhysicsSpec`
    (``cls.needs_spec(params)``: the LNN, ``achgn_mech``'s time reversal); None for any other model or task.
    ``params``: the model's hyperparameters, its registry preset included."""
    return coordinates_of(env_id) if cls.needs_spec(params or {}) else None


def check_layout_size(spec: PhysicsSpec | None, obs_dim: int) -> None:
    """Refuse a task's coordinates whose layout does not describe the env's observation (other env keywords)."""
    if spec is not None and spec.obs_dim != obs_dim:
        raise ValueError(
            f"the observation layout of {spec.env_id} describes {spec.obs_dim} entries, but this env's observation "
            f"has {obs_dim} (made with other keywords?): declare its layout with sb3_achgn.envs.declare_layout"
        )


DEFAULT_WITH_COORDINATES, DEFAULT_WITH_A_LAYOUT, DEFAULT_WITHOUT_COORDINATES = "achgn_coords", "achgn_mech", "achgn"
"""What the agents build when no world model is named: AC-HGN in its best measured form for the task
(docs/world_models.md, "AC-HGN in the task's coordinates"; docs/dyna.md, "The default world model"). Where the task
has coordinates, ``achgn_coords``; with a cart (a slide) with :data:`CART_KEYWORDS`. On a MuJoCo task with a declared
observation layout the mechanical AC-HGN: there ``achgn_coords`` at its own floor diverged from its first steps on
Reacher-v5 (its initial M(q) near-singular under 200 N m torques) and had non-finite steps on
InvertedDoublePendulum-v5, while ``achgn_mech`` trained on both (docs/results/supervised-tasks-whole-range). Inside
ACHGNDyna (docs/rl.md, "The Gymnasium MuJoCo tasks") it made SAC slower on InvertedDoublePendulum-v5 and was level
on Reacher-v5, where the exact model was level with SAC too: no form is measured to pay there."""

COORDINATE_KEYWORDS: dict[str, Any] = {"action_embedding": "configuration", "shared_trunk": False}
"""``achgn_coords``' keywords wherever it is the default: its learned force affine in the action on the configuration
alone (G(c) a, the input map of a port-Hamiltonian system) and one network each for A(c) and V(c), as the LNN's M and
V. Fitted on the agent's first 250 random steps of Pendulum-v1, its one-step error over the whole state range was
0.041 +- 0.011 over ten seeds against 0.091 +- 0.055 for the model's own form (the force an MLP on the whole
observation, A and V on one trunk); inside ACHGNDyna at 10 updates per step it reached -200 in fewer steps than SAC
where the model's own form did not (docs/benchmarks.md, "Which part of AC-HGN in coordinates errs at the first
refit"). The model's own defaults stay, so that archives made before load as they were."""

CART_KEYWORDS: dict[str, Any] = {"metric_floor": 0.01}
"""``achgn_coords``' keywords where the task has a cart: M(q)^-1 at least 0.01 I (M(q) at most 100 I). At its own
floor of 1e-3 its inverse mass matrix reached the floor on the cart systems' whole-range data (non-finite steps on
cartpole and cart2pole, cart3pole diverged); at 0.01 all three trained. Inside ACHGNDyna on the cartpole it ended
above the mechanical AC-HGN on every seed of three, whose refits diverged on one (docs/results/rl-cartpole-default)."""


def default_world_model(
    spec: PhysicsSpec | None, kwargs: Mapping[str, Any] | None = None
) -> tuple[str, dict[str, Any], str]:
    """The registry name an agent builds with ``world_model=None`` for a task with coordinates ``spec`` (None: none),
    the keywords it adds under the caller's ``kwargs``, and why (a line for the log).

    ``achgn_coords`` with :data:`COORDINATE_KEYWORDS` where the task has coordinates (and :data:`CART_KEYWORDS` where
    it has a cart), ``achgn_mech`` where it has a declared observation layout (``spec.layout``: a Gymnasium MuJoCo
    task's), provided every keyword in ``kwargs`` is the chosen model's own; else ``achgn``, the AC-HGN that learns
    its phase space.
    """
    if spec is not None:
        name = DEFAULT_WITH_A_LAYOUT if spec.layout else DEFAULT_WITH_COORDINATES
        defaults: dict[str, Any] = {}
        if name == DEFAULT_WITH_COORDINATES:
            defaults = {**COORDINATE_KEYWORDS, **(CART_KEYWORDS if spec.has_cart else {})}
        cls, _ = world_model_class(name)
        own = set(inspect.signature(cls.__init__).parameters)
        foreign = sorted(set(kwargs or {}) - own)
        if not foreign:
            if spec.layout:
                form = "the mechanical AC-HGN (a MuJoCo task's layout: docs/world_models.md)"
            else:
                form = f"AC-HGN in the task's coordinates, with {defaults}" + (" (a cart)" if spec.has_cart else "")
            why = (
                f"world model {name!r}: {form}, the best measured AC-HGN form where a task has coordinates; "
                f"world_model='{DEFAULT_WITHOUT_COORDINATES}' learns the phase space instead"
            )
            return name, defaults, why
        reason = f"world_model_kwargs {foreign} are not {name!r}'s"
    else:
        reason = (
            f"the task has no coordinates (a PhysicsSpec: the seven systems, {tasks_with_coordinates()}; declare "
            "a MuJoCo env's with sb3_achgn.envs.declare_layout)"
        )
    why = (
        f"world model {DEFAULT_WITHOUT_COORDINATES!r}, AC-HGN with a learned phase space: {reason}, so the forms "
        "that read the task's coordinates do not apply"
    )
    return DEFAULT_WITHOUT_COORDINATES, {}, why


def _spec_of(system: str | PhysicsSpec) -> PhysicsSpec:
    """One of the seven systems by short name or id, or a Gymnasium task with coordinates (``"Pendulum-v1"``, a
    declared layout's id)."""
    if isinstance(system, PhysicsSpec):
        return system
    found = coordinates_of(system.strip())
    return found if found is not None else get_physics_spec(system)  # its error lists the valid names


def make_world_model(
    name: str,
    *,
    system: str | PhysicsSpec | None = None,
    env: gym.Env | None = None,
    obs_dim: int | None = None,
    act_dim: int | None = None,
    dt: float | None = None,
    **kwargs: Any,
) -> WorldModel:
    """Build the model ``name`` for one of the seven systems (``system=``), a Gymnasium env (``env=``), or given sizes.

    :param name: a registry name (see :data:`WORLD_MODELS`).
    :param system: short name, id or :class:`PhysicsSpec` of one of the seven systems, or the id of a Gymnasium task
        with coordinates (:func:`coordinates_of`: ``"Pendulum-v1"``, ``"Reacher-v5"``, a declared layout's).
    :param env: any Gymnasium env with Box observations and actions and a ``dt`` (MuJoCo envs have one).
    :param kwargs: the model's hyperparameters, on top of the name's preset.
    """
    cls, preset = world_model_class(name)
    params = {**preset, **kwargs}
    spec: PhysicsSpec | None = None
    if system is not None:
        spec = _spec_of(system)
        obs_dim, act_dim, dt = spec.obs_dim, spec.act_dim, spec.dt
    elif env is not None:
        obs_dim, act_dim, dt, spec = _from_env(env)
        if spec is None:
            spec = task_coordinates(cls, env.spec.id if env.spec is not None else None, params)
            check_layout_size(spec, obs_dim)
    if obs_dim is None or act_dim is None or dt is None:
        raise ValueError("make_world_model needs system=, env=, or all of obs_dim=, act_dim= and dt=")
    if cls.needs_spec(params) and spec is None:
        others = ", ".join(n for n, (c, p) in WORLD_MODELS.items() if not c.needs_spec(p))
        raise WorldModelUnavailableError(
            f"{name} needs the system's generalized coordinates, actuated coordinates and action scale "
            f"(a PhysicsSpec), which the seven sb3_achgn systems and {tasks_with_coordinates()} provide (system= or "
            "env=); declare a MuJoCo env's observation layout with sb3_achgn.envs.declare_layout. "
            f"Models that run anywhere: {others}."
        )
    model = cls(obs_dim, act_dim, dt, physics_spec=spec, **params)
    model.name = name  # the registry name, which `config` records (one class serves several names)
    return model

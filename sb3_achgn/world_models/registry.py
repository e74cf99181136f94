"""World models by name: ``make_world_model("achgn", system="pendulum")`` and friends."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from sb3_achgn.envs.systems import PhysicsSpec, get_physics_spec
from sb3_achgn.world_models.base import WorldModel
from sb3_achgn.world_models.spaces import check_spaces

WORLD_MODELS: dict[str, tuple[type[WorldModel], dict[str, Any]]] = {}
"""name -> (class, preset keyword arguments); presets are overridden by the caller's keywords."""


class UnknownWorldModelError(ValueError):
    """A world-model name that is not registered."""


class WorldModelUnavailableError(ValueError):
    """A world model asked for an environment it cannot model (LNN without a physics spec)."""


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
    :param system: short name, id or :class:`PhysicsSpec` of one of the seven systems.
    :param env: any Gymnasium env with Box observations and actions and a ``dt`` (MuJoCo envs have one).
    :param kwargs: the model's hyperparameters, on top of the name's preset.
    """
    cls, preset = world_model_class(name)
    spec: PhysicsSpec | None = None
    if system is not None:
        spec = system if isinstance(system, PhysicsSpec) else get_physics_spec(system)
        obs_dim, act_dim, dt = spec.obs_dim, spec.act_dim, spec.dt
    elif env is not None:
        obs_dim, act_dim, dt, spec = _from_env(env)
    if obs_dim is None or act_dim is None or dt is None:
        raise ValueError("make_world_model needs system=, env=, or all of obs_dim=, act_dim= and dt=")
    if cls.needs_physics_spec and spec is None:
        others = ", ".join(n for n, (c, _) in WORLD_MODELS.items() if not c.needs_physics_spec)
        raise WorldModelUnavailableError(
            f"{name} needs the system's generalized coordinates, actuated coordinates and action scale "
            f"(a PhysicsSpec), which only the seven sb3_achgn systems provide. Models that run anywhere: {others}."
        )
    model = cls(obs_dim, act_dim, dt, physics_spec=spec, **{**preset, **kwargs})
    model.name = name  # the registry name, which `config` records (one class serves several names)
    return model

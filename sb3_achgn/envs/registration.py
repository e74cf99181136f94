"""Gymnasium registration of the seven systems, and name resolution for the whole project."""

from __future__ import annotations

import gymnasium as gym

from sb3_achgn.envs.systems import SYSTEMS, UnknownEnvironmentError, find_system, get_physics_spec, valid_names

ENTRY_POINT = "sb3_achgn.envs.control_env:ControlSystemEnv"


def register_systems() -> None:
    """Register ``sb3_achgn/<System>-v0`` for each system; calling it again changes nothing."""
    for spec in SYSTEMS.values():
        if spec.env_id not in gym.registry:
            gym.register(
                id=spec.env_id,
                entry_point=ENTRY_POINT,
                max_episode_steps=spec.episode_steps,
                kwargs={"system": spec.name},
            )


def resolve_env_id(name: str) -> str:
    """The Gymnasium id for an environment name: a short name of the seven systems, or any registered id.

    >>> resolve_env_id("cartpole")
    'sb3_achgn/CartPole-v0'
    """
    spec = find_system(name)
    if spec is not None:
        return spec.env_id
    if name.strip() in gym.registry:
        return name.strip()
    raise UnknownEnvironmentError(
        f"Unknown environment {name!r}. The seven systems are: {valid_names()}; "
        "any other registered Gymnasium id (such as Pendulum-v1) is accepted as well."
    )


def parse_systems(text: str) -> list[str]:
    """``"all"`` or a comma-separated list of short names or ids of the seven systems, as short names; unknown
    names raise :class:`UnknownEnvironmentError` with the valid ones."""
    if text.strip().lower() == "all":
        return list(SYSTEMS)
    return [get_physics_spec(name).name for name in text.split(",") if name.strip()]

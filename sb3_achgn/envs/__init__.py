"""The seven control systems of the AC-HGN paper as Gymnasium environments simulated with MuJoCo.

Importing this package registers ``sb3_achgn/Pendulum-v0``, ``sb3_achgn/Reacher-v0``, ``sb3_achgn/CartPole-v0``,
``sb3_achgn/Cart2Pole-v0``, ``sb3_achgn/Acrobot-v0``, ``sb3_achgn/Cart3Pole-v0`` and ``sb3_achgn/Acro3Bot-v0``.
"""

from sb3_achgn.envs.control_env import ASSETS, ControlSystemEnv, make
from sb3_achgn.envs.registration import parse_systems, register_systems, resolve_env_id
from sb3_achgn.envs.rewards import swing_up_reward, tolerance
from sb3_achgn.envs.systems import SYSTEMS, ObsEntry, PhysicsSpec, UnknownEnvironmentError, get_physics_spec

register_systems()

__all__ = [
    "ASSETS",
    "SYSTEMS",
    "ControlSystemEnv",
    "ObsEntry",
    "PhysicsSpec",
    "UnknownEnvironmentError",
    "get_physics_spec",
    "make",
    "parse_systems",
    "register_systems",
    "resolve_env_id",
    "swing_up_reward",
    "tolerance",
]

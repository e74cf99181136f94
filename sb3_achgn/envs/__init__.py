"""The seven control systems of the AC-HGN paper as Gymnasium environments simulated with MuJoCo, and the
observation layouts (:func:`declare_layout`) that give other MuJoCo envs the same coordinates.

Importing this package registers ``sb3_achgn/Pendulum-v0``, ``sb3_achgn/Reacher-v0``, ``sb3_achgn/CartPole-v0``,
``sb3_achgn/Cart2Pole-v0``, ``sb3_achgn/Acrobot-v0``, ``sb3_achgn/Cart3Pole-v0`` and ``sb3_achgn/Acro3Bot-v0``.
"""

from sb3_achgn.envs.control_env import ASSETS, ControlSystemEnv, make
from sb3_achgn.envs.layouts import BUILTIN_LAYOUTS, VELOCITY_WIDENING, TaskLayout, declare_layout, find_layout
from sb3_achgn.envs.mujoco_model import NonSmoothMechanicsError
from sb3_achgn.envs.registration import parse_systems, register_systems, resolve_env_id
from sb3_achgn.envs.rewards import swing_up_reward, tolerance
from sb3_achgn.envs.systems import SYSTEMS, ObsEntry, PhysicsSpec, UnknownEnvironmentError, get_physics_spec

register_systems()

__all__ = [
    "ASSETS",
    "BUILTIN_LAYOUTS",
    "SYSTEMS",
    "VELOCITY_WIDENING",
    "ControlSystemEnv",
    "NonSmoothMechanicsError",
    "ObsEntry",
    "PhysicsSpec",
    "TaskLayout",
    "UnknownEnvironmentError",
    "declare_layout",
    "find_layout",
    "get_physics_spec",
    "make",
    "parse_systems",
    "register_systems",
    "resolve_env_id",
    "swing_up_reward",
    "tolerance",
]

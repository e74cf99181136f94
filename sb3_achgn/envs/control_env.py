"""One Gymnasium environment class for the seven systems, built on Gymnasium's MuJoCo base class."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco import MujocoEnv
from gymnasium.utils import EzPickle

from sb3_achgn.envs.registration import resolve_env_id
from sb3_achgn.envs.systems import PhysicsSpec, get_physics_spec

ASSETS = Path(__file__).parent / "assets"

# Headless machines (CI, servers) have no display for GLFW; Mesa's EGL renders offscreen on the CPU.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"


def _camera_config(spec: PhysicsSpec) -> dict[str, Any]:
    """A side view (looking along +y) that frames the whole chain, whichever way it points.

    MuJoCo's default 45 degree field of view shows a half height of 0.41 * distance.
    """
    reach = float(len(spec.link_coordinates))
    return {
        "azimuth": 90.0,
        "elevation": 0.0,
        "distance": 2.5 * (reach + 0.3),
        "lookat": np.array([0.0, 0.0, 0.0]),
    }


class ControlSystemEnv(MujocoEnv, EzPickle):
    """A swing-up task on one of the seven systems of the AC-HGN paper (``docs/environments.md``).

    Every system starts hanging down at rest and is rewarded, in [0, 1] per step, for standing
    upright and still (and, with a cart, centred). Episodes never terminate; registered through
    :mod:`sb3_achgn.envs` they truncate after 1000 steps (Gymnasium's ``TimeLimit``).

    Actions live in [-1, 1]^act_dim (clipped), and are applied as generalized forces of
    ``action_scale`` on the actuated coordinates by MuJoCo motors. One RK4 step of MuJoCo per env step.

    :param system: short name or Gymnasium id of the system, e.g. ``"cartpole"``.
    :param render_mode: ``None``, ``"rgb_array"``, ``"depth_array"`` or ``"human"``.
    :param width: rendered image width in pixels.
    :param height: rendered image height in pixels.
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"]}

    def __init__(self, system: str, render_mode: str | None = None, width: int = 480, height: int = 360) -> None:
        EzPickle.__init__(self, system, render_mode, width, height)
        self.physics_spec = get_physics_spec(system)
        spec = self.physics_spec
        # MujocoEnv checks render_fps against its dt, so the metadata is per instance.
        self.metadata = {**type(self).metadata, "render_fps": round(1.0 / spec.dt)}
        observation_space = spaces.Box(-np.inf, np.inf, shape=(spec.obs_dim,), dtype=np.float64)
        MujocoEnv.__init__(
            self,
            str(ASSETS / spec.xml),
            frame_skip=1,
            observation_space=observation_space,
            render_mode=render_mode,
            width=width,
            height=height,
            default_camera_config=_camera_config(spec),
        )
        self._check_model()
        self._obs = self._get_obs()

    def _check_model(self) -> None:
        """The MJCF file and the physics spec must describe the same system."""
        spec, model = self.physics_spec, self.model
        if not np.isclose(model.opt.timestep, spec.dt) or model.nq != spec.n or model.nu != spec.act_dim:
            raise RuntimeError(f"{spec.xml} does not match the physics spec of {spec.name}")
        gears = tuple(float(g) for g in model.actuator_gear[:, 0])
        joints = tuple(int(model.jnt_dofadr[j]) for j in model.actuator_trnid[:, 0])
        if gears != spec.action_scale or joints != spec.actuated:
            raise RuntimeError(f"{spec.xml}: actuators {joints} x {gears} differ from the spec")
        names = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt))
        if names != spec.coordinate_names:
            raise RuntimeError(f"{spec.xml}: joints {names} differ from the spec's coordinates {spec.coordinate_names}")

    def _get_obs(self) -> np.ndarray:
        return self.physics_spec.generalized_to_obs(self.data.qpos.copy(), self.data.qvel.copy())

    def _validate_action(self, action: Any) -> np.ndarray:
        spec = self.physics_spec
        array = np.asarray(action, dtype=np.float64)
        if array.shape != (spec.act_dim,):
            raise ValueError(
                f"{spec.env_id} takes actions of shape ({spec.act_dim},), got shape {array.shape}; "
                f"pass one action per step, e.g. env.action_space.sample()."
            )
        if not np.all(np.isfinite(array)):
            raise ValueError(
                f"{spec.env_id} got a non-finite action {array.tolist()}; the simulation was not stepped. "
                "Check the policy's outputs for NaN or inf."
            )
        return np.clip(array, -1.0, 1.0)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        ctrl = self._validate_action(action)
        obs = self._obs
        self.data.ctrl[:] = ctrl
        mujoco.mj_step(self.model, self.data)
        next_obs = self._get_obs()
        reward = float(self.physics_spec.reward(obs, ctrl, next_obs))
        self._obs = next_obs
        if self.render_mode == "human":
            self.render()
        # Swing-up tasks never terminate; the TimeLimit wrapper truncates.
        return next_obs.copy(), reward, False, False, {}

    def reset_model(self) -> np.ndarray:
        spec = self.physics_spec
        noise = self.np_random.standard_normal(spec.n)
        qpos = np.asarray(spec.init_qpos) + spec.init_noise * noise
        self.set_state(qpos, np.zeros(spec.n))
        self._obs = self._get_obs()
        return self._obs.copy()

    def energy(self) -> tuple[float, float]:
        """Potential and kinetic energy of the current state, computed by MuJoCo."""
        mujoco.mj_forward(self.model, self.data)
        mujoco.mj_energyPos(self.model, self.data)
        mujoco.mj_energyVel(self.model, self.data)
        return float(self.data.energy[0]), float(self.data.energy[1])


def make(name: str, **kwargs: Any) -> gym.Env:
    """``gymnasium.make`` that also takes the seven systems' short names (``"pendulum"``) and lists valid names."""
    return gym.make(resolve_env_id(name), **kwargs)

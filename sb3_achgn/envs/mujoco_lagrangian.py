"""The true mass matrix M(q) and potential V(q) of a MuJoCo model's hinge-and-slide chain, in torch.

For tests and oracles: an LNN given these (``mass_matrix=``, ``potential=``) has nothing left to learn about the
conservative mechanics. They are MuJoCo's own forward kinematics, written in differentiable torch:
each body's frame is its parent's moved by ``body_pos`` and ``body_quat``, then by its joints (a slide translates
along its axis by ``qpos - qpos0``, a hinge turns about its axis through its anchor); the body's centre of mass
is ``body_ipos`` in it and its inertia ``body_inertia`` in the frame ``body_iquat``. Then

    M(q) = sum_b m_b J_b' J_b + W_b' I_b W_b + diag(armature)
    V(q) = -sum_b m_b g . c_b(q) + sum_k s_k / 2 (q_k - q_k^s)^2

with J_b the Jacobian of the body's centre c_b and W_b that of its angular velocity (from dR R'), s the joints'
stiffness and q^s their ``qpos_spring``. Joints outside the chosen coordinates are held at ``qpos0``.
``tests/test_mujoco_layouts.py`` checks M against ``mujoco.mj_fullM`` and V against MuJoCo's potential energy.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import mujoco
import numpy as np
import torch as th
from torch.func import jacfwd, vmap

from sb3_achgn.envs.layouts import find_layout


def _quaternion_matrix(quat: np.ndarray) -> np.ndarray:
    matrix = np.empty(9)
    mujoco.mju_quat2Mat(matrix, np.asarray(quat, dtype=np.float64))
    return matrix.reshape(3, 3)


def _axis_rotation(axis: th.Tensor, angle: th.Tensor) -> th.Tensor:
    """Rodrigues: the rotation ``(3, 3)`` by ``angle`` (a scalar) about the unit ``axis`` (3,)."""
    zero = axis[0] * 0.0
    skew = th.stack(
        [th.stack([zero, -axis[2], axis[1]]), th.stack([axis[2], zero, -axis[0]]), th.stack([-axis[1], axis[0], zero])]
    )
    return th.eye(3, dtype=axis.dtype) + th.sin(angle) * skew + (1.0 - th.cos(angle)) * (skew @ skew)


class MujocoLagrangian:
    """M(q) ``(..., n) -> (..., n, n)`` and V(q) ``(..., n) -> (...)`` of ``model`` in the coordinates ``qpos_index``.

    :param model: the MuJoCo model (hinge and slide joints).
    :param qpos_index: the coordinates' indices in ``qpos`` (a layout's ``mechanics.qpos_index``); their dofs are the
        joints' own.
    """

    def __init__(self, model: mujoco.MjModel, qpos_index: Sequence[int]) -> None:
        self.n = len(qpos_index)
        f64 = th.float64
        joint_of_qpos = {int(model.jnt_qposadr[j]): j for j in range(model.njnt)}
        self._joints = [joint_of_qpos[int(i)] for i in qpos_index]
        self._coordinate = {joint: k for k, joint in enumerate(self._joints)}
        self._model = model
        self._body_pos = th.as_tensor(model.body_pos, dtype=f64)
        self._body_rot = th.as_tensor(np.stack([_quaternion_matrix(q) for q in model.body_quat]), dtype=f64)
        self._inertial_rot = th.as_tensor(np.stack([_quaternion_matrix(q) for q in model.body_iquat]), dtype=f64)
        self._ipos = th.as_tensor(model.body_ipos, dtype=f64)
        self._inertia = th.as_tensor(model.body_inertia, dtype=f64)
        self._mass = th.as_tensor(model.body_mass, dtype=f64)
        self._gravity = th.as_tensor(model.opt.gravity, dtype=f64)
        dofs = [int(model.jnt_dofadr[j]) for j in self._joints]
        self._armature = th.as_tensor(model.dof_armature[dofs], dtype=f64)
        self._stiffness = th.as_tensor(model.jnt_stiffness[self._joints], dtype=f64)
        self._spring = th.as_tensor(model.qpos_spring[list(qpos_index)], dtype=f64)
        self._qpos0 = model.qpos0.copy()

    @classmethod
    def of_task(cls, env_id: str) -> MujocoLagrangian:
        """The true Lagrangian of a task with an observation layout (:func:`sb3_achgn.envs.find_layout`), in its
        coordinates: ``make_world_model("lnn", system=env_id, mass_matrix=L.mass_matrix, potential=L.potential)`` is
        an LNN that knows the task's mechanics (an oracle)."""
        layout = find_layout(env_id)
        if layout is None:
            raise ValueError(f"{env_id} has no observation layout; declare one with sb3_achgn.envs.declare_layout")
        env = gym.make(env_id)
        try:
            return cls(env.unwrapped.model, layout.mechanics.qpos_index)
        finally:
            env.close()

    def _bodies(self, q: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Centres of mass ``(nbody, 3)`` and inertial frames ``(nbody, 3, 3)`` in the world at one ``q (n,)``."""
        model = self._model
        positions, rotations = [th.zeros(3, dtype=q.dtype)], [th.eye(3, dtype=q.dtype)]
        centres, frames = [th.zeros(3, dtype=q.dtype)], [th.eye(3, dtype=q.dtype)]
        for body in range(1, model.nbody):
            parent = int(model.body_parentid[body])
            rotation = rotations[parent] @ self._body_rot[body].to(q.dtype)
            position = positions[parent] + rotations[parent] @ self._body_pos[body].to(q.dtype)
            for joint in range(int(model.body_jntadr[body]), int(model.body_jntadr[body] + model.body_jntnum[body])):
                k = self._coordinate.get(joint)
                offset = q[k] - float(self._qpos0[model.jnt_qposadr[joint]]) if k is not None else None
                if offset is None:
                    continue  # held at qpos0: no displacement
                axis = th.as_tensor(model.jnt_axis[joint], dtype=q.dtype)
                if int(model.jnt_type[joint]) == int(mujoco.mjtJoint.mjJNT_SLIDE):
                    position = position + rotation @ axis * offset
                else:
                    anchor_local = th.as_tensor(model.jnt_pos[joint], dtype=q.dtype)
                    anchor = position + rotation @ anchor_local
                    rotation = rotation @ _axis_rotation(axis, offset)
                    position = anchor - rotation @ anchor_local
            positions.append(position)
            rotations.append(rotation)
            centres.append(position + rotation @ self._ipos[body].to(q.dtype))
            frames.append(rotation @ self._inertial_rot[body].to(q.dtype))
        return th.stack(centres), th.stack(frames)

    def _mass_matrix_one(self, q: th.Tensor) -> th.Tensor:
        centres_jacobian, frames_jacobian = jacfwd(self._bodies)(q)  # (nbody, 3, n), (nbody, 3, 3, n)
        _, frames = self._bodies(q)
        # angular velocity of body b along coordinate k: the axial vector of dR_k R'
        spin = th.einsum("bijk,blj->bkil", frames_jacobian, frames)  # (nbody, n, 3, 3)
        omega = th.stack([spin[..., 2, 1], spin[..., 0, 2], spin[..., 1, 0]], -1)  # (nbody, n, 3)
        mass, inertia = self._mass.to(q.dtype), self._inertia.to(q.dtype)
        # I_world = R diag(I) R' in the body's inertial frame R
        inertia_world = frames @ (inertia[:, :, None] * frames.transpose(-1, -2))  # (nbody, 3, 3)
        translational = th.einsum("b,bik,bil->kl", mass, centres_jacobian, centres_jacobian)
        rotational = th.einsum("bki,bij,blj->kl", omega, inertia_world, omega)
        return translational + rotational + th.diag(self._armature.to(q.dtype))

    def _potential_one(self, q: th.Tensor) -> th.Tensor:
        centres, _ = self._bodies(q)
        gravity = -(self._mass.to(q.dtype)[:, None] * centres * self._gravity.to(q.dtype)).sum()
        return gravity + 0.5 * (self._stiffness.to(q.dtype) * (q - self._spring.to(q.dtype)) ** 2).sum()

    def mass_matrix(self, q: th.Tensor) -> th.Tensor:
        """M(q): ``(..., n) -> (..., n, n)``."""
        flat = q.reshape(-1, self.n)
        return vmap(self._mass_matrix_one)(flat).reshape(*q.shape[:-1], self.n, self.n)

    def potential(self, q: th.Tensor) -> th.Tensor:
        """V(q): ``(..., n) -> (...)``, gravity's (zero at every centre of mass at the world's origin) and springs'."""
        flat = q.reshape(-1, self.n)
        return vmap(self._potential_one)(flat).reshape(q.shape[:-1])

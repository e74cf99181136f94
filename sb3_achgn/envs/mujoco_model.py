"""What a physics model needs to know about a MuJoCo env, read from its ``mujoco.MjModel``.

A :class:`~sb3_achgn.envs.systems.PhysicsSpec`'s mechanics (the kind of each generalized coordinate, which one each
action pushes and how hard, the joints' damping, gravity, the time step) are fields of the simulator's model:
``jnt_type``, ``actuator_trnid``, ``actuator_gear`` and ``actuator_ctrlrange``, ``dof_damping``, ``opt.gravity`` and
``opt.timestep`` (times the env's ``frame_skip``). :func:`read_mechanics` reads them for the joints a layout names, and
:func:`check_smooth_mechanics` refuses the models whose motion the Lagrangian and Hamiltonian world models cannot
describe: free or ball joints, contacts between bodies, equality constraints.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import mujoco
import numpy as np

from sb3_achgn.envs.systems import CoordinateKind

MODELS_WITHOUT_COORDINATES = ("achgn", "achgn_paper", "hgn", "dnn", "dnn_residual")
"""World models that learn from the observations alone and so run on any env, named in the errors below
(``tests/test_mujoco_layouts.py`` checks that each is registered and needs no spec)."""

_JOINT_KINDS: dict[int, CoordinateKind] = {
    int(mujoco.mjtJoint.mjJNT_SLIDE): "slide",
    int(mujoco.mjtJoint.mjJNT_HINGE): "hinge",
}
_GRAVITY_TOLERANCE = 1e-9  # N or N m: a generalized gravity force below this at every sampled pose counts as none


class NonSmoothMechanicsError(ValueError):
    """A MuJoCo model whose motion is not smooth, contact-free motion in generalized coordinates."""


class Mechanics(NamedTuple):
    """The mechanics of the coordinates a layout names, in MuJoCo's ``qpos`` order."""

    joints: tuple[str, ...]
    """The joints' names."""
    coordinates: tuple[CoordinateKind, ...]
    qpos_index: tuple[int, ...]
    """Each coordinate's index in ``data.qpos``."""
    dof_index: tuple[int, ...]
    """Each coordinate's index in ``data.qvel``."""
    ranges: tuple[tuple[float, float] | None, ...]
    """``jnt_range`` of the limited joints, None for the unlimited ones."""
    actuated: tuple[int, ...]
    action_scale: tuple[float, ...]
    damping: tuple[float, ...]
    gravity: float
    dt: float


def _problem_list(problems: list[str]) -> str:
    return "; ".join(problems)


def check_smooth_mechanics(model: mujoco.MjModel, what: str) -> None:
    """Raise :class:`NonSmoothMechanicsError` for free or ball joints, possible contacts between bodies, or equality
    constraints in ``model`` (``what`` names it in the message)."""
    problems = []
    free_or_ball = [
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint {j}"
        for j in range(model.njnt)
        if int(model.jnt_type[j]) in (int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL))
    ]
    if free_or_ball:
        problems.append(f"free or ball joints {free_or_ball} (rotations in 3D, not angles)")
    flags = int(model.opt.disableflags)
    constraints_off = bool(flags & int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT))
    if not constraints_off and not flags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT):
        pairs = contact_pairs(model)
        if pairs:
            shown = ", ".join(f"{a}/{b}" for a, b in pairs[:4]) + (" ..." if len(pairs) > 4 else "")
            problems.append(f"enabled contacts between bodies ({len(pairs)} geom pairs can touch: {shown})")
    if model.neq and not constraints_off and not flags & int(mujoco.mjtDisableBit.mjDSBL_EQUALITY):
        problems.append(f"{model.neq} equality constraints")
    if problems:
        raise NonSmoothMechanicsError(
            f"{what} has {_problem_list(problems)}. The Lagrangian and Hamiltonian world models (lnn, achgn_coords, "
            "achgn_mech) assume smooth, contact-free mechanics in generalized coordinates (hinge and slide joints); "
            f"models that learn from the observations alone still apply: world_model= one of "
            f"{', '.join(MODELS_WITHOUT_COORDINATES)}. To use the physics models, disable the contacts in the MJCF "
            '(<option><flag contact="disable"/></option>, or contype/conaffinity 0) where the task allows.'
        )


def contact_pairs(model: mujoco.MjModel) -> list[tuple[str, str]]:
    """Geom pairs (by name) MuJoCo's collision filter lets touch: explicit ``<pair>``s, and geoms of different
    bodies whose ``contype`` and ``conaffinity`` bits meet, not both fixed to the world, not welded together, not
    parent and child (unless the model switches that filter off)."""
    name = lambda g: mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom {g}"  # noqa: E731
    pairs = [(name(model.pair_geom1[i]), name(model.pair_geom2[i])) for i in range(model.npair)]
    filter_parent = not int(model.opt.disableflags) & int(mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    weld = model.body_weldid
    for g1 in range(model.ngeom):
        for g2 in range(g1 + 1, model.ngeom):
            b1, b2 = model.geom_bodyid[g1], model.geom_bodyid[g2]
            if weld[b1] == weld[b2]:  # the same rigid body, or both fixed to the world
                continue
            if not (
                model.geom_contype[g1] & model.geom_conaffinity[g2]
                or model.geom_contype[g2] & model.geom_conaffinity[g1]
            ):
                continue
            parent1, parent2 = weld[model.body_parentid[weld[b1]]], weld[model.body_parentid[weld[b2]]]
            if filter_parent and ((parent1 == weld[b2] and weld[b2] != 0) or (parent2 == weld[b1] and weld[b1] != 0)):
                continue
            pairs.append((name(g1), name(g2)))
    return pairs


def joint_id(model: mujoco.MjModel, joint: str, what: str) -> int:
    index = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
    if index < 0:
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)]
        raise ValueError(f"{what} has no joint {joint!r}; its joints: {names}")
    return index


def _actuation(model: mujoco.MjModel, joints: Sequence[int], what: str) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """Per actuator, the coordinate it pushes and its force at control +-1 of SAC's scaled action: a motor's
    ``gear x gain x half the control range`` (the action space is the control range, mapped onto [-1, 1])."""
    actuated, scale = [], []
    for a in range(model.nu):
        label = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"actuator {a}"
        motor = (
            int(model.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT)
            and int(model.actuator_dyntype[a]) == int(mujoco.mjtDyn.mjDYN_NONE)
            and int(model.actuator_gaintype[a]) == int(mujoco.mjtGain.mjGAIN_FIXED)
            and int(model.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_NONE)
        )
        if not motor:
            raise ValueError(
                f"{what}: {label} is not a motor on a joint (a fixed-gain force without dynamics or bias); the "
                "physics models apply the action as a known generalized force and need motors"
            )
        low, high = model.actuator_ctrlrange[a]
        if not model.actuator_ctrllimited[a] or not np.isclose(low, -high) or high <= 0:
            raise ValueError(
                f"{what}: {label} has control range {[float(low), float(high)]}; the action's force is read as gear x "
                "half the range, which needs a limited range symmetric about 0"
            )
        joint = int(model.actuator_trnid[a, 0])
        if joint not in joints:
            joint_name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
            raise ValueError(f"{what}: {label} drives joint {joint_name!r}, which the layout does not name")
        coordinate = list(joints).index(joint)
        if coordinate in actuated:
            raise ValueError(f"{what}: two actuators drive joint {joint}; one actuator per joint is supported")
        actuated.append(coordinate)
        scale.append(float(model.actuator_gear[a, 0] * model.actuator_gainprm[a, 0] * high))
    return tuple(actuated), tuple(scale)


def working_gravity(model: mujoco.MjModel, dofs: Sequence[int], n_poses: int = 8) -> float:
    """``|opt.gravity|`` where gravity pushes the coordinates ``dofs``, else 0 (a reacher turning in a horizontal
    plane): read off MuJoCo's bias force at rest, ``qfrc_bias`` with ``qvel = 0``, at ``n_poses`` poses."""
    magnitude = float(np.linalg.norm(model.opt.gravity))
    if magnitude == 0:
        return 0.0
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for _ in range(n_poses):
        data.qpos[:] = model.qpos0 + rng.uniform(-np.pi, np.pi, model.nq)  # hinges and slides only (checked)
        data.qvel[:] = 0.0
        mujoco.mj_forward(model, data)
        # qfrc_bias holds the gravity and Coriolis forces (springs and damping are passive forces): at rest, gravity
        if np.max(np.abs(data.qfrc_bias[list(dofs)])) > _GRAVITY_TOLERANCE:
            return magnitude
    return 0.0


def read_mechanics(model: mujoco.MjModel, joints: Sequence[str], frame_skip: int, what: str) -> Mechanics:
    """The :class:`Mechanics` of the hinge and slide ``joints`` of ``model``, in ``qpos`` order, with
    ``dt = frame_skip x opt.timestep``; :func:`check_smooth_mechanics` first."""
    check_smooth_mechanics(model, what)
    if frame_skip < 1:
        raise ValueError(f"frame_skip must be a positive integer, got {frame_skip}")
    ids = sorted({joint_id(model, joint, what) for joint in joints}, key=lambda j: model.jnt_qposadr[j])
    if len(ids) != len(joints):
        raise ValueError(f"{what}: the layout names a joint twice: {list(joints)}")
    kinds = tuple(_JOINT_KINDS[int(model.jnt_type[j])] for j in ids)  # free and ball joints were refused above
    dofs = tuple(int(model.jnt_dofadr[j]) for j in ids)
    actuated, action_scale = _actuation(model, ids, what)
    ranges = tuple(tuple(float(x) for x in model.jnt_range[j]) if model.jnt_limited[j] else None for j in ids)
    return Mechanics(
        joints=tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in ids),
        coordinates=kinds,
        qpos_index=tuple(int(model.jnt_qposadr[j]) for j in ids),
        dof_index=dofs,
        ranges=ranges,  # type: ignore[arg-type]
        actuated=actuated,
        action_scale=action_scale,
        damping=tuple(float(model.dof_damping[d]) for d in dofs),
        gravity=working_gravity(model, dofs),
        dt=float(model.opt.timestep * frame_skip),
    )

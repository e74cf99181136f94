"""Features of generalized coordinates that networks read: trig(q), the observation's position entries.

An angle enters a network as (cos q, sin q), so that the network is periodic in it; a slide (the cart) as itself.
Both the LNN and the coordinate AC-HGN need trig(q)'s Jacobian for their equations of motion, and it is exact and
cheap: d cos q / dq = -sin q, d sin q / dq = cos q and dx / dx = 1 are linear in trig(q), so
d trig_j / dq_k = sum_l rotation[k, j, l] trig_l + shift[k, j] with 0 / +-1 entries in any dtype.
"""

from __future__ import annotations

import torch as th
from torch import nn

from sb3_achgn.envs.systems import PhysicsSpec
from sb3_achgn.world_models.hamiltonian import ACTIVATIONS


def check_coordinate_model(
    name: str,
    obs_dim: int,
    act_dim: int,
    physics_spec: PhysicsSpec | None,
    n_encoder_frames: int,
    activation: str,
    substeps: int,
) -> PhysicsSpec:
    """The checks every model in generalized coordinates makes (the LNN, ``achgn_coords``); returns the spec.

    It needs the system's spec with these sizes, reads (q, q_dot) off one observation, differentiates its networks
    twice (a smooth activation) and takes a positive number of integrator steps per env step.
    """
    if physics_spec is None or (obs_dim, act_dim) != (physics_spec.obs_dim, physics_spec.act_dim):
        raise ValueError(f"{name} needs the PhysicsSpec of a system with obs_dim {obs_dim} and act_dim {act_dim}")
    if n_encoder_frames != 1:
        raise ValueError(
            f"{name} reads (q, q_dot) off one observation; n_encoder_frames must be 1, not {n_encoder_frames}"
        )
    if activation not in ACTIVATIONS:
        raise ValueError(f"Unknown activation {activation!r}; {name} needs a smooth one: {', '.join(ACTIVATIONS)}")
    if substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps}")
    return physics_spec


class ConfigurationFeatures(nn.Module):
    """trig(q) ``(..., n) -> (..., P)`` (P = ``spec.n_positions``) and its Jacobian, for one system's layout.

    :param spec: the system's :class:`PhysicsSpec` (its observation layout says which entry is which).
    """

    def __init__(self, spec: PhysicsSpec) -> None:
        super().__init__()
        self.spec = spec
        n, dim = spec.n, spec.n_positions
        rotation, shift = th.zeros(n, dim, dim), th.zeros(n, dim)
        for j, entry in enumerate(spec.observation_layout[:dim]):
            if entry.kind == "position":
                shift[entry.coordinate, j] = 1.0
            else:
                partner = spec.obs_index("sin" if entry.kind == "cos" else "cos", entry.coordinate)
                rotation[entry.coordinate, j, partner] = -1.0 if entry.kind == "cos" else 1.0
        # Not part of the state dict: a function of the layout, rebuilt with the model.
        self.register_buffer("rotation", rotation, persistent=False)
        self.register_buffer("shift", shift, persistent=False)

    @property
    def dim(self) -> int:
        """P, the number of features."""
        return self.spec.n_positions

    def forward(self, q: th.Tensor) -> th.Tensor:
        """trig(q): ``(..., n) -> (..., P)``, the position entries of the observation at q."""
        return self.spec.generalized_to_obs(q, q)[..., : self.dim]

    def jacobian(self, features: th.Tensor) -> th.Tensor:
        """d trig_j / d q_k ``(..., n, P)`` at the features ``(..., P)`` (not at q: it is linear in them)."""
        # (n, P, P) x (..., P) -> (..., n, P)
        return th.einsum("kjl,...l->...kj", self.rotation.to(features.dtype), features) + self.shift.to(features.dtype)

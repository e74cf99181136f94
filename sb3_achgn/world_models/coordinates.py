"""Features of generalized coordinates that networks read (trig(q)), and the observation entries beyond them.

An angle enters a network as (cos q, sin q), so that the network is periodic in it; a slide (the cart) as itself.
Both the LNN and the coordinate AC-HGN need trig(q)'s Jacobian for their equations of motion, and it is exact and
cheap: d cos q / dq = -sin q, d sin q / dq = cos q and dx / dx = 1 are linear in trig(q), so
d trig_j / dq_k = sum_l rotation[k, j, l] trig_l + shift[k, j] with 0 / +-1 entries in any dtype. A Gymnasium task's
observation may hold entries the mechanics does not evolve (a target); :class:`ExogenousEntries` carries or predicts
them.
"""

from __future__ import annotations

import torch as th
from torch import nn

from sb3_achgn.envs.systems import PhysicsSpec
from sb3_achgn.world_models.hamiltonian import ACTIVATIONS
from sb3_achgn.world_models.networks import mlp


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
    """trig(q) ``(..., n) -> (..., P)`` (P = ``spec.n_features``) and its Jacobian, in the spec's canonical order.

    The features are x raw for a slide and (cos, sin) for a hinge (:attr:`PhysicsSpec.canonical_layout`), however
    the observation shows them (a raw angle, sines before cosines): on the seven systems, the observation's own
    position entries.

    :param spec: the system's :class:`PhysicsSpec`.
    """

    def __init__(self, spec: PhysicsSpec) -> None:
        super().__init__()
        self.spec = spec
        n, dim = spec.n, spec.n_features
        self.layout = spec.canonical_layout[:dim]
        rotation, shift = th.zeros(n, dim, dim), th.zeros(n, dim)
        partners = {(entry.kind, entry.coordinate): j for j, entry in enumerate(self.layout)}
        for j, entry in enumerate(self.layout):
            if entry.kind == "position":
                shift[entry.coordinate, j] = 1.0
            else:
                partner = partners["sin" if entry.kind == "cos" else "cos", entry.coordinate]
                rotation[entry.coordinate, j, partner] = -1.0 if entry.kind == "cos" else 1.0
        # Not part of the state dict: a function of the layout, rebuilt with the model.
        self.register_buffer("rotation", rotation, persistent=False)
        self.register_buffer("shift", shift, persistent=False)

    @property
    def dim(self) -> int:
        """P, the number of features."""
        return self.spec.n_features

    def forward(self, q: th.Tensor) -> th.Tensor:
        """trig(q): ``(..., n) -> (..., P)``."""
        columns = []
        for entry in self.layout:
            value = q[..., entry.coordinate]
            columns.append(
                value if entry.kind == "position" else (th.cos(value) if entry.kind == "cos" else th.sin(value))
            )
        return th.stack(columns, -1)

    def jacobian(self, features: th.Tensor) -> th.Tensor:
        """d trig_j / d q_k ``(..., n, P)`` at the features ``(..., P)`` (not at q: it is linear in them)."""
        # (n, P, P) x (..., P) -> (..., n, P)
        return th.einsum("kjl,...l->...kj", self.rotation.to(features.dtype), features) + self.shift.to(features.dtype)


class ExogenousEntries(nn.Module):
    """The observation entries a layout calls exogenous (:data:`~sb3_achgn.envs.systems.EXOGENOUS_KINDS`), for the
    models in generalized coordinates.

    ``"carried"`` entries ride at the end of the latent state, unchanged by a step: read exactly, decoded exactly.
    ``"predicted"`` entries are decoded from the state by a small MLP on (trig(q), q_dot, the carried entries), in
    normalized units, trained with the model's loss like everything else. On the seven systems there are none and
    this module holds nothing.

    :param spec: the system's :class:`PhysicsSpec`.
    :param hidden_sizes: widths of the predicted entries' head.
    """

    def __init__(self, spec: PhysicsSpec, hidden_sizes: tuple[int, ...] = (64, 64)) -> None:
        super().__init__()
        self.spec = spec
        self.n_carried, n_predicted = len(spec.carried_indices), len(spec.predicted_indices)
        in_dim = spec.n_features + spec.n + self.n_carried
        self.head = mlp(in_dim, n_predicted, tuple(hidden_sizes), "silu") if n_predicted else None
        # Where each exogenous entry comes from, in observation order: +i a carried entry i, -(i + 1) a predicted one
        order, carried, predicted = [], 0, 0
        for index in spec.exogenous_indices:
            if index in spec.carried_indices:
                order.append(carried)
                carried += 1
            else:
                order.append(-(predicted + 1))
                predicted += 1
        self.order = tuple(order)

    def carried(self, obs: th.Tensor) -> th.Tensor:
        """The carried entries ``(B, n_carried)`` of observations ``(B, obs_dim)``."""
        return obs[..., list(self.spec.carried_indices)]

    def decode(
        self, features: th.Tensor, q_dot: th.Tensor, carried: th.Tensor, mean: th.Tensor, std: th.Tensor
    ) -> th.Tensor | None:
        """The exogenous entries ``(B, n_exogenous)`` in observation order (None if there are none), in raw units.

        :param features: trig(q) ``(B, P)``; ``q_dot (B, n)``; ``carried (B, n_carried)``.
        :param mean: the model's observation mean ``(obs_dim,)``, and ``std`` its scale: the head works in
            normalized units.
        """
        if not self.order:
            return None
        predicted = None
        if self.head is not None:
            velocity, kept = list(self.spec.velocity_indices), list(self.spec.carried_indices)
            inputs = [features, (q_dot - mean[velocity]) / std[velocity], (carried - mean[kept]) / std[kept]]
            out = list(self.spec.predicted_indices)
            predicted = self.head(th.cat(inputs, -1)) * std[out] + mean[out]  # (B, n_predicted), raw units
        columns = [carried[..., i] if i >= 0 else predicted[..., -i - 1] for i in self.order]
        return th.stack(columns, -1)

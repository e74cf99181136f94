"""DNN: the uninformed baseline, an MLP from (x_t, a_t) to x_{t+1} (Ramesh & Ravindran; docs/achgn.md, "Baselines")."""

from __future__ import annotations

import torch as th

from sb3_achgn.envs.systems import PhysicsSpec
from sb3_achgn.world_models.base import WorldModel
from sb3_achgn.world_models.networks import mlp
from sb3_achgn.world_models.registry import register_world_model


class MLPDynamics(WorldModel):
    """x_{t+1} = f(x_t, a_t) in normalized units: the reference's 64-64 ReLU MLP (Ramesh & Ravindran).

    ``dnn`` predicts the next observation directly, as the paper's baseline does; ``dnn_residual`` predicts
    x_{t+1} = x_t + f(x_t, a_t), the "fair improvement" docs/achgn.md allows. Both are trained like every model
    here, open loop over the window with backpropagation through time, with an L1 loss in normalized units
    (the reference trained one step ahead with L1).

    :param hidden_sizes: widths of the MLP (the reference's 64-64 by default).
    :param activation: activation between layers (the reference's ReLU).
    :param residual: predict the change of the observation (True) or the next observation itself (False).
    """

    name = "dnn"

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        dt: float,
        physics_spec: PhysicsSpec | None = None,
        hidden_sizes: tuple[int, ...] = (64, 64),
        activation: str = "relu",
        residual: bool = False,
    ) -> None:
        super().__init__(obs_dim, act_dim, dt, physics_spec)
        self._record_config(hidden_sizes=hidden_sizes, activation=activation, residual=residual)
        self.residual = residual
        self.net = mlp(obs_dim + act_dim, obs_dim, tuple(hidden_sizes), activation)

    def encode(self, observations: th.Tensor) -> th.Tensor:
        # (B, k, obs_dim) -> (B, obs_dim): the latent state is the normalized last frame
        return self.normalize_obs(observations[:, -1])

    def step(self, latent: th.Tensor, action: th.Tensor) -> th.Tensor:
        out = self.net(th.cat([latent, self.normalize_act(action)], -1))
        return latent + out if self.residual else out

    def decode(self, latent: th.Tensor) -> th.Tensor:
        return self.denormalize_obs(latent)

    def loss_tensors(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        predicted = self.normalize_obs(self.rollout(observations[:, 0], actions))
        loss = (predicted - self.normalize_obs(observations)).abs().mean()
        return loss, {"loss": loss.detach(), "mae_normalized": loss.detach()}


register_world_model("dnn", MLPDynamics)
register_world_model("dnn_residual", MLPDynamics, residual=True)

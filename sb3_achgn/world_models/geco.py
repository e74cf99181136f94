"""GECO: constrained optimisation of a VAE-style objective (Rezende & Viola 2018, "Taming VAEs").

Minimise KL subject to constraints C_i <= 0 with one Lagrange multiplier lambda_i each:
    L = KL + sum_i lambda_i * C_hat_i,   C_hat_i = C_i + stopgrad(C_ma_i - C_i)
where C_ma_i = alpha * C_ma_i + (1 - alpha) * C_i is a moving average: the value is the average's, the gradient
the current batch's. After each training step lambda_i <- clamp(lambda_i * exp(nu * C_ma_i), lambda_min, lambda_max).
Multipliers and averages are buffers: saved with the model, restored, and never seen by the optimizer (so no
weight decay touches them). Values as in HGN's public code: alpha 0.99, nu 0.1, lambda_0 = 1, clamp [1e-10, 1e10].
"""

from __future__ import annotations

import torch as th
from torch import nn


class GECO(nn.Module):
    """One multiplier and one moving average per named constraint.

    :param names: constraint names, e.g. ``("reconstruction", "poisson")``.
    :param alpha: moving-average rate of the constraints.
    :param nu: multiplier rate.
    :param lambda_init: initial multipliers.
    :param lambda_min: lower clamp of the multipliers.
    :param lambda_max: upper clamp of the multipliers.
    """

    def __init__(
        self,
        names: tuple[str, ...],
        alpha: float = 0.99,
        nu: float = 0.1,
        lambda_init: float = 1.0,
        lambda_min: float = 1e-10,
        lambda_max: float = 1e10,
    ) -> None:
        super().__init__()
        if not names:
            raise ValueError("GECO needs at least one constraint")
        self.names = tuple(names)
        self.alpha, self.nu, self.lambda_min, self.lambda_max = alpha, nu, lambda_min, lambda_max
        self.register_buffer("multipliers", th.full((len(names),), float(lambda_init)))
        self.register_buffer("moving_averages", th.zeros(len(names)))
        self.register_buffer("initialized", th.zeros((), dtype=th.bool))

    def forward(
        self, objective: th.Tensor, constraints: dict[str, th.Tensor]
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """``(objective + sum_i lambda_i C_hat_i) / (1 + sum_i lambda_i)`` for scalar constraints ``{name: C_i}``.

        Dividing by ``1 + sum_i lambda_i`` keeps GECO's gradient direction and bounds its scale while the
        multipliers grow by orders of magnitude (a deviation from the paper, for Adam and gradient clipping).
        The loss uses the multipliers before this step's update; in training mode the state is then updated.
        Written without Python branches on tensor values, so that ``torch.func.vmap`` runs it over an ensemble's
        stacked GECO states; the metrics are detached tensors.
        """
        if set(constraints) != set(self.names):
            raise KeyError(f"GECO expects constraints {self.names}, got {tuple(constraints)}")
        values = th.stack([constraints[name] for name in self.names])
        current = values.detach()
        if self.training:
            with th.no_grad():
                # The first batch starts the average; later ones move it.
                moved = self.alpha * self.moving_averages + (1.0 - self.alpha) * current
                self.moving_averages.copy_(th.where(self.initialized, moved, current))
                self.initialized.copy_(th.ones_like(self.initialized))
        averaged = values + (self.moving_averages - current)  # value of the average, gradient of the batch
        multipliers = self.multipliers.clone()  # the update below is in place; autograd keeps these
        loss = (objective + (multipliers * averaged).sum()) / (1.0 + multipliers.sum())
        metrics = {}
        for i, name in enumerate(self.names):
            metrics[f"constraint_{name}"] = current[i]
            metrics[f"lambda_{name}"] = multipliers[i].detach()
        if self.training:
            with th.no_grad():
                # Out of place, then copied: vmap has a batching rule for clamp but not for the in-place clamp_.
                updated = (self.multipliers * th.exp(self.nu * self.moving_averages)).clamp(
                    self.lambda_min, self.lambda_max
                )
                self.multipliers.copy_(updated)
        return loss, metrics

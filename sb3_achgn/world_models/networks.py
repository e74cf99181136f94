"""Small building blocks shared by the world models."""

from __future__ import annotations

import torch as th
from torch import nn

ACTIVATION_MODULES: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "silu": nn.SiLU,
    "tanh": nn.Tanh,
    "softplus": nn.Softplus,
    "elu": nn.ELU,
}


def mlp(in_dim: int, out_dim: int, hidden_sizes: tuple[int, ...], activation: str = "silu") -> nn.Sequential:
    """Linear layers with ``activation`` between them and none after the last."""
    if activation not in ACTIVATION_MODULES:
        raise ValueError(f"Unknown activation {activation!r}; valid: {', '.join(ACTIVATION_MODULES)}")
    layers: list[nn.Module] = []
    size = in_dim
    for width in hidden_sizes:
        layers += [nn.Linear(size, width), ACTIVATION_MODULES[activation]()]
        size = width
    layers.append(nn.Linear(size, out_dim))
    return nn.Sequential(*layers)


def zero_force(action_net: nn.Module, pushed: th.Tensor, at_zero: th.Tensor) -> th.Tensor:
    """A(., a) - A(., 0): the action network at the inputs with the action (``pushed``) minus at the same inputs with
    the zero action (``at_zero``), both ``(B, in_dim)`` -> ``(B, n)``.

    Two passes of one shape, so that at a = 0 they are the same computation and the difference is exactly zero. One
    stacked pass (2, B, ...) is not: a CPU's matrix kernels may sum a row differently by its position in the batch
    (measured on an AMD EPYC: differences of 1e-17).
    """
    return action_net(pushed) - action_net(at_zero)


def affine_force(gain_net: nn.Module, inputs: th.Tensor, scaled_action: th.Tensor, n: int) -> th.Tensor:
    """G(inputs) a ``(B, n)``: the gain matrix ``(B, n, act_dim)`` from ``gain_net``'s ``(B, n * act_dim)`` output at
    ``inputs``, times the action ``(B, act_dim)`` scaled by its std (not centred: F is exactly zero at a = 0)."""
    gain = gain_net(inputs).unflatten(-1, (n, scaled_action.shape[-1]))
    return (gain @ scaled_action[..., None]).squeeze(-1)

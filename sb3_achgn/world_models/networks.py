"""Small building blocks shared by the world models."""

from __future__ import annotations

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

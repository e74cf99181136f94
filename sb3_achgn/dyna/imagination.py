"""Imagined transitions for Dyna: a buffer that grows in batches, learned heads, and a mixed sampler for SAC."""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

from sb3_achgn.world_models.networks import mlp


def extend_buffer(
    buffer: ReplayBuffer,
    observations: np.ndarray,
    next_observations: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    dones: np.ndarray,
) -> None:
    """Write a batch of transitions ``(N, ...)`` into a single-env ``ReplayBuffer`` at once, wrapping around."""
    n = len(observations)
    index = (buffer.pos + np.arange(n)) % buffer.buffer_size
    buffer.observations[index, 0] = observations
    buffer.next_observations[index, 0] = next_observations
    buffer.actions[index, 0] = actions
    buffer.rewards[index, 0] = rewards
    buffer.dones[index, 0] = dones
    buffer.full = buffer.full or buffer.pos + n >= buffer.buffer_size
    buffer.pos = int((buffer.pos + n) % buffer.buffer_size)


class MixedSampler:
    """What SAC's ``train()`` sees as its replay buffer: each batch mixes real and imagined transitions.

    ``real_ratio`` of every batch comes from the real buffer, the rest from the imagined one (all real while it is
    empty). The result is one :class:`ReplayBufferSamples`, so SAC's own update runs unchanged.
    """

    def __init__(self, real: ReplayBuffer, imagined: ReplayBuffer, real_ratio: float) -> None:
        self.real, self.imagined, self.real_ratio = real, imagined, real_ratio

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        if self.imagined.size() == 0 or self.real_ratio >= 1.0:
            return self.real.sample(batch_size, env=env)
        n_real = round(self.real_ratio * batch_size)
        parts = [self.imagined.sample(batch_size - n_real, env=env)]
        if n_real:
            parts.insert(0, self.real.sample(n_real, env=env))
        # (n_real, ...) + (n_imagined, ...) -> (batch_size, ...), field by field
        fields = [th.cat(tensors, 0) for tensors in zip(*(part[:5] for part in parts), strict=True)]
        return ReplayBufferSamples(*fields)


class RewardHead(nn.Module):
    """r(obs, action, next_obs), learned by regression where the environment offers no reward function."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: tuple[int, ...] = (128, 128)) -> None:
        super().__init__()
        self.net = mlp(2 * obs_dim + act_dim, 1, hidden_sizes, "silu")

    def forward(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return self.net(th.cat([obs, action, next_obs], -1)).squeeze(-1)


class TerminationHead(nn.Module):
    """P(terminated | next_obs) as a logit, learned where terminations occur and no function is given."""

    def __init__(self, obs_dim: int, hidden_sizes: tuple[int, ...] = (128, 128)) -> None:
        super().__init__()
        self.net = mlp(obs_dim, 1, hidden_sizes, "silu")

    def forward(self, next_obs: th.Tensor) -> th.Tensor:
        return self.net(next_obs).squeeze(-1)

"""Imagination for Dyna: a world model as an environment (:class:`ModelEnv`), and what SAC samples from.

:class:`ModelEnv` is mbrl-lib's split (Pineda et al., 2021, "MBRL-Lib", ``mbrl.models.ModelEnv``): a world model,
a reward function and a termination function, and ``rollout(observations, policy, horizon)`` branches short
imagined rollouts from real states (MBPO: Janner et al., 2019). It knows nothing of SAC: the policy is any function
of a batch of observations. :class:`MixedSampler` is what SAC's ``train()`` sees as its replay buffer: each batch
mixes real and imagined transitions. The learned reward and termination heads stand in where an environment
offers no closed form.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

from sb3_achgn.world_models import WorldModel, WorldModelEnsemble
from sb3_achgn.world_models.networks import mlp

REPLAY_CLIP_SIGMA = 10.0
"""``clip_sigma`` for branches from replay states when none is given (MBPO keeps every prediction; this drops only
the ones that left the real data by far, a diverged member's)."""

TransitionFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]
"""``(obs (B, o), action (B, a), next_obs (B, o)) -> (B,)``: a reward, or a termination (bool or 0/1)."""
Policy = Callable[[th.Tensor], th.Tensor]
"""``obs (B, o) -> action (B, a)``, the actions the world model takes."""


@dataclass
class ImaginedRollout:
    """The transitions of one :meth:`ModelEnv.rollout`, flattened over branches and steps, and its counts.

    A transition is kept when its predicted next observation is finite, within ``clip_sigma`` of the real data
    and (with ``max_disagreement``) the ensemble agrees on it, and its reward and termination are finite; a branch
    ends at its first rejected transition or its first termination.
    """

    observations: th.Tensor
    """``(N, obs_dim)``."""
    actions: th.Tensor
    """``(N, act_dim)``, as the policy gave them."""
    rewards: th.Tensor
    """``(N,)``."""
    next_observations: th.Tensor
    """``(N, obs_dim)``."""
    dones: th.Tensor
    """``(N,)``, 1.0 where the transition terminates its branch."""
    n_branches: int
    """Branches started."""
    dropped: int
    """Transitions rejected as not finite (the prediction, its reward or its termination) or out of bounds."""
    uncertain: int
    """Transitions rejected because the ensemble disagreed beyond ``max_disagreement``."""
    mean_disagreement: float
    """The ensemble's mean disagreement over the kept transitions (nan for a single model)."""
    nonfinite_rewards: int = 0
    """Of the ``dropped``, transitions whose prediction was kept but whose reward or termination was not finite
    (a learned head or a ``reward_fn`` that returned NaN or inf)."""

    def __len__(self) -> int:
        return len(self.observations)

    @property
    def mean_length(self) -> float:
        """Kept transitions per branch."""
        return len(self) / max(1, self.n_branches)


class ModelEnv:
    """A world model (or ensemble) with reward and termination functions, stepped on batches of observations.

    Each imagined step is a one-step prediction from the observation it starts at: the observation is encoded,
    stepped with the action and decoded (with the model's ``decoding``: delta decoding adds the change the model
    predicts to the observation), so every stored transition is one model's prediction from its own observation,
    as MBPO's are. An ensemble predicts with every member and one random elite is taken per transition (MBPO's
    ``TS1`` sampling); the elites' spread (:meth:`WorldModelEnsemble.disagreement`, in normalized units) can stop
    a branch.

    :param world_model: the dynamics, in the units of the observations it is given.
    :param reward_fn: ``(obs, action, next_obs) -> reward`` on batches, with the policy's actions.
    :param termination_fn: ``(obs, action, next_obs) -> terminated``; None: imagined branches never terminate.
    :param clip_sigma: predictions further than this many standard deviations (the model's normalization) from the
        mean of the real observations are rejected; nothing is clipped. ``math.inf``: only non-finite ones are.
    :param generator: the CPU generator that chooses the elites (for reproducible imagination).
    """

    def __init__(
        self,
        world_model: WorldModel,
        reward_fn: TransitionFn,
        termination_fn: TransitionFn | None = None,
        clip_sigma: float = REPLAY_CLIP_SIGMA,
        generator: th.Generator | None = None,
    ) -> None:
        if clip_sigma <= 0:
            raise ValueError(f"clip_sigma must be positive, got {clip_sigma}")
        self.world_model, self.reward_fn, self.termination_fn = world_model, reward_fn, termination_fn
        self.clip_sigma, self.generator = clip_sigma, generator

    @th.no_grad()
    def predict(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor | None]:
        """Next observations ``(B, obs_dim)`` and, for an ensemble, the elites' disagreement ``(B,)``."""
        model = self.world_model
        observations, actions = observations.to(model.obs_mean), actions.to(model.obs_mean)
        latent = model.encode(observations[:, None])  # (B, 1, obs_dim) -> (B, d) or (B, E * d)
        if isinstance(model, WorldModelEnsemble):
            offsets = model.member_decoding_offset(observations, latent)  # (E, B, obs_dim)
            predictions = model.decode_members(model.step(latent, actions), offsets)  # (E, B, obs_dim)
            return model.random_elite(predictions, self.generator), model.disagreement(predictions)
        offset = model.decoding_offset(observations, latent)
        return model.decode(model.step(latent, actions)) + offset, None

    def _in_bounds(self, next_observations: th.Tensor) -> th.Tensor:
        finite = th.isfinite(next_observations).all(-1)
        if math.isinf(self.clip_sigma):
            return finite
        mean, std = self.world_model.obs_mean, self.world_model.obs_std
        distance = (next_observations - mean).abs() <= self.clip_sigma * std  # (B, obs_dim)
        return finite & distance.all(-1)

    @th.no_grad()
    def rollout(
        self, observations: th.Tensor, policy: Policy, horizon: int, max_disagreement: float | None = None
    ) -> ImaginedRollout:
        """Branch ``horizon``-step rollouts from ``observations (B, obs_dim)`` with ``policy``."""
        if horizon < 1:
            raise ValueError(f"horizon must be at least 1, got {horizon}")
        obs = observations.to(self.world_model.obs_mean)
        alive = th.ones(len(obs), dtype=th.bool, device=obs.device)
        kept: list[tuple[th.Tensor, ...]] = []
        dropped = uncertain = nonfinite_rewards = 0
        spreads: list[th.Tensor] = []
        for _ in range(horizon):
            action = policy(obs).to(obs)
            next_obs, spread = self.predict(obs, action)
            ok = self._in_bounds(next_obs)
            dropped += int((alive & ~ok).sum())
            if spread is not None and max_disagreement is not None:
                agreed = spread <= max_disagreement
                uncertain += int((alive & ok & ~agreed).sum())
                ok = ok & agreed
            keep = alive & ok
            if not keep.any():
                break
            reward = self.reward_fn(obs[keep], action[keep], next_obs[keep]).to(obs).reshape(-1)
            if self.termination_fn is None:
                done = th.zeros_like(reward)
            else:
                done = self.termination_fn(obs[keep], action[keep], next_obs[keep]).to(obs).reshape(-1)
            # A NaN reward in the imagined buffer makes the agent's weights NaN: dropped with the predictions
            finite = th.isfinite(reward) & th.isfinite(done)  # (n_keep,)
            if not bool(finite.all()):
                nonfinite_rewards += int((~finite).sum())
                rows = keep.nonzero().squeeze(-1)  # (n_keep,): the branches that reward and done are of
                keep = keep.clone()
                keep[rows[~finite]] = False
                reward, done = reward[finite], done[finite]
                if not keep.any():
                    break
            kept.append((obs[keep], action[keep], reward, next_obs[keep], done))
            if spread is not None:
                spreads.append(spread[keep])
            alive = keep.clone()
            alive[keep] = done < 0.5
            if not alive.any():
                break
            obs = th.where(alive.view(-1, *[1] * (obs.dim() - 1)), next_obs, obs)  # (B,) -> (B, 1, ...)
        columns = [th.cat(parts, 0) for parts in zip(*kept, strict=True)] if kept else self._empty(observations)
        return ImaginedRollout(
            *columns, n_branches=len(observations), dropped=dropped + nonfinite_rewards, uncertain=uncertain,
            mean_disagreement=float(th.cat(spreads).mean()) if spreads else float("nan"),
            nonfinite_rewards=nonfinite_rewards,
        )  # fmt: skip

    def _empty(self, observations: th.Tensor) -> list[th.Tensor]:
        obs = observations.new_zeros((0, *observations.shape[1:]))
        none = observations.new_zeros(0)
        return [obs, observations.new_zeros((0, self.world_model.act_dim)), none, obs, none]


def extend_buffer(buffer: ReplayBuffer, rollout: ImaginedRollout) -> None:
    """Write an imagined rollout into a single-env ``ReplayBuffer`` at once, wrapping around (oldest overwritten).

    A rollout larger than the buffer keeps its last ``buffer_size`` transitions.
    """
    columns = [rollout.observations, rollout.next_observations, rollout.actions, rollout.rewards, rollout.dones]
    observations, next_observations, actions, rewards, dones = (c[-buffer.buffer_size :].cpu().numpy() for c in columns)
    n = len(observations)
    if n == 0:
        return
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
    empty). The result is one :class:`ReplayBufferSamples`, so SAC's own update runs unchanged. Where the real
    buffer returns n-step ``discounts`` (SB3's ``NStepReplayBuffer``), the imagined one-step transitions get
    ``gamma``, so each half keeps its own target. Under ``VecNormalize`` both buffers normalize through ``env``.
    """

    def __init__(self, real: ReplayBuffer, imagined: ReplayBuffer, real_ratio: float, gamma: float = 0.99) -> None:
        self.real, self.imagined, self.real_ratio, self.gamma = real, imagined, real_ratio, gamma

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        if self.imagined.size() == 0 or self.real_ratio >= 1.0:
            return self.real.sample(batch_size, env=env)
        n_real = round(self.real_ratio * batch_size)
        parts = [self.imagined.sample(batch_size - n_real, env=env)]
        if n_real:
            parts.insert(0, self.real.sample(n_real, env=env))
        # (n_real, ...) + (n_imagined, ...) -> (batch_size, ...), field by field
        fields = [th.cat(tensors, 0) for tensors in zip(*(part[:5] for part in parts), strict=True)]
        if all(part.discounts is None for part in parts):
            return ReplayBufferSamples(*fields)
        discounts = [
            part.discounts if part.discounts is not None else th.full_like(part.rewards, self.gamma) for part in parts
        ]
        return ReplayBufferSamples(*fields, discounts=th.cat(discounts, 0))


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

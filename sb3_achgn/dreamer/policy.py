"""The Dreamer's networks: SAC's tanh-Gaussian actor (SB3's own) and a state-value critic V(s) with its target.

The reference learner (Ramesh & Ravindran 2023, the AC-HGN paper's RL protocol; docs/dreamer.md) uses an actor
obs -> 256 -> 256 (ReLU) with heads mu and log sigma clipped to [-20, 2], which is exactly
:class:`stable_baselines3.sac.policies.Actor`, and a critic obs -> 256 -> 256 -> 1 on the state alone: the actor is
trained through the world model, so no Q(s, a) is needed.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel, BasePolicy
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    FlattenExtractor,
    create_mlp,
    get_actor_critic_arch,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import Actor
from torch import nn


class ValueCritic(BaseModel):
    """V(s): ``(B, obs_dim) -> (B,)``, an MLP on the extracted features."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
    ) -> None:
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        self.value_net = nn.Sequential(*create_mlp(features_dim, 1, net_arch, activation_fn))

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return self.value_net(self.extract_features(obs, self.features_extractor)).squeeze(-1)


class DreamerPolicy(BasePolicy):
    """Actor (SB3's SAC :class:`Actor`), value critic and its target, each network its own features extractor.

    :param net_arch: hidden sizes, one list for both or ``{"pi": [...], "vf": [...]}``; default ``[256, 256]``.
    :param activation_fn: the hidden layers' activation (ReLU, the reference's).
    :param optimizer_class: AdamW by default (the reference's), one optimizer for the actor and one for the critic.
    :param optimizer_kwargs: further optimizer keywords (weight decay: torch's AdamW default).
    """

    actor: Actor
    critic: ValueCritic
    critic_target: ValueCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.AdamW,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            observation_space, action_space, features_extractor_class, features_extractor_kwargs,
            optimizer_class=optimizer_class, optimizer_kwargs=optimizer_kwargs, squash_output=True,
            normalize_images=normalize_images,
        )  # fmt: skip
        self.net_arch = [256, 256] if net_arch is None else net_arch
        self.activation_fn = activation_fn
        self.actor_arch, self.critic_arch = get_actor_critic_arch(self.net_arch)
        self._build(lr_schedule)

    def _network_kwargs(self) -> dict[str, Any]:
        extractor = self.make_features_extractor()
        return {
            "observation_space": self.observation_space, "action_space": self.action_space,
            "features_extractor": extractor, "features_dim": extractor.features_dim,
            "activation_fn": self.activation_fn, "normalize_images": self.normalize_images,
        }  # fmt: skip

    def _build(self, lr_schedule: Schedule) -> None:
        self.actor = Actor(net_arch=self.actor_arch, **self._network_kwargs()).to(self.device)
        self.actor.optimizer = self.optimizer_class(self.actor.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)
        self.critic = ValueCritic(net_arch=self.critic_arch, **self._network_kwargs()).to(self.device)
        self.critic.optimizer = self.optimizer_class(
            self.critic.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )
        self.critic_target = ValueCritic(net_arch=self.critic_arch, **self._network_kwargs()).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.set_training_mode(False)
        self.critic_target.requires_grad_(False)  # the actor's loss goes through it, its weights only get copies

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch, activation_fn=self.activation_fn, lr_schedule=self._dummy_schedule,
            optimizer_class=self.optimizer_class, optimizer_kwargs=self.optimizer_kwargs,
            features_extractor_class=self.features_extractor_class,
            features_extractor_kwargs=self.features_extractor_kwargs,
        )  # fmt: skip
        return data

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """A tanh-Gaussian sample, or tanh(mu) when ``deterministic`` (the reference's evaluation)."""
        return self.actor(observation, deterministic)

    def set_training_mode(self, mode: bool) -> None:
        self.actor.set_training_mode(mode)
        self.critic.set_training_mode(mode)
        self.training = mode

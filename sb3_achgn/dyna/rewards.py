"""The rewards and terminations of imagined transitions, and the learned heads that stand in for them.

:class:`ImaginedRewardsMixin` is one part of :class:`~sb3_achgn.dyna.model_based.WorldModelMixin` (which sets up
``reward_source``, the heads and their optimizer in ``_setup_model``): the systems' own reward, a given function, a
task's closed form or a learned head, as ``WorldModelMixin``'s docstring orders them. ``ModelEnv`` (the Dyna) and
``imagine`` (the Dreamer) call :meth:`_imagined_reward` and :meth:`_imagined_done`; what they return is checked
there (non-finite rows are dropped and counted).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from torch.nn import functional as F

from sb3_achgn.dyna.imagination import RewardHead, TerminationHead, TransitionFn
from sb3_achgn.dyna.pixels import stack_latents


class ImaginedRewardsMixin:
    """Imagined rewards and terminations of a model-based agent; the attributes below are set up by
    :class:`~sb3_achgn.dyna.model_based.WorldModelMixin`."""

    reward_source: str
    reward_fn: TransitionFn | None
    termination_fn: TransitionFn | None
    reward_head: RewardHead
    termination_head: TerminationHead
    heads_optimizer: th.optim.Optimizer
    pixel_model: bool
    world_model: Any
    _task: Any
    _physics_spec: Any
    _seen_termination: bool

    @property
    def termination_source(self) -> str:
        """Where imagined terminations come from: ``termination_fn``, ``closed_form``, ``learned`` or ``never``."""
        if self.termination_fn is not None:
            return "termination_fn"
        if self._task is not None:
            return "closed_form"
        return "learned" if self._seen_termination else "never"

    def _store_transition(self, replay_buffer: ReplayBuffer, buffer_action: np.ndarray, new_obs: Any,
                          reward: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> None:  # fmt: skip
        # One look at each new transition (not a rescan of the buffer): a done that is not a timeout terminates.
        if not self._seen_termination:
            self._seen_termination = any(
                done and not info.get("TimeLimit.truncated", False) for done, info in zip(dones, infos, strict=True)
            )
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)

    # -- the learned heads ---------------------------------------------------------------------------------------
    def _train_heads(self, steps: int) -> None:
        """The learned reward and termination heads on real transitions, where they are used."""
        learn_reward, learn_done = self.reward_source == "learned", self.termination_source == "learned"
        if not (learn_reward or learn_done):
            return
        for _ in range(max(1, steps)):
            # Raw (unnormalized) transitions, as the world model sees them; dones exclude timeouts.
            batch = self.replay_buffer.sample(256)
            obs, act, next_obs = batch.observations.float(), batch.actions.float(), batch.next_observations.float()
            if self.pixel_model:  # (256, 3k, S, S) stacks -> (256, 2n) latent states
                obs, next_obs = stack_latents(self.world_model, obs), stack_latents(self.world_model, next_obs)
            loss = th.zeros((), device=self.device)
            if learn_reward:
                loss = loss + F.mse_loss(self.reward_head(obs, act, next_obs), batch.rewards.flatten().float())
            if learn_done:
                logits = self.termination_head(next_obs)
                loss = loss + F.binary_cross_entropy_with_logits(logits, batch.dones.flatten().float())
            self.heads_optimizer.zero_grad()
            loss.backward()
            self.heads_optimizer.step()

    # -- imagined rewards and terminations -----------------------------------------------------------------------
    def _to_env_action(self, action: th.Tensor) -> th.Tensor:
        """Actions in [-1, 1] (the buffer's) to the env's units, in torch (``policy.unscale_action``)."""
        low = th.as_tensor(self.action_space.low, dtype=action.dtype, device=action.device)
        high = th.as_tensor(self.action_space.high, dtype=action.dtype, device=action.device)
        return low + 0.5 * (action + 1.0) * (high - low)

    def _imagined_reward(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        if self.reward_source == "learned":
            if self.pixel_model:
                obs, next_obs = stack_latents(self.world_model, obs), stack_latents(self.world_model, next_obs)
            return self.reward_head(obs.float(), action.float(), next_obs.float())
        env_action = self._to_env_action(action)
        if self.reward_source == "env":
            return self._physics_spec.reward(obs.double(), env_action.double(), next_obs.double()).float()
        reward_fn = self.reward_fn if self.reward_source == "reward_fn" else self._task.reward
        return th.as_tensor(reward_fn(obs, env_action, next_obs), dtype=th.float32)

    def _imagined_done(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        source = self.termination_source
        if source in ("termination_fn", "closed_form"):
            function = self.termination_fn if source == "termination_fn" else self._task.termination
            return th.as_tensor(function(obs, self._to_env_action(action), next_obs), dtype=th.float32)
        if source == "learned":
            if self.pixel_model:
                next_obs = stack_latents(self.world_model, next_obs)
            return (self.termination_head(next_obs.float()) > 0).float()
        return th.zeros(len(obs), device=obs.device)

"""Imagined branches from real states: the actor inside the model, imagined rewards and terminations, refreshes.

:class:`BranchingMixin` is one part of :class:`sb3_achgn.dyna.mixin.DynaMixin` (MBPO's model rollouts, Janner et al.
2019, Alg. 2); it uses the attributes the mixin sets up (``model_env``, ``imagined_buffer``, ``reward_source`` ...).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th

from sb3_achgn.dyna.imagination import ImaginedRollout, extend_buffer
from sb3_achgn.dyna.keywords import horizon_at
from sb3_achgn.world_models import WorldModelEnsemble


class BranchingMixin:
    """Imagination of a Dyna agent (see :class:`sb3_achgn.dyna.mixin.DynaMixin` for what it does and why)."""

    world_model: Any
    model_env: Any
    imagined_buffer: Any

    def _imagination_policy(self, obs: th.Tensor) -> th.Tensor:
        """The current stochastic actor, on observations as the actor sees them (normalized under VecNormalize).

        In evaluation mode, as when it acts in the env: imagination leaves batch-normalization statistics alone.
        """
        self.policy.set_training_mode(False)
        if self._vec_normalize_env is not None:
            normalized = self._vec_normalize_env.normalize_obs(obs.cpu().numpy())
            obs = th.as_tensor(normalized, device=self.device)
        action, _ = self.actor.action_log_prob(obs.float())
        return action

    def imagine(self, n_branches: int, horizon: int | None = None) -> ImaginedRollout:
        """``n_branches`` imagined rollouts from real states of the replay buffer (not stored)."""
        horizon = horizon or horizon_at(self.rollout_horizon, self.num_timesteps, self._current_progress_remaining)
        index = self._model_rng.integers(self.replay_buffer.size(), size=n_branches)
        env_index = self._model_rng.integers(self.replay_buffer.n_envs, size=n_branches)
        observations = self.replay_buffer.observations[index, env_index]  # (n_branches, obs_dim), raw
        obs = th.as_tensor(observations, device=self.device)
        return self.model_env.rollout(obs, self._imagination_policy, horizon, self.max_disagreement)

    def _rollout(self, n_branches: int) -> None:
        """Refresh the imagined buffer with ``n_branches`` new branches, in chunks that bound the memory."""
        horizon = horizon_at(self.rollout_horizon, self.num_timesteps, self._current_progress_remaining)
        counts = {"kept": 0, "dropped": 0, "uncertain": 0}
        spreads = []
        for start in range(0, n_branches, 10_000):
            rollout = self.imagine(min(10_000, n_branches - start), horizon)
            extend_buffer(self.imagined_buffer, rollout)
            counts["kept"] += len(rollout)
            counts["dropped"] += rollout.dropped
            counts["uncertain"] += rollout.uncertain
            spreads.append(rollout.mean_disagreement)
        attempted = max(1, sum(counts.values()))
        stats = {
            "imagined_transitions": counts["kept"], "mean_length": counts["kept"] / max(1, n_branches),
            "horizon": horizon, "dropped_fraction": counts["dropped"] / attempted,
            "uncertain_fraction": counts["uncertain"] / attempted, "imagined_buffer_size": self.imagined_buffer.size(),
        }  # fmt: skip
        if isinstance(self.world_model, WorldModelEnsemble):
            stats["disagreement"] = float(np.nanmean(spreads)) if counts["kept"] else math.nan
        self.last_imagination = stats
        for key, value in stats.items():
            self.logger.record(f"dyna/{key}", value)

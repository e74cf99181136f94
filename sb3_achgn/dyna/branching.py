"""Imagined branches from real (or drawn) states: the actor inside the model, imagined rewards, refreshes.

:class:`BranchingMixin` is one part of :class:`sb3_achgn.dyna.mixin.DynaMixin` (MBPO's model rollouts, Janner et al.
2019, Alg. 2); it uses the attributes the mixin sets up (``model_env``, ``imagined_buffer``, ``reward_source`` ...).
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import torch as th

from sb3_achgn.data import sample_initial_states
from sb3_achgn.dyna.imagination import ImaginedRollout, extend_buffer
from sb3_achgn.dyna.keywords import horizon_at
from sb3_achgn.envs.layouts import declared_layouts, find_layout, whole_range_observations
from sb3_achgn.envs.task_functions import WHOLE_RANGE_TASKS
from sb3_achgn.world_models import WorldModelEnsemble


class BranchingMixin:
    """Imagination of a Dyna agent (see :class:`sb3_achgn.dyna.mixin.DynaMixin` for what it does and why)."""

    world_model: Any
    model_env: Any
    imagined_buffer: Any
    nonfinite_rewards: int
    _warned_nonfinite_rewards: bool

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
        """``n_branches`` imagined rollouts (not stored) from where ``branch_starts`` says: real states of the replay
        buffer, and (``"whole_range"`` or a function) a ``branch_starts_fraction`` of them from its draws, last."""
        horizon = horizon or horizon_at(self.rollout_horizon, self.num_timesteps, self._current_progress_remaining)
        n_drawn = 0 if self.branch_starts == "replay" else round(self.branch_starts_fraction * n_branches)
        index = self._model_rng.integers(self.replay_buffer.size(), size=n_branches - n_drawn)
        env_index = self._model_rng.integers(self.replay_buffer.n_envs, size=n_branches - n_drawn)
        observations = self.replay_buffer.observations[index, env_index]  # (n_branches - n_drawn, *obs_shape), raw
        if n_drawn:
            drawn = self._drawn_starts(n_drawn).astype(observations.dtype)
            observations = np.concatenate([observations, drawn])
        obs = th.as_tensor(observations, device=self.device)
        return self.model_env.rollout(obs, self._imagination_policy, horizon, self.max_disagreement)

    def _drawn_starts(self, n: int) -> np.ndarray:
        """``n`` raw observations from ``branch_starts`` (not ``"replay"``), drawn with the agent's model generator."""
        if self.branch_starts == "whole_range":
            return self.whole_range_starts(n, self._model_rng)
        drawn = np.asarray(self.branch_starts(n, self._model_rng))
        expected = (n, *self.observation_space.shape)
        finite = bool(np.all(np.isfinite(drawn)))
        if drawn.shape != expected or not finite:
            raise ValueError(
                f"branch_starts({n}, rng) must return {n} finite raw observations of shape {expected}; it returned "
                f"shape {drawn.shape}{'' if finite else ' with non-finite values'}"
            )
        return drawn

    def whole_range_starts(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` raw observations over the task's whole state range, drawn with ``rng``: where
        ``branch_starts="whole_range"`` branches (the agent must have such a draw: :meth:`_has_whole_range`)."""
        if self._physics_spec is not None:
            spec = self._physics_spec
            qpos, qvel = sample_initial_states(spec.name, n, seed=int(rng.integers(2**31)))
            return np.asarray(spec.generalized_to_obs(qpos, qvel))
        if self._task is not None and self._task.whole_range is not None:
            return self._task.whole_range(n, rng)  # a Gymnasium task with a closed-form range
        # a task with an observation layout (_check_branch_starts)
        seen = self.replay_buffer.observations[: self.replay_buffer.size()]  # (size, n_envs, obs_dim), a view
        return whole_range_observations(find_layout(self._model_setting["env_id"]), n, rng, seen)

    def _has_whole_range(self) -> bool:
        """Whether ``branch_starts="whole_range"`` can draw this agent's observations: state vectors (not frames) of
        one of the seven systems, of a Gymnasium task with a closed-form range (``TaskFunctions.whole_range``) or of
        one with an observation layout that describes its observation."""
        layout = find_layout(self._model_setting["env_id"])
        has_range = (
            self._physics_spec is not None
            or (self._task is not None and self._task.whole_range is not None)
            or (layout is not None and layout.spec.obs_dim == self._model_setting["obs_dim"])
        )
        return has_range and not self.pixel_model

    def _check_branch_starts(self) -> None:
        """Refuse ``branch_starts="whole_range"`` where it has no meaning: frames, or an env that is neither one of
        the seven systems nor a Gymnasium task with a closed-form range (``TaskFunctions.whole_range``) or an
        observation layout (:func:`sb3_achgn.envs.declare_layout`) that describes its observation."""
        if self.branch_starts != "whole_range" or self._has_whole_range():
            return
        env_id = self._model_setting["env_id"] or "this env"
        where = "frame stacks" if self.pixel_model else f"{env_id}, which has no whole-range draw"
        raise ValueError(
            f"branch_starts='whole_range' draws state vectors of the seven systems (sb3_achgn.data."
            f"sample_initial_states), of {', '.join(WHOLE_RANGE_TASKS)} (sb3_achgn.envs.task_functions) or of a "
            f"MuJoCo task with an observation layout ({', '.join(declared_layouts())}; sb3_achgn.envs.declare_layout "
            f"declares one); this agent sees {where}: pass a function (n, rng) -> (n, *obs_shape) raw observations, "
            "or branch_starts='replay'"
        )

    def _rollout(self, n_branches: int) -> None:
        """Refresh the imagined buffer with ``n_branches`` new branches, in chunks that bound the memory."""
        horizon = horizon_at(self.rollout_horizon, self.num_timesteps, self._current_progress_remaining)
        counts = {"kept": 0, "dropped": 0, "uncertain": 0}
        nonfinite_rewards = 0
        spreads = []
        for start in range(0, n_branches, 10_000):
            rollout = self.imagine(min(10_000, n_branches - start), horizon)
            extend_buffer(self.imagined_buffer, rollout)
            counts["kept"] += len(rollout)
            counts["dropped"] += rollout.dropped
            counts["uncertain"] += rollout.uncertain
            nonfinite_rewards += rollout.nonfinite_rewards
            spreads.append(rollout.mean_disagreement)
        attempted = max(1, sum(counts.values()))
        stats = {
            "imagined_transitions": counts["kept"], "mean_length": counts["kept"] / max(1, n_branches),
            "horizon": horizon, "dropped_fraction": counts["dropped"] / attempted,
            "uncertain_fraction": counts["uncertain"] / attempted, "imagined_buffer_size": self.imagined_buffer.size(),
        }  # fmt: skip
        if nonfinite_rewards:  # a reward or termination source that returned NaN or inf (among the dropped)
            self.nonfinite_rewards += nonfinite_rewards
            stats["nonfinite_rewards"] = self.nonfinite_rewards
            if not self._warned_nonfinite_rewards:
                self._warned_nonfinite_rewards = True
                warnings.warn(
                    f"{type(self).__name__}: imagined rewards or terminations ({self.reward_source}, "
                    f"{self.termination_source}) were not finite on {nonfinite_rewards} transitions; they are dropped "
                    "and counted (dyna/nonfinite_rewards, within dyna/dropped_fraction)",
                    stacklevel=2,
                )
        if isinstance(self.world_model, WorldModelEnsemble):
            stats["disagreement"] = float(np.nanmean(spreads)) if counts["kept"] else math.nan
        self.last_imagination = stats
        for key, value in stats.items():
            self.logger.record(f"dyna/{key}", value)

"""The Dyna of every SAC-family agent: a world model refit on the replay buffer, imagined rollouts, mixed batches.

:class:`DynaMixin` holds all of it; :mod:`sb3_achgn.dyna.dyna` puts it in front of SB3's SAC (``ACHGNDyna``) and
sb3-contrib's CrossQ and TQC (``ACHGNDynaCrossQ``, ``ACHGNDynaTQC``), each a class of a few lines.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_achgn.dyna.branching import BranchingMixin
from sb3_achgn.dyna.imagination import REPLAY_CLIP_SIGMA, MixedSampler, ModelEnv
from sb3_achgn.dyna.keywords import BranchStarts, HorizonSchedule, check_dyna_keywords, largest_horizon
from sb3_achgn.dyna.model_based import WorldModelMixin
from sb3_achgn.dyna.pixels import PixelModelEnv


class DynaMixin(BranchingMixin, WorldModelMixin):
    """Dyna for an SB3 off-policy agent of the SAC family (MBPO: Janner et al. 2019, "When to trust your model").

    Put it before the agent's class, ``class MyDyna(DynaMixin, SAC)``: every keyword below is the mixin's, every
    other one the agent's. The agent's own ``train()`` runs unchanged on batches this class mixes, so anything
    that samples ``self.replay_buffer`` once per gradient step (SAC, CrossQ, TQC) carries it.

    The world model (AC-HGN by default, an ensemble of ``ensemble_size`` members with ``n_elites`` elites, MBPO's)
    is refit every ``model_train_freq`` environment steps on windows of the agent's replay buffer, warm-started and
    early-stopped on the newest windows, held out (:meth:`WorldModelTrainer.refit`). Every ``rollout_freq`` steps
    ``branches_per_step * rollout_freq`` short imagined rollouts (:class:`ModelEnv`), branched from real states
    with the current stochastic actor (in evaluation mode: batch normalization is not updated by imagination),
    go into a second buffer that keeps ``imagined_buffer_steps`` environment steps' worth of them. The agent's
    ``train()`` then runs ``gradient_steps`` updates per environment step on batches that mix the two buffers by
    ``real_ratio`` (:class:`MixedSampler`): one batch, real rows first, so CrossQ's joint pass of s and s' through
    batch renormalization sees imagined transitions as it sees real ones. The world model sees actions as the
    buffer stores them (rescaled to [-1, 1]); under ``VecNormalize`` it models raw observations and the actor is
    given normalized ones.

    Rewards and terminations of imagined transitions are the world-model mixin's (the systems' own reward, a
    closed form or a learned head: :class:`~sb3_achgn.dyna.model_based.WorldModelMixin`). Imagined states that are
    not finite, beyond ``clip_sigma`` standard deviations of the real observations, or (with ``max_disagreement``)
    where the ensemble disagrees, end their branch and are counted (``dyna/dropped_fraction``,
    ``dyna/uncertain_fraction``); nothing is clipped. So do transitions whose imagined reward or termination is not
    finite (a learned head or a ``reward_fn`` returning NaN): among the dropped, and ``dyna/nonfinite_rewards``.

    Deviations from MBPO: the agent's entropy target and critics are its own (SB3's ``target_entropy`` and
    ``policy_kwargs``); rollouts are refreshed every ``rollout_freq`` steps rather than every step; the held-out
    windows are the newest, not a random 20 %; the model is deterministic (no Gaussian heads), its ensemble's
    spread is the uncertainty.

    The defaults were chosen for SAC on Pendulum-v1 at 10 updates per step (docs/dyna.md, "Defaults"): MBPO's
    ``real_ratio`` 0.05 learned slower than SAC there, 0.5 did not; fresh imagination (``rollout_freq`` 25) beat
    refreshes every 250 steps; ``branches_per_step`` 100 rather than MBPO's 400 keeps a CPU step affordable.

    Every world-model keyword (``world_model``, ``ensemble_size``, ``n_elites``, ``model_train_freq``,
    ``model_gradient_steps``, ``reward_fn``, ...) is :class:`~sb3_achgn.dyna.model_based.WorldModelMixin`'s, with the
    defaults it gives (an ensemble of 7 with 5 elites, refits every 250 steps); the imagination's are these:

    :param rollout_freq: environment steps between imagination refreshes.
    :param branches_per_step: imagined branches per environment step (MBPO: 400).
    :param rollout_horizon: imagined steps per branch: an int, MBPO's ``[start, end, h_min, h_max]`` in
        environment steps, or a function of the remaining progress (1 -> 0).
    :param max_disagreement: a branch stops where the elites disagree by more than this (normalized units,
        :meth:`WorldModelEnsemble.disagreement`); None: never (MBPO).
    :param imagined_buffer_steps: environment steps of imagined data retained (MBPO: one epoch, 1000).
    :param real_ratio: fraction of real transitions in each of the agent's batches.
    :param clip_sigma: imagined observations further than this many standard deviations of the real ones are dropped
        (``math.inf``: no such check). None (the default): 10 with replay starts; none with drawn starts, which lie
        beyond the real data on purpose.
    :param branch_starts: where branches start: ``"replay"``, real states of the replay buffer (MBPO);
        ``"whole_range"``, a ``branch_starts_fraction`` of them at states drawn over the whole reachable range of
        one of the seven systems (every angle on the circle, velocities over the system's typical range:
        :func:`sb3_achgn.data.sample_initial_states`) or of Pendulum-v1 (speeds up to its clip:
        :func:`sb3_achgn.envs.task_functions.pendulum_whole_range`) or of a MuJoCo task with an observation layout
        (joint ranges, the circle for unlimited hinges, velocities over the replay buffer's range widened 1.5x,
        exogenous entries from replay states: :func:`sb3_achgn.envs.layouts.whole_range_observations`), the rest
        at replay states; or a function
        ``(n, rng) -> (n, *obs_shape)`` of raw observations (``rng`` a numpy Generator), used the same way. States
        the agent has not visited yet then get imagined transitions and rewards (docs/dyna.md, "Branches from
        states not visited"). None (the default): ``"whole_range"`` where the world model reads the task's coordinates
        (``lnn``, ``achgn_coords``, ``achgn_mech``: built from a :class:`~sb3_achgn.envs.systems.PhysicsSpec`) and the
        task has a whole-range draw, ``"replay"`` elsewhere (docs/dyna.md, "Where branches start by default").
    :param branch_starts_fraction: the share of branches that start at ``branch_starts``' states (not ``"replay"``).
    :param kwargs: the world-model keywords, then the base agent's (SAC's, CrossQ's, TQC's), unchanged.
    """

    def __init__(
        self,
        policy: str | type,
        env: gym.Env | Any | str,
        *,
        rollout_freq: int = 25,
        branches_per_step: int = 100,
        rollout_horizon: HorizonSchedule = 1,
        max_disagreement: float | None = None,
        imagined_buffer_steps: int = 1000,
        real_ratio: float = 0.5,
        clip_sigma: float | None = None,
        branch_starts: BranchStarts | None = None,
        branch_starts_fraction: float = 0.5,
        **kwargs: Any,
    ) -> None:
        self.branch_starts, self.branch_starts_fraction = branch_starts, branch_starts_fraction
        self.rollout_freq, self.branches_per_step = rollout_freq, branches_per_step
        self.rollout_horizon, self.max_disagreement = rollout_horizon, max_disagreement
        self.imagined_buffer_steps, self.real_ratio, self.clip_sigma = imagined_buffer_steps, real_ratio, clip_sigma
        # branch_starts, clip_sigma None: chosen in _setup_model, once the world model is known (`load` restores them)
        check_dyna_keywords(self)
        self._last_rollout = 0
        self.nonfinite_rewards = 0
        """Imagined transitions dropped as their reward or termination was not finite (``dyna/nonfinite_rewards``)."""
        self._warned_nonfinite_rewards = False
        self.last_imagination: dict[str, float] = {}
        """The latest imagination refresh's counts, as logged under ``dyna/``."""
        super().__init__(policy, env, **kwargs)

    def _check_keywords(self) -> None:
        super()._check_keywords()
        check_dyna_keywords(self)

    def _setup_model(self) -> None:
        super()._setup_model()  # the agent's, then the world model's (WorldModelMixin)
        self._choose_imagination_defaults()
        self._check_branch_starts()
        max_horizon = largest_horizon(self.rollout_horizon)
        self.imagined_buffer = ReplayBuffer(
            self.branches_per_step * self.imagined_buffer_steps * max_horizon, self.observation_space,
            self.action_space, device=self.device, n_envs=1, handle_timeout_termination=False,
        )  # fmt: skip
        model_env = PixelModelEnv if self.pixel_model else ModelEnv
        self.model_env = model_env(
            self.world_model, self._imagined_reward, self._imagined_done, self.clip_sigma, self._elite_generator
        )

    def _choose_imagination_defaults(self) -> None:
        """``branch_starts`` and ``clip_sigma`` left None: whole-range starts, unclipped, for a world model that reads
        the task's coordinates on a task with a whole-range draw; replay starts clipped at 10 standard deviations
        elsewhere (docs/dyna.md, "Where branches start by default"). Printed with ``verbose`` when whole-range
        starts are chosen."""
        if self.branch_starts is None:
            drawn = self._reads_coordinates() and self._has_whole_range()
            self.branch_starts = "whole_range" if drawn else "replay"
            if drawn and self.verbose:
                print(
                    f"{type(self).__name__}: {self.world_model_name} reads the task's coordinates, so half the "
                    "branches start over the task's whole range (branch_starts='whole_range'; docs/dyna.md)"
                )
        if self.clip_sigma is None:
            self.clip_sigma = REPLAY_CLIP_SIGMA if self.branch_starts == "replay" else math.inf

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """Refit the world model when due, refresh the imagined buffer when due, then the base agent's own update."""
        if self._refit_due() and self._refit():
            self._last_model_train = self.num_timesteps  # a refit ran (or diverged): the next is due in freq
        if self.last_refit is not None and (
            self.num_timesteps - self._last_rollout >= self.rollout_freq or self.imagined_buffer.size() == 0
        ):
            self._last_rollout = self.num_timesteps
            self._rollout(self.branches_per_step * self.rollout_freq)
        real = self.replay_buffer
        mixed = MixedSampler(real, self.imagined_buffer, self.real_ratio, self.gamma)
        self.replay_buffer = mixed  # type: ignore[assignment]
        try:
            super().train(gradient_steps, batch_size)
        finally:
            self.replay_buffer = real

    # world model, refits, rewards: WorldModelMixin (model_based.py); save / load: DynaArchiveMixin (archive.py);
    # imagination: BranchingMixin (branching.py)

"""The Dyna of every SAC-family agent: a world model refit on the replay buffer, imagined rollouts, mixed batches.

:class:`DynaMixin` holds all of it; :mod:`sb3_achgn.dyna.dyna` puts it in front of SB3's SAC (``ACHGNDyna``) and
sb3-contrib's CrossQ and TQC (``ACHGNDynaCrossQ``, ``ACHGNDynaTQC``), each a class of a few lines.
"""

from __future__ import annotations

import inspect
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import MaybeCallback
from torch.nn import functional as F

from sb3_achgn.data.dataset import Windows
from sb3_achgn.dyna.archive import DynaArchiveMixin
from sb3_achgn.dyna.branching import BranchingMixin
from sb3_achgn.dyna.imagination import (
    MixedSampler,
    ModelEnv,
    RewardHead,
    TerminationHead,
    TransitionFn,
)
from sb3_achgn.dyna.keywords import (
    HorizonSchedule,
    check_dyna_keywords,
    largest_horizon,
)
from sb3_achgn.dyna.windows import sample_refit_windows
from sb3_achgn.envs.registration import resolve_env_id
from sb3_achgn.envs.systems import PhysicsSpec, get_physics_spec
from sb3_achgn.envs.task_functions import task_functions
from sb3_achgn.world_models import (
    RefitResult,
    TrainingDivergedError,
    WorldModel,
    WorldModelEnsemble,
    WorldModelTrainer,
    check_spaces,
    make_world_model,
)

SelfDyna = TypeVar("SelfDyna", bound="DynaMixin")
MODEL_MAX_HOLDOUT = 1000
"""The most held-out windows of a refit (MBPO holds out at most 5000 transitions)."""


class DynaMixin(BranchingMixin, DynaArchiveMixin):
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

    Rewards of imagined transitions: the seven sb3_achgn systems' batched reward (``physics_spec.reward``); else
    ``reward_fn``; else a closed form shipped for the Gymnasium task (:mod:`sb3_achgn.envs.task_functions`);
    else a learned reward head. Terminations: ``termination_fn``; else the task's closed form; else never while
    the real buffer holds no termination (tasks that only truncate); else a learned head. ``reward_source`` and
    ``termination_source`` say which is used. Imagined states that are not finite, beyond ``clip_sigma`` standard
    deviations of the real observations, or (with ``max_disagreement``) where the ensemble disagrees, end their
    branch and are counted (``dyna/dropped_fraction``, ``dyna/uncertain_fraction``); nothing is clipped.

    Deviations from MBPO: the agent's entropy target and critics are its own (SB3's ``target_entropy`` and
    ``policy_kwargs``); rollouts are refreshed every ``rollout_freq`` steps rather than every step; the held-out
    windows are the newest, not a random 20 %; the model is deterministic (no Gaussian heads), its ensemble's
    spread is the uncertainty.

    The defaults were chosen for SAC on Pendulum-v1 at 10 updates per step (docs/dyna.md, "Defaults"): MBPO's
    ``real_ratio`` 0.05 learned slower than SAC there, 0.5 did not; fresh imagination (``rollout_freq`` 25) beat
    refreshes every 250 steps; ``branches_per_step`` 100 rather than MBPO's 400 keeps a CPU step affordable.

    :param world_model: a registry name (``"achgn"``, ``"achgn_star"``, ``"dnn_residual"``, ``"lnn"``, ...) or a
        :class:`WorldModel` subclass (``ensemble_size=1`` only).
    :param world_model_kwargs: keyword arguments of the world model (of each member).
    :param ensemble_size: members of the world-model ensemble (1: a single model).
    :param n_elites: members that predict (a random elite per imagined transition).
    :param model_train_freq: environment steps between world-model refits.
    :param model_gradient_steps: the most world-model gradient steps of one refit (it stops early on the held-out
        windows after ``model_patience`` checks without improvement, every ``model_eval_every`` steps).
    :param model_batch_size: windows per world-model gradient step (per member).
    :param model_window: steps per training window (the unroll trained through).
    :param model_learning_starts: environment steps before the first refit.
    :param model_learning_rate: world-model learning rate (None: the model's recommended one).
    :param model_patience: held-out checks without improvement before a refit stops (0: never early).
    :param model_eval_every: gradient steps between held-out checks in a refit.
    :param model_holdout_fraction: the newest share of the replay buffer held out of training at each refit.
    :param model_max_windows: the most training windows cut from the buffer per refit (its cost stays flat).
    :param rollout_freq: environment steps between imagination refreshes.
    :param branches_per_step: imagined branches per environment step (MBPO: 400).
    :param rollout_horizon: imagined steps per branch: an int, MBPO's ``[start, end, h_min, h_max]`` in
        environment steps, or a function of the remaining progress (1 -> 0).
    :param max_disagreement: a branch stops where the elites disagree by more than this (normalized units,
        :meth:`WorldModelEnsemble.disagreement`); None: never (MBPO).
    :param imagined_buffer_steps: environment steps of imagined data retained (MBPO: one epoch, 1000).
    :param real_ratio: fraction of real transitions in each of the agent's batches.
    :param reward_fn: ``(obs, action, next_obs) -> reward`` on batches of torch tensors, actions in the env's units.
    :param termination_fn: ``(obs, action, next_obs) -> terminated`` (bool or 0/1), likewise.
    :param clip_sigma: imagined observations further than this many standard deviations of the real ones are dropped.
    :param agent_kwargs: the base agent's keywords (SAC's, CrossQ's, TQC's), unchanged.
    """

    def __init__(
        self,
        policy: str | type,
        env: gym.Env | Any | str,
        *,
        world_model: str | type[WorldModel] = "achgn",
        world_model_kwargs: dict[str, Any] | None = None,
        ensemble_size: int = 7,
        n_elites: int = 5,
        model_train_freq: int = 250,
        model_gradient_steps: int = 500,
        model_batch_size: int = 64,
        model_window: int = 4,
        model_learning_starts: int = 250,
        model_learning_rate: float | None = None,
        model_patience: int = 5,
        model_eval_every: int = 50,
        model_holdout_fraction: float = 0.1,
        model_max_windows: int = 20_000,
        rollout_freq: int = 25,
        branches_per_step: int = 100,
        rollout_horizon: HorizonSchedule = 1,
        max_disagreement: float | None = None,
        imagined_buffer_steps: int = 1000,
        real_ratio: float = 0.5,
        reward_fn: TransitionFn | None = None,
        termination_fn: TransitionFn | None = None,
        clip_sigma: float = 10.0,
        _init_setup_model: bool = True,
        **agent_kwargs: Any,
    ) -> None:
        if isinstance(env, str):
            env = resolve_env_id(env)  # the seven systems' short names work here too
        if env is not None:  # None when SB3's `load` rebuilds the agent: the spaces come from the archive
            spaces_of = gym.make(env) if isinstance(env, str) else env
            check_spaces(spaces_of.observation_space, spaces_of.action_space)
        self.world_model_name = world_model if isinstance(world_model, str) else world_model.__name__
        self.world_model_class = None if isinstance(world_model, str) else world_model
        self.world_model_kwargs = dict(world_model_kwargs or {})
        self.ensemble_size, self.n_elites = ensemble_size, n_elites
        self.model_train_freq, self.model_gradient_steps = model_train_freq, model_gradient_steps
        self.model_batch_size, self.model_window = model_batch_size, model_window
        self.model_learning_starts, self.model_learning_rate = model_learning_starts, model_learning_rate
        self.model_patience, self.model_eval_every = model_patience, model_eval_every
        self.model_holdout_fraction, self.model_max_windows = model_holdout_fraction, model_max_windows
        self.rollout_freq, self.branches_per_step = rollout_freq, branches_per_step
        self.rollout_horizon, self.max_disagreement = rollout_horizon, max_disagreement
        self.imagined_buffer_steps, self.real_ratio, self.clip_sigma = imagined_buffer_steps, real_ratio, clip_sigma
        self.reward_fn, self.termination_fn = reward_fn, termination_fn
        check_dyna_keywords(self)
        self.world_model_failures = 0
        self._last_model_train: int | None = None  # no refit yet: the first is due at model_learning_starts
        self._last_rollout = 0
        self._seen_termination = False
        self.last_refit: RefitResult | None = None
        """What the latest successful refit did (held-out MAE before and after, steps, seconds)."""
        self.last_imagination: dict[str, float] = {}
        """The latest imagination refresh's counts, as logged under ``dyna/``."""
        self._model_setting: dict[str, Any] | None = None
        """What rebuilds the world model and its reward source (sizes, dt, system, task id): set from the env
        once, saved, and used by ``load`` when there is no env."""
        self.dyna_agent = type(self).__name__
        """The agent class that saved an archive (``load`` refuses another one's)."""
        super().__init__(policy, env, _init_setup_model=False, **agent_kwargs)
        if _init_setup_model:
            self._setup_model()

    @classmethod
    def keywords(cls) -> frozenset[str]:
        """Every keyword the constructor takes by name: the mixin's and the base agent's (not ``policy``, ``env``).

        ``inspect.signature(cls.__init__)`` shows only ``**kwargs`` for the thin subclasses; this walks the classes.
        """
        names: set[str] = set()
        for klass in cls.__mro__:
            if "__init__" in vars(klass) and klass is not object:
                for parameter in inspect.signature(klass.__init__).parameters.values():
                    if parameter.kind in (parameter.POSITIONAL_OR_KEYWORD, parameter.KEYWORD_ONLY):
                        names.add(parameter.name)
        return frozenset(names - {"self", "policy", "env"})

    # -- set-up --------------------------------------------------------------------------------------------------
    def _env_attr(self, name: str) -> Any:
        if self.env is None:
            return None
        try:
            return self.env.get_attr(name, 0)[0]
        except AttributeError:
            return None

    def _read_model_setting(self, obs_dim: int, act_dim: int) -> dict[str, Any]:
        spec = self._env_attr("physics_spec")
        dt = self._env_attr("dt")
        env_spec = self._env_attr("spec")
        if spec is None and not dt:
            raise ValueError(
                f"{type(self).__name__} needs the environment's time step: {self.env} has no `dt` (MuJoCo and "
                "Gymnasium's classic-control envs have one); wrap it to provide `dt`"
            )
        return {
            "obs_dim": obs_dim, "act_dim": act_dim, "dt": float(spec.dt if spec is not None else dt),
            "system": spec.name if spec is not None else None, "env_id": env_spec.id if env_spec is not None else None,
        }  # fmt: skip

    def _build_world_model(self, setting: dict[str, Any], spec: PhysicsSpec | None) -> WorldModel:
        kwargs = self.world_model_kwargs
        if self.world_model_class is not None:
            return self.world_model_class(
                setting["obs_dim"], setting["act_dim"], setting["dt"], physics_spec=spec, **kwargs
            )
        if spec is not None:
            where: dict[str, Any] = {"system": spec}
        else:
            where = {"obs_dim": setting["obs_dim"], "act_dim": setting["act_dim"], "dt": setting["dt"]}
        if self.ensemble_size == 1:
            return make_world_model(self.world_model_name, **where, **kwargs)
        return WorldModelEnsemble(
            self.world_model_name, self.ensemble_size, self.n_elites, seed=self.seed, **where, **kwargs
        )

    def _setup_model(self) -> None:
        super()._setup_model()
        obs_dim, act_dim = check_spaces(self.observation_space, self.action_space)
        if self._model_setting is None:  # a new agent; `load` restores the saved setting before calling this
            self._model_setting = self._read_model_setting(obs_dim, act_dim)
        setting = self._model_setting
        spec = get_physics_spec(setting["system"]) if setting["system"] is not None else None
        self._physics_spec = spec
        self._task = task_functions(setting["env_id"])
        self.world_model = self._build_world_model(setting, spec).to(self.device)
        self.world_model_trainer = WorldModelTrainer(
            self.world_model, gradient_steps=self.model_gradient_steps, batch_size=self.model_batch_size,
            learning_rate=self.model_learning_rate, eval_every=self.model_eval_every, patience=self.model_patience,
            progress_bar=False, device=str(self.device), seed=self.seed or 0,
        )  # fmt: skip
        self.reward_head = RewardHead(obs_dim, act_dim).to(self.device)
        self.termination_head = TerminationHead(obs_dim).to(self.device)
        self.heads_optimizer = th.optim.Adam(
            [*self.reward_head.parameters(), *self.termination_head.parameters()], lr=1e-3
        )
        if spec is not None:
            self.reward_source = "env"
        elif self.reward_fn is not None:
            self.reward_source = "reward_fn"
        else:
            self.reward_source = "closed_form" if self._task is not None and self._task.reward else "learned"
        max_horizon = largest_horizon(self.rollout_horizon)
        self.imagined_buffer = ReplayBuffer(
            self.branches_per_step * self.imagined_buffer_steps * max_horizon, self.observation_space,
            self.action_space, device=self.device, n_envs=1, handle_timeout_termination=False,
        )  # fmt: skip
        self._model_rng = np.random.default_rng(self.seed)
        self._elite_generator = th.Generator().manual_seed(self.seed or 0)
        self.model_env = ModelEnv(
            self.world_model, self._imagined_reward, self._imagined_done, self.clip_sigma, self._elite_generator
        )
        if self.verbose:
            print(
                f"{type(self).__name__}: world model {self.world_model_name} (ensemble of {self.ensemble_size}); "
                f"imagined rewards from {self.reward_source}"
            )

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

    # -- training ------------------------------------------------------------------------------------------------
    def learn(
        self: SelfDyna,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDyna:
        """The base agent's ``learn``; TensorBoard runs are named after the class unless ``tb_log_name`` is given."""
        return super().learn(  # type: ignore[misc]
            total_timesteps=total_timesteps, callback=callback, log_interval=log_interval,
            tb_log_name=tb_log_name or type(self).__name__,
            reset_num_timesteps=reset_num_timesteps, progress_bar=progress_bar,
        )  # fmt: skip

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """Refit the world model when due, refresh the imagined buffer when due, then the base agent's own update."""
        if self.num_timesteps >= self.model_learning_starts:
            last = self._last_model_train
            if (last is None or self.num_timesteps - last >= self.model_train_freq) and self._refit():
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

    def _refit(self) -> bool:
        """Refit the world model (and the heads) on replay windows, early-stopped on the newest, held out.

        False where the buffer holds too few windows yet (tried again at the next step); True once a refit ran,
        even one that diverged (the next waits ``model_train_freq`` steps rather than failing at every step).
        """
        try:
            train, holdout = self.refit_windows(self._model_rng)
        except ValueError:
            return False  # too little data yet
        try:
            result = self.world_model_trainer.refit(train, holdout=holdout)
        except TrainingDivergedError as error:
            # The trainer restored this refit's best state (its starting one, if nothing was better).
            self.world_model_failures += 1
            self.logger.record("world_model/diverged", self.world_model_failures)
            if self.verbose:
                print(f"{type(self).__name__}: world-model refit diverged, keeping the state it started from ({error})")
            return True
        self.last_refit = result  # from now on imagination runs
        self._train_heads(result.steps)
        history = [entry for entry in result.history if len(entry) > 2]  # the entries with training metrics
        for key in sorted({key for entry in history for key in entry} - {"step", "val_mae"}):
            values = [entry[key] for entry in history if key in entry]
            self.logger.record(f"world_model/{key}", float(np.mean(values)))  # the mean over the refit
        self.logger.record("world_model/holdout_mae", result.best_val_mae)
        self.logger.record("world_model/holdout_mae_before", result.initial_val_mae)
        self.logger.record("world_model/refit_steps", result.steps)
        self.logger.record("world_model/refit_seconds", result.wall_clock_s)
        self.logger.record("world_model/nonfinite_steps", self.world_model_trainer.nonfinite_steps)
        return True

    def refit_windows(self, rng: np.random.Generator) -> tuple[Windows, Windows]:
        """A refit's ``(train, holdout)`` windows cut from the replay buffer (:func:`sample_refit_windows`)."""
        return sample_refit_windows(
            self.replay_buffer, self.model_window, self.model_max_windows, self.model_holdout_fraction,
            max_holdout=MODEL_MAX_HOLDOUT, rng=rng,
        )  # fmt: skip

    def _train_heads(self, steps: int) -> None:
        """The learned reward and termination heads on real transitions, where they are used."""
        learn_reward, learn_done = self.reward_source == "learned", self.termination_source == "learned"
        if not (learn_reward or learn_done):
            return
        for _ in range(max(1, steps)):
            # Raw (unnormalized) transitions, as the world model sees them; dones exclude timeouts.
            batch = self.replay_buffer.sample(256)
            obs, act, next_obs = batch.observations.float(), batch.actions.float(), batch.next_observations.float()
            loss = th.zeros((), device=self.device)
            if learn_reward:
                loss = loss + F.mse_loss(self.reward_head(obs, act, next_obs), batch.rewards.flatten().float())
            if learn_done:
                logits = self.termination_head(next_obs)
                loss = loss + F.binary_cross_entropy_with_logits(logits, batch.dones.flatten().float())
            self.heads_optimizer.zero_grad()
            loss.backward()
            self.heads_optimizer.step()

    # save / load: DynaArchiveMixin (archive.py); imagination: BranchingMixin (branching.py)

"""The Dyna of every SAC-family agent: a world model refit on the replay buffer, imagined rollouts, mixed batches.

:class:`DynaMixin` holds all of it; :mod:`sb3_achgn.dyna.dyna` puts it in front of SB3's SAC (``ACHGNDyna``) and
sb3-contrib's CrossQ and TQC (``ACHGNDynaCrossQ``, ``ACHGNDynaTQC``), each a class of a few lines.
"""

from __future__ import annotations

import inspect
import io
import json
import math
import pathlib
import zipfile
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.save_util import recursive_getattr
from stable_baselines3.common.type_aliases import MaybeCallback
from torch.nn import functional as F

from sb3_achgn.data.dataset import Windows
from sb3_achgn.dyna.imagination import (
    ImaginedRollout,
    MixedSampler,
    ModelEnv,
    RewardHead,
    TerminationHead,
    TransitionFn,
    extend_buffer,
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
HorizonSchedule = int | Sequence[int] | Callable[[float], int]
"""An int; MBPO's ``[start, end, h_min, h_max]`` (h_min until ``start`` environment steps, then linear to h_max at
``end``); or a function of the remaining progress (1 -> 0), as SB3's schedules are."""


MODEL_MAX_HOLDOUT = 1000
"""The most held-out windows of a refit (MBPO holds out at most 5000 transitions)."""


class WorldModelMismatchError(ValueError):
    """An archive whose world model is not the one asked for, or an archive of another algorithm."""


def horizon_at(schedule: HorizonSchedule, num_timesteps: int, progress_remaining: float) -> int:
    """The rollout horizon a schedule gives now (see :data:`HorizonSchedule`)."""
    if callable(schedule):
        horizon = int(schedule(progress_remaining))
    elif isinstance(schedule, int | np.integer):
        horizon = int(schedule)
    else:
        start, end, h_min, h_max = schedule
        fraction = min(max((num_timesteps - start) / max(end - start, 1), 0.0), 1.0)
        horizon = int(h_min + fraction * (h_max - h_min))
    if horizon < 1:
        raise ValueError(f"the rollout-horizon schedule gave {horizon}; it must give at least 1")
    return horizon


def largest_horizon(schedule: HorizonSchedule) -> int:
    """The longest horizon a schedule gives (a callable: over 101 points of the progress), to size the buffer."""
    if callable(schedule):
        return max(horizon_at(schedule, 0, progress) for progress in np.linspace(1.0, 0.0, 101))
    if isinstance(schedule, int | np.integer):
        return int(schedule)
    return int(schedule[3])


def check_horizon_schedule(schedule: Any) -> None:
    """Refuse a horizon that is not an int >= 1, a ``[start, end, h_min, h_max]`` or a callable."""
    if callable(schedule):
        return
    if isinstance(schedule, int | np.integer) and not isinstance(schedule, bool):
        if schedule < 1:
            raise ValueError(f"rollout_horizon must be at least 1, got {schedule}")
        return
    if isinstance(schedule, Sequence) and len(schedule) == 4 and all(isinstance(v, int | np.integer) for v in schedule):
        start, end, h_min, h_max = schedule
        if not (0 <= start <= end and 1 <= h_min <= h_max):
            raise ValueError(
                f"rollout_horizon [start, end, h_min, h_max] needs 0 <= start <= end and 1 <= h_min <= h_max, "
                f"got {list(schedule)}"
            )
        return
    raise ValueError(
        f"rollout_horizon must be an int >= 1, MBPO's [start, end, h_min, h_max] (environment steps, horizons) or "
        f"a function of the remaining progress; got {schedule!r}"
    )


class DynaMixin:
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
        self._check_keywords()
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

    def _check_keywords(self) -> None:
        """Refuse keywords that would silently do something else than asked, naming the fix."""
        at_least_one = {
            "model_train_freq": self.model_train_freq, "model_gradient_steps": self.model_gradient_steps,
            "model_batch_size": self.model_batch_size, "model_window": self.model_window,
            "model_eval_every": self.model_eval_every, "model_max_windows": self.model_max_windows,
            "rollout_freq": self.rollout_freq, "branches_per_step": self.branches_per_step,
            "imagined_buffer_steps": self.imagined_buffer_steps, "ensemble_size": self.ensemble_size,
        }  # fmt: skip
        for name, value in at_least_one.items():
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{name} must be an integer of at least 1, got {value!r}")
        for name, value in {
            "model_learning_starts": self.model_learning_starts,
            "model_patience": self.model_patience,
        }.items():
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
                raise ValueError(f"{name} must be an integer of at least 0, got {value!r}")
        if not 1 <= self.n_elites <= self.ensemble_size:
            raise ValueError(f"n_elites must be in [1, ensemble_size={self.ensemble_size}], got {self.n_elites}")
        if self.world_model_class is not None and self.ensemble_size > 1:
            raise ValueError(
                f"an ensemble is built from a registered world model name, not the class {self.world_model_name}: "
                "register it (sb3_achgn.world_models.registry.register_world_model) or pass ensemble_size=1"
            )
        if not 0.0 <= self.real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1], got {self.real_ratio}")
        if not 0.0 < self.model_holdout_fraction < 1.0:
            raise ValueError(f"model_holdout_fraction must be in (0, 1), got {self.model_holdout_fraction}")
        if not (isinstance(self.clip_sigma, int | float) and self.clip_sigma > 0 and math.isfinite(self.clip_sigma)):
            raise ValueError(f"clip_sigma must be a positive number of standard deviations, got {self.clip_sigma!r}")
        if self.max_disagreement is not None and not self.max_disagreement > 0:
            raise ValueError(f"max_disagreement must be positive (or None: never stop), got {self.max_disagreement}")
        check_horizon_schedule(self.rollout_horizon)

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

    def _to_env_action(self, action: th.Tensor) -> th.Tensor:
        """Actions in [-1, 1] (the buffer's) to the env's units, in torch (``policy.unscale_action``)."""
        low = th.as_tensor(self.action_space.low, dtype=action.dtype, device=action.device)
        high = th.as_tensor(self.action_space.high, dtype=action.dtype, device=action.device)
        return low + 0.5 * (action + 1.0) * (high - low)

    def _imagined_reward(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        if self.reward_source == "learned":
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
            return (self.termination_head(next_obs.float()) > 0).float()
        return th.zeros(len(obs), device=obs.device)

    # -- save / load ---------------------------------------------------------------------------------------------
    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "world_model", "world_model_trainer", "reward_head", "termination_head", "heads_optimizer",
            "imagined_buffer", "model_env", "_model_rng", "_elite_generator", "_physics_spec", "_task",
        ]  # fmt: skip

    def save(self, path: str | pathlib.Path | io.BufferedIOBase, exclude: Any = None, include: Any = None) -> None:
        """SB3's archive, which the base agent's ``load`` (``SAC.load``, ``CrossQ.load``) reads too, and the model.

        The world model, its optimizer and the learned heads go into ``achgn_dyna_world_model.pt`` inside the zip,
        not among SB3's ``.pth`` parameters: SB3's loader ignores that member, so the plain agent (rl_zoo3's
        ``enjoy --algo sac``, a deployment) can load a Dyna agent's actor and critics.
        """
        super().save(path, exclude=exclude, include=include)
        buffer = io.BytesIO()
        th.save({name: recursive_getattr(self, name).state_dict() for name in WORLD_MODEL_STATE}, buffer)
        target = _zip_path(path, "w") if isinstance(path, str | pathlib.Path) else path
        if not isinstance(target, pathlib.Path):
            target.seek(0)
        with zipfile.ZipFile(target, "a") as archive:
            archive.writestr(WORLD_MODEL_MEMBER, buffer.getvalue())

    @classmethod
    def load(  # type: ignore[override]
        cls, path: str | pathlib.Path | io.BufferedIOBase, env: Any = None, device: th.device | str = "auto", **kwargs
    ) -> Any:
        """SB3's ``load``, with its world model rebuilt from the archive alone (``env`` is optional).

        Raises :class:`WorldModelMismatchError` for an archive of another algorithm (plain SAC, or another Dyna
        agent: an ACHGNDyna archive read by ``ACHGNDynaCrossQ``) and when asked for another world model than the
        archive's.
        """
        source = _zip_path(path, "r") if isinstance(path, str | pathlib.Path) else path
        if not isinstance(source, pathlib.Path):
            source.seek(0)
        with zipfile.ZipFile(source) as archive:
            names = archive.namelist()
            state_bytes = archive.read(WORLD_MODEL_MEMBER) if WORLD_MODEL_MEMBER in names else None
            # SB3's "data" member, as JSON only (its cloudpickled values are left for `super().load` to read)
            data = json.loads(archive.read("data")) if "data" in names else {}
        if "_model_setting" not in data or state_bytes is None:
            algorithm = data.get("policy_class", {}).get(":type:", "unknown") if data else "no data"
            raise WorldModelMismatchError(
                f"{path} is not an archive of a Dyna agent (it holds no world model; policy: {algorithm}): load it "
                f"with its own class (stable_baselines3.SAC.load, sb3_contrib.CrossQ.load, ...), or train a "
                f"{cls.__name__}"
            )
        saved_by = data.get("dyna_agent", "ACHGNDyna")  # archives from before the mixin are ACHGNDyna's
        if saved_by != cls.__name__:
            raise WorldModelMismatchError(
                f"{path} was saved by {saved_by}, not {cls.__name__}: load it with {saved_by}.load (its actor and "
                "critics are another agent's)"
            )
        asked = kwargs.pop("world_model", None)
        if asked is not None:
            name = asked if isinstance(asked, str) else asked.__name__
            if data.get("world_model_name") != name:
                raise WorldModelMismatchError(
                    f"{path} holds a {cls.__name__} with world model {data.get('world_model_name')!r}, not {name!r}; "
                    "load it without world_model= (or with the same one), or train a new agent"
                )
        if not isinstance(source, pathlib.Path):
            source.seek(0)
        model = super().load(  # type: ignore[misc]
            source, env=env, device=device, **kwargs
        )
        state = th.load(io.BytesIO(state_bytes), map_location=model.device, weights_only=True)
        for name in WORLD_MODEL_STATE:
            try:
                recursive_getattr(model, name).load_state_dict(state[name])
            except (KeyError, RuntimeError, ValueError) as error:
                raise WorldModelMismatchError(
                    f"{path}: the saved {name} does not fit the {data.get('world_model_name')!r} world model its "
                    f"settings rebuild ({error}); it was saved by another version of sb3-achgn: train a new agent"
                ) from error
        return model


WORLD_MODEL_MEMBER = "achgn_dyna_world_model.pt"
"""The zip member holding the world model's state (not a ``.pth``: SB3's loader takes every ``.pth`` for its own)."""
WORLD_MODEL_STATE = (
    "world_model",
    "world_model_trainer.optimizer",
    "reward_head",
    "termination_head",
    "heads_optimizer",
)
"""What that member holds: the attributes whose ``state_dict`` it stores."""


def _zip_path(path: str | pathlib.Path, mode: str) -> pathlib.Path:
    """The file SB3's ``save`` writes (``.zip`` added where the name has no suffix) or ``load`` reads."""
    path = pathlib.Path(path)
    if mode == "w":
        return path if path.suffix else path.with_suffix(".zip")
    return path if path.exists() or path.suffix == ".zip" else path.with_suffix(".zip")

"""ACHGNDyna: SB3's SAC with a world model trained on its replay buffer and imagined short rollouts (Dyna / MBPO)."""

from __future__ import annotations

import io
import pathlib
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.save_util import load_from_zip_file
from torch.nn import functional as F

from sb3_achgn.dyna.imagination import MixedSampler, RewardHead, TerminationHead, extend_buffer
from sb3_achgn.dyna.windows import sample_buffer_windows
from sb3_achgn.envs.registration import resolve_env_id
from sb3_achgn.world_models import (
    TrainingDivergedError,
    WorldModel,
    WorldModelTrainer,
    check_spaces,
    evaluate,
    make_world_model,
)

RewardFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]
TerminationFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]


class WorldModelMismatchError(ValueError):
    """An archive whose world model is not the one asked for."""


class ACHGNDyna(SAC):
    """Soft Actor-Critic with an AC-HGN world model (Dyna / MBPO: Janner et al. 2019, "When to trust your model").

    SAC's own ``train()`` updates the actor and critics; before it, when due, the world model is trained on
    windows of the replay buffer and short imagined rollouts, branched from real states with the current
    (stochastic) actor, fill a second buffer. SAC's batches then mix the two by ``real_ratio``
    (:class:`MixedSampler`), so every SAC option and fix applies unchanged. The world model sees actions as SAC's
    buffer stores them (rescaled to [-1, 1]).

    Rewards of imagined transitions come from the environment's batched reward function where it offers one (the
    seven sb3_achgn systems do: ``physics_spec.reward``), else ``reward_fn``, else a learned reward head.
    Terminations: ``termination_fn`` if given; else never while the buffer holds no termination (envs that
    only truncate); else a learned termination head. ``self.reward_source`` and ``self.termination_source`` say
    which is used. Imagined states that are not finite, or beyond ``clip_sigma`` standard deviations of the real
    observations, are dropped and counted (``dyna/dropped_fraction``); nothing is clipped.

    Every keyword of :class:`stable_baselines3.SAC`, plus:

    :param world_model: a registry name (``"achgn"``, ``"achgn_star"``, ``"dnn"``, ``"lnn"``, ``"hgn"``, ...) or a
        :class:`WorldModel` subclass.
    :param world_model_kwargs: keyword arguments of the world model.
    :param model_train_freq: environment steps between world-model refits (and imagination refreshes).
    :param model_gradient_steps: world-model gradient steps per refit.
    :param model_batch_size: windows per world-model gradient step.
    :param model_window: steps per training window (the unroll trained through).
    :param model_learning_starts: environment steps before the first refit.
    :param model_learning_rate: world-model learning rate (None: the model's recommended one).
    :param rollout_horizon: imagined steps per branch: an int, or a function of the remaining progress (1 -> 0).
    :param rollout_batch_size: branch points per refresh.
    :param model_buffer_size: refreshes of imagined data kept.
    :param real_ratio: fraction of real transitions in each SAC batch.
    :param reward_fn: ``(obs, action, next_obs) -> reward`` for batches of torch tensors, if the env has none.
    :param termination_fn: ``(obs, action, next_obs) -> terminated`` (bool or 0/1) for batches of torch tensors.
    :param clip_sigma: imagined observations further than this many standard deviations of the real ones are dropped.
    """

    def __init__(
        self,
        policy: str | type,
        env: gym.Env | Any | str,
        learning_rate: float | Callable[[float], float] = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: Any = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        world_model: str | type[WorldModel] = "achgn",
        world_model_kwargs: dict[str, Any] | None = None,
        model_train_freq: int = 250,
        model_gradient_steps: int = 100,
        model_batch_size: int = 64,
        model_window: int = 16,
        model_learning_starts: int = 1000,
        model_learning_rate: float | None = None,
        rollout_horizon: int | Callable[[float], int] = 1,
        rollout_batch_size: int = 400,
        model_buffer_size: int = 5,
        real_ratio: float = 0.5,
        reward_fn: RewardFn | None = None,
        termination_fn: TerminationFn | None = None,
        clip_sigma: float = 10.0,
        _init_setup_model: bool = True,
    ) -> None:
        if isinstance(env, str):
            env = resolve_env_id(env)  # the seven systems' short names work here too
        if env is not None:  # None when SB3's `load` rebuilds the agent: the spaces come from the archive
            spaces_of = gym.make(env) if isinstance(env, str) else env
            check_spaces(spaces_of.observation_space, spaces_of.action_space)
        if not 0.0 <= real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1], got {real_ratio}")
        self.world_model_name = world_model if isinstance(world_model, str) else world_model.__name__
        self.world_model_class = None if isinstance(world_model, str) else world_model
        self.world_model_kwargs = dict(world_model_kwargs or {})
        self.model_train_freq, self.model_gradient_steps = model_train_freq, model_gradient_steps
        self.model_batch_size, self.model_window = model_batch_size, model_window
        self.model_learning_starts, self.model_learning_rate = model_learning_starts, model_learning_rate
        self.rollout_horizon, self.rollout_batch_size = rollout_horizon, rollout_batch_size
        self.model_buffer_size, self.real_ratio, self.clip_sigma = model_buffer_size, real_ratio, clip_sigma
        self.reward_fn, self.termination_fn = reward_fn, termination_fn
        self.world_model_failures = 0
        self._last_model_train = 0
        super().__init__(
            policy, env, learning_rate=learning_rate, buffer_size=buffer_size, learning_starts=learning_starts,
            batch_size=batch_size, tau=tau, gamma=gamma, train_freq=train_freq, gradient_steps=gradient_steps,
            action_noise=action_noise, replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs, optimize_memory_usage=optimize_memory_usage, n_steps=n_steps,
            ent_coef=ent_coef, target_update_interval=target_update_interval, target_entropy=target_entropy,
            use_sde=use_sde, sde_sample_freq=sde_sample_freq, use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size, tensorboard_log=tensorboard_log, policy_kwargs=policy_kwargs,
            verbose=verbose, seed=seed, device=device, _init_setup_model=False,
        )  # fmt: skip
        if _init_setup_model:
            self._setup_model()

    # -- set-up --------------------------------------------------------------------------------------------------
    def _env_attr(self, name: str) -> Any:
        if self.env is None:
            return None
        try:
            return self.env.get_attr(name, 0)[0]
        except AttributeError:
            return None

    def _setup_model(self) -> None:
        super()._setup_model()
        obs_dim, act_dim = check_spaces(self.observation_space, self.action_space)
        spec = self._env_attr("physics_spec")
        dt = float(self._env_attr("dt") or 1.0)
        if self.world_model_class is not None:
            model = self.world_model_class(obs_dim, act_dim, dt, physics_spec=spec, **self.world_model_kwargs)
        elif spec is not None:
            model = make_world_model(self.world_model_name, system=spec, **self.world_model_kwargs)
        else:
            model = make_world_model(
                self.world_model_name, obs_dim=obs_dim, act_dim=act_dim, dt=dt, **self.world_model_kwargs
            )
        self.world_model = model.to(self.device)
        self.world_model_trainer = WorldModelTrainer(
            self.world_model, gradient_steps=self.model_gradient_steps, batch_size=self.model_batch_size,
            learning_rate=self.model_learning_rate, progress_bar=False, device=str(self.device),
            seed=self.seed or 0, fit_normalization=False,
        )  # fmt: skip
        self.reward_head = RewardHead(obs_dim, act_dim).to(self.device)
        self.termination_head = TerminationHead(obs_dim).to(self.device)
        self.heads_optimizer = th.optim.Adam(
            [*self.reward_head.parameters(), *self.termination_head.parameters()], lr=1e-3
        )
        self.reward_source = "env" if spec is not None else ("reward_fn" if self.reward_fn else "learned")
        self._physics_spec = spec
        max_horizon = max(self._horizon(p) for p in np.linspace(0.0, 1.0, 101))
        self.imagined_buffer = ReplayBuffer(
            max(1, self.rollout_batch_size * max_horizon * self.model_buffer_size),
            self.observation_space, self.action_space, device=self.device, n_envs=1,
            handle_timeout_termination=False,
        )  # fmt: skip
        self._model_rng = np.random.default_rng(self.seed)
        if self.verbose:
            print(f"ACHGNDyna: world model {self.world_model_name}; imagined rewards from {self.reward_source}")

    @property
    def termination_source(self) -> str:
        if self.termination_fn is not None:
            return "termination_fn"
        return "learned" if self._buffer_has_terminations() else "never"

    def _buffer_has_terminations(self) -> bool:
        buffer = self.replay_buffer
        if buffer is None or buffer.size() == 0:
            return False
        stored = slice(None) if buffer.full else slice(0, buffer.pos)
        timeouts = buffer.timeouts[stored] if buffer.handle_timeout_termination else 0.0
        return bool(np.any(buffer.dones[stored] * (1 - timeouts) > 0.5))

    def _horizon(self, progress_remaining: float) -> int:
        horizon = self.rollout_horizon
        return max(1, int(horizon(progress_remaining) if callable(horizon) else horizon))

    # -- training ------------------------------------------------------------------------------------------------
    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        due = self.num_timesteps - self._last_model_train >= self.model_train_freq
        if self.num_timesteps >= self.model_learning_starts and due:
            self._last_model_train = self.num_timesteps
            if self._train_world_model():
                self._imagine()
        real = self.replay_buffer
        self.replay_buffer = MixedSampler(real, self.imagined_buffer, self.real_ratio)  # type: ignore[assignment]
        try:
            super().train(gradient_steps, batch_size)
        finally:
            self.replay_buffer = real

    def _train_world_model(self) -> bool:
        """Refit the world model (and the heads) on replay windows; False if there is nothing to train on yet."""
        buffer = self.replay_buffer
        try:
            validation = sample_buffer_windows(buffer, 256, self.model_window, self._model_rng)
        except ValueError:
            return False
        stored = slice(None) if buffer.full else slice(0, buffer.pos)
        obs = th.as_tensor(buffer.observations[stored].reshape(-1, buffer.obs_shape[0]), dtype=th.float32)
        act = th.as_tensor(buffer.actions[stored].reshape(-1, buffer.action_dim), dtype=th.float32)
        self.world_model.set_normalization(obs, act)
        metrics: dict[str, float] = {}
        try:
            for _ in range(self.model_gradient_steps):
                windows = sample_buffer_windows(buffer, self.model_batch_size, self.model_window, self._model_rng)
                step = self.world_model_trainer.train_step(
                    th.as_tensor(windows.observations, dtype=th.float32, device=self.device),
                    th.as_tensor(windows.actions, dtype=th.float32, device=self.device),
                )
                metrics = step or metrics
                self._train_heads()
        except TrainingDivergedError as error:
            self.world_model_failures += 1
            self.logger.record("world_model/diverged", self.world_model_failures)
            if self.verbose:
                print(f"ACHGNDyna: world-model training diverged, keeping the last good model ({error})")
        for key, value in metrics.items():
            self.logger.record(f"world_model/{key}", value)
        self.logger.record("world_model/nonfinite_steps", self.world_model_trainer.nonfinite_steps)
        self.logger.record("world_model/replay_mae", evaluate(self.world_model, validation).mae)
        return True

    def _train_heads(self) -> None:
        """One step of the learned reward and termination heads on real transitions, where they are used."""
        learn_reward, learn_done = self.reward_source == "learned", self.termination_source == "learned"
        if not (learn_reward or learn_done):
            return
        # Raw (unnormalized) transitions, as the world model sees them; dones exclude timeouts.
        batch = self.replay_buffer.sample(self.model_batch_size * self.model_window)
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

    @th.no_grad()
    def _imagine(self) -> None:
        """Branch ``rollout_batch_size`` rollouts from real states and store their transitions."""
        horizon = self._horizon(self._current_progress_remaining)
        real = self.replay_buffer.sample(self.rollout_batch_size)
        obs = real.observations.float()
        mean, std = self.world_model.obs_mean, self.world_model.obs_std
        latent = self.world_model.encode(obs[:, None])
        offset = self.world_model.decoding_offset(obs, latent)  # delta decoding predicts changes since the branch
        alive = th.ones(len(obs), dtype=th.bool, device=obs.device)
        stored = dropped = 0
        for _ in range(horizon):
            action, _ = self.actor.action_log_prob(obs)
            latent = self.world_model.step(latent, action)
            next_obs = self.world_model.decode(latent) + offset
            ok = th.isfinite(next_obs).all(-1) & ((next_obs - mean).abs() <= self.clip_sigma * std).all(-1)
            dropped += int((alive & ~ok).sum())
            alive = alive & ok
            if not alive.any():
                break
            env_action = th.as_tensor(self.policy.unscale_action(action.cpu().numpy()), device=obs.device)
            reward = self._imagined_reward(obs, env_action, action, next_obs)
            done = self._imagined_done(obs, env_action, next_obs)
            keep = alive.cpu().numpy()
            extend_buffer(
                self.imagined_buffer, obs.cpu().numpy()[keep], next_obs.cpu().numpy()[keep],
                action.cpu().numpy()[keep], reward.cpu().numpy()[keep], done.cpu().numpy()[keep],
            )  # fmt: skip
            stored += int(keep.sum())
            alive = alive & (done < 0.5)
            obs = th.where(alive[:, None], next_obs, obs)
        self.logger.record("dyna/imagined_transitions", stored)
        self.logger.record("dyna/horizon", horizon)
        self.logger.record("dyna/dropped_fraction", dropped / max(1, dropped + stored))
        self.logger.record("dyna/imagined_buffer_size", self.imagined_buffer.size())

    def _imagined_reward(self, obs: th.Tensor, env_action: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> Any:
        if self.reward_source == "env":
            return self._physics_spec.reward(obs.double(), env_action.double(), next_obs.double()).float()
        if self.reward_source == "reward_fn":
            return th.as_tensor(self.reward_fn(obs, env_action, next_obs), dtype=th.float32)
        return self.reward_head(obs, action, next_obs)

    def _imagined_done(self, obs: th.Tensor, env_action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        source = self.termination_source
        if source == "termination_fn":
            return th.as_tensor(self.termination_fn(obs, env_action, next_obs), dtype=th.float32)
        if source == "learned":
            return (self.termination_head(next_obs) > 0).float()
        return th.zeros(len(obs), device=obs.device)

    # -- save / load ---------------------------------------------------------------------------------------------
    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "world_model", "world_model_trainer", "reward_head", "termination_head", "heads_optimizer",
            "imagined_buffer", "_model_rng", "_physics_spec",
        ]  # fmt: skip

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        extra = ["world_model", "world_model_trainer.optimizer", "reward_head", "termination_head", "heads_optimizer"]
        return [*state_dicts, *extra], variables

    @classmethod
    def load(  # type: ignore[override]
        cls, path: str | pathlib.Path | io.BufferedIOBase, env: Any = None, device: th.device | str = "auto", **kwargs
    ) -> ACHGNDyna:
        """SB3's ``load``; asking for another world model than the archive's raises :class:`WorldModelMismatchError`."""
        asked = kwargs.get("world_model")
        if asked is not None:
            data, _, _ = load_from_zip_file(path, device="cpu", load_data=True)
            saved = data.get("world_model_name") if data else None
            name = asked if isinstance(asked, str) else asked.__name__
            if saved != name:
                raise WorldModelMismatchError(
                    f"{path} holds an ACHGNDyna with world model {saved!r}, not {name!r}; load it without "
                    "world_model= (or with the same one), or train a new agent"
                )
            kwargs.pop("world_model")
        return super().load(path, env=env, device=device, **kwargs)  # type: ignore[return-value]

"""ACHGNDreamer: the AC-HGN paper's RL learner, an actor and a value trained on rollouts inside the world model.

    ACHGNDreamer("MlpPolicy", "pendulum").learn(100_000)  # AC-HGN in the pendulum's coordinates

The learner of Ramesh & Ravindran (2023, "Physics-informed model-based reinforcement learning"), which the AC-HGN
paper (L4DC 2025) plugs its model into, as an SB3 off-policy algorithm (docs/dreamer.md). The world model is refit on
the replay buffer (:class:`~sb3_achgn.dyna.model_based.WorldModelMixin`, as the Dyna agents do); each behaviour
update rolls the tanh-Gaussian actor out for ``imagination_horizon`` steps inside it from ``batch_size`` replay
states (:func:`~sb3_achgn.dreamer.imagination.imagine`), and backpropagates the imagined λ-return through the model
and the reward into the actor (Dreamer: Hafner et al., 2020).
"""

from __future__ import annotations

import math
import warnings
from contextlib import contextmanager
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from torch import nn

from sb3_achgn.dreamer.imagination import imagine, lambda_returns
from sb3_achgn.dreamer.policy import DreamerPolicy
from sb3_achgn.dyna.keywords import check_integers, check_positive, is_number
from sb3_achgn.dyna.model_based import WorldModelMixin
from sb3_achgn.world_models import WorldModel
from sb3_achgn.world_models.pixels import PIXEL_WORLD_MODELS


@contextmanager
def frozen(*modules: nn.Module):
    """Modules in evaluation mode with ``requires_grad`` off, as they were after: gradients pass through, not into."""
    modes = [module.training for module in modules]
    flags = [[parameter.requires_grad for parameter in module.parameters()] for module in modules]
    for module in modules:
        module.eval()
        module.requires_grad_(False)
    try:
        yield
    finally:
        for module, mode, module_flags in zip(modules, modes, flags, strict=True):
            module.train(mode)
            for parameter, flag in zip(module.parameters(), module_flags, strict=True):
                parameter.requires_grad_(flag)


SATURATED = 0.95
"""An action component counts as saturated (``dreamer/action_saturation``) where ``|tanh(mu)|`` exceeds this: the
tanh's slope there is below 0.1, so the value's gradient barely reaches the actor's mean."""
BEHAVIOUR_LOGS = (
    "actor_loss", "critic_loss", "imagined_return", "imagined_reward", "value", "actor_log_std", "actor_mean_abs",
    "action_saturation",
)  # fmt: skip
"""What each behaviour update logs (``dreamer/<name>``, the mean over the updates since the last dump): the losses,
the start states' imagined λ-return, the mean imagined reward, the critic's V(s_0), the actor's mean log sigma, its mean
|μ| before the tanh and the fraction of saturated action components on the start states (a runaway |μ| is the dead
actor of docs/dreamer.md, "Why the Dreamer fell back")."""


class DreamerLearner(OffPolicyAlgorithm):
    """The behaviour learning of :class:`ACHGNDreamer` on SB3's off-policy machinery (its keywords, without the
    world model's). SB3 collects ``train_freq`` steps, then ``train`` runs ``gradient_steps`` behaviour updates."""

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": DreamerPolicy}
    policy: DreamerPolicy

    def __init__(
        self,
        policy: str | type[DreamerPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 100_000,
        learning_starts: int = 10_000,
        batch_size: int = 64,
        gamma: float = 0.99,
        return_lambda: float = 0.95,
        imagination_horizon: int = 16,
        entropy_coef: float = 1e-4,
        target_update_interval: int = 100,
        max_grad_norm: float = 100.0,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        device: th.device | str = "auto",
        seed: int | None = None,
        _init_setup_model: bool = True,
    ) -> None:
        super().__init__(
            policy, env, learning_rate, buffer_size, learning_starts, batch_size, tau=1.0, gamma=gamma,
            train_freq=train_freq, gradient_steps=gradient_steps, action_noise=action_noise,
            replay_buffer_class=replay_buffer_class, replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage, policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size, tensorboard_log=tensorboard_log, verbose=verbose, device=device,
            seed=seed, sde_support=False, supported_action_spaces=(gym.spaces.Box,),
        )  # fmt: skip
        self.return_lambda, self.imagination_horizon = return_lambda, imagination_horizon
        self.entropy_coef, self.target_update_interval = entropy_coef, target_update_interval
        self.max_grad_norm = max_grad_norm
        _check_learner_keywords(self)
        self.nonfinite_updates = 0
        """Behaviour updates skipped because a loss or a gradient was not finite."""
        self.nonfinite_rows = 0
        """Start states dropped from their behaviour update because their imagined trajectory was not finite."""
        self._warned_nonfinite_rows = False
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        super()._setup_model()
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "actor", "critic", "critic_target"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "actor.optimizer", "critic.optimizer"], []


class ACHGNDreamer(WorldModelMixin, DreamerLearner):
    """The AC-HGN paper's RL learner (Ramesh & Ravindran 2023): behaviour learned by backpropagation through the
    world model. Every number of the reference is a keyword, with its value as the default.

    - The first ``learning_starts`` steps (10 episodes of the paper's systems: K = 10) act uniformly at random; the
      replay buffer holds ``buffer_size`` = 1e5 transitions.
    - World model: refit every ``model_train_freq`` = 1000 steps (an episode) with ``model_gradient_steps`` = 1e4
      updates of ``model_batch_size`` = 64 windows (10 per environment step on average, the reference's N1/1000),
      without early stopping (``model_patience`` 0; ``model_refit_patience`` None: the same for every refit); a
      single model (``ensemble_size`` 1). Every other world-model keyword is
      :class:`~sb3_achgn.dyna.model_based.WorldModelMixin`'s.
    - Behaviour: ``gradient_steps`` updates every ``train_freq`` steps (1 and 1: the reference's N2/1000 = 1 per step
      on average). Each takes ``batch_size`` = 64 replay states, imagines ``imagination_horizon`` = 16 steps with the
      reparameterised actor, rewards from the env's reward function where known (else a closed form or a learned
      head, as the Dyna's), and computes λ-returns (``gamma`` 0.99, ``return_lambda`` 0.95) bootstrapped with the
      target critic V'. Critic loss ½ Σ_t (V(s_t) - sg(V_λ(s_t)))²; actor loss -Σ_t (V_λ(s_t) - η log π(a_t|s_t)),
      η = ``entropy_coef`` 1e-4, gradients through the model and the reward into the actor only (the model, reward
      head and target critic are frozen); both averaged over the batch. AdamW (``learning_rate`` 3e-4), gradient
      norms clipped at ``max_grad_norm`` = 100. A start state whose imagined trajectory is not finite (a state,
      reward, termination or value) is dropped from its update and counted (``nonfinite_rows``,
      ``dreamer/nonfinite_rows``); an update whose loss or gradient is still not finite is skipped and counted
      (``nonfinite_updates``, ``dreamer/nonfinite_updates``). V' is hard-copied from V every
      ``target_update_interval`` = 100 updates.
    - Evaluation (``predict(deterministic=True)``) acts with tanh(μ).

    Where an imagined transition terminates (the task's termination function or the learned head), the return is
    cut there (c_t = 0) and later steps carry no weight in either loss. No behaviour update runs before the first
    refit. Under ``VecNormalize`` the model sees raw observations and the actor and critic normalized ones.

    :param world_model: a registry name (``"achgn"``, ``"achgn_star"``, ``"dnn"``, ``"lnn"``, ...) or a
        :class:`WorldModel` subclass; with ``ensemble_size`` > 1, each imagined trajectory follows a random elite.
        None (the default): the best measured AC-HGN form for the task, as for the Dyna agents
        (:func:`~sb3_achgn.world_models.registry.default_world_model`: ``achgn_coords`` where the task has
        coordinates, with ``metric_floor=0.01`` on a cart, ``achgn_mech`` on a MuJoCo task with an observation
        layout, else ``achgn`` with a warning).
    :param model_learning_starts: environment steps before the first refit (None: ``learning_starts``).
    :param model_min_window: where no window of ``model_window`` steps could be cut for ``model_train_freq`` steps
        (a task whose early episodes are shorter, as random InvertedPendulum-v5 episodes of about 5 steps), a refit
        trains on the longest windows it can cut, down to this many steps (2: within episodes of any length >= 2;
        ``world_model/window`` logs the window used); None: the refit waits for ``model_window``-step windows.
    :param kwargs: :class:`DreamerLearner`'s keywords (above) and the other world-model keywords.
    """

    def __init__(
        self,
        policy: str | type[DreamerPolicy],
        env: gym.Env | Any | str,
        *,
        world_model: str | type[WorldModel] | None = None,
        learning_starts: int = 10_000,
        ensemble_size: int = 1,
        n_elites: int = 1,
        model_train_freq: int = 1000,
        model_gradient_steps: int = 10_000,
        model_patience: int = 0,
        model_refit_patience: int | None = None,
        model_learning_starts: int | None = None,
        model_min_window: int | None = 2,
        **kwargs: Any,
    ) -> None:
        check_integers({"learning_starts": learning_starts}, 0)  # before model_learning_starts takes its value
        if isinstance(world_model, str) and world_model in PIXEL_WORLD_MODELS:
            raise ValueError(
                f"ACHGNDreamer trains its actor through a state world model, not {world_model!r}: its actor and "
                "critic are MLPs on state vectors. On frames use ACHGNDyna('CnnPolicy', make_pixel_env(...), "
                f"world_model={world_model!r}, ensemble_size=1, n_elites=1)."
            )
        super().__init__(
            policy, env, world_model=world_model, learning_starts=learning_starts, ensemble_size=ensemble_size,
            n_elites=n_elites, model_train_freq=model_train_freq, model_gradient_steps=model_gradient_steps,
            model_patience=model_patience, model_refit_patience=model_refit_patience,
            model_learning_starts=learning_starts if model_learning_starts is None else model_learning_starts,
            model_min_window=model_min_window, **kwargs,
        )  # fmt: skip

    def _check_keywords(self) -> None:
        super()._check_keywords()
        _check_learner_keywords(self)

    # -- training ------------------------------------------------------------------------------------------------
    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """Refit the world model when due, then ``gradient_steps`` behaviour updates (none before the first refit)."""
        if self._refit_due() and self._refit():
            self._last_model_train = self.num_timesteps
        if self.last_refit is None:
            return
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        logs: dict[str, list[float]] = {key: [] for key in BEHAVIOUR_LOGS}
        for _ in range(gradient_steps):
            # Raw observations (no VecNormalize): the world model's units.
            start = self.replay_buffer.sample(batch_size).observations
            for key, value in self.behaviour_update(start).items():
                logs[key].append(value)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("dreamer/nonfinite_updates", self.nonfinite_updates)
        self.logger.record("dreamer/nonfinite_rows", self.nonfinite_rows)
        for key, values in logs.items():
            if values:
                self.logger.record(f"dreamer/{key}", float(np.mean(values)))

    def _policy_input(self, obs: th.Tensor) -> th.Tensor:
        """Observations as the actor and critic see them: normalized under ``VecNormalize``, differentiably."""
        env = self._vec_normalize_env
        if env is None or not env.norm_obs:
            return obs.float()
        mean = th.as_tensor(env.obs_rms.mean, dtype=th.float32, device=obs.device)
        var = th.as_tensor(env.obs_rms.var, dtype=th.float32, device=obs.device)
        return ((obs.float() - mean) / th.sqrt(var + env.epsilon)).clamp(-env.clip_obs, env.clip_obs)

    def _act(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        finite = th.isfinite(obs).all(-1, keepdim=True)  # (B, 1)
        if not bool(finite.all()):
            # A prediction that blew up: the actor (whose Gaussian refuses NaN) acts on zeros there, while the NaN
            # state makes its row non-finite, and the row is dropped from the update (behaviour_update).
            obs = th.where(finite, obs, th.zeros_like(obs))
        return self.actor.action_log_prob(self._policy_input(obs))

    def behaviour_update(self, observations: th.Tensor) -> dict[str, float]:
        """One update of the actor and the critic from the start states ``observations (B, obs_dim)`` (raw).

        Returns the losses and the mean imagined λ-return of the start states; an empty dict if it was skipped as
        non-finite (nothing changes then). Rows (start states) whose imagined trajectory is not finite anywhere (a
        state, reward, termination, log-probability or value) are dropped and counted (``nonfinite_rows``): the
        update is computed again on the other rows from the same random state, so it is the update those rows
        alone would have made (a NaN row cannot be masked out of one backward pass: 0 * NaN is NaN).
        """
        random_state = self._random_state()
        losses = self._behaviour_losses(observations)
        finite_rows = losses[-1]
        if not bool(finite_rows.all()):
            dropped = int((~finite_rows).sum())
            self.nonfinite_rows += dropped
            if not self._warned_nonfinite_rows:
                self._warned_nonfinite_rows = True
                warnings.warn(
                    f"ACHGNDreamer: {dropped} of {len(finite_rows)} imagined trajectories were not finite (a state, "
                    "reward, termination or value); such rows are dropped from their update and counted "
                    "(dreamer/nonfinite_rows)",
                    stacklevel=2,
                )
            if finite_rows.any():
                self._set_random_state(random_state)
                observations = observations[finite_rows.to(observations.device)]
                losses = self._behaviour_losses(observations)
        actor_loss, critic_loss, returns, rewards, finite_rows = losses
        self.actor.optimizer.zero_grad(set_to_none=True)
        self.critic.optimizer.zero_grad(set_to_none=True)
        finite = bool(finite_rows.all() and th.isfinite(actor_loss) and th.isfinite(critic_loss))
        if finite:
            (actor_loss + critic_loss).backward()  # disjoint: the critic's loss sees detached states
            norms = [
                nn.utils.clip_grad_norm_(network.parameters(), self.max_grad_norm)
                for network in (self.actor, self.critic)
            ]
            finite = all(bool(th.isfinite(norm)) for norm in norms)
        if not finite:
            self.nonfinite_updates += 1
            self.actor.optimizer.zero_grad(set_to_none=True)
            self.critic.optimizer.zero_grad(set_to_none=True)
            return {}
        self.actor.optimizer.step()
        self.critic.optimizer.step()
        self._n_updates += 1
        if self._n_updates % self.target_update_interval == 0:
            self.critic_target.load_state_dict(self.critic.state_dict())
        with th.no_grad():
            start = self._policy_input(observations)
            mean, log_std, _ = self.actor.get_action_dist_params(start)
            value = self.critic(start)
        return {
            "actor_loss": float(actor_loss.detach()),
            "critic_loss": float(critic_loss.detach()),
            "imagined_return": float(returns[0].detach().mean()),
            "imagined_reward": float(rewards.detach().mean()),
            "value": float(value.mean()),
            "actor_log_std": float(log_std.mean()),
            "actor_mean_abs": float(mean.abs().mean()),
            "action_saturation": float((th.tanh(mean).abs() > SATURATED).float().mean()),
        }

    def _behaviour_losses(
        self, observations: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """``(actor_loss, critic_loss, returns (T, B), rewards (T, B), finite_rows (B,))`` of one imagination from
        ``observations``."""
        with frozen(self.world_model, self.reward_head, self.termination_head):
            trajectory = imagine(
                self.world_model, observations, self._act, self.imagination_horizon, self._elite_generator
            )
            states, actions = trajectory.states, trajectory.actions
            horizon, batch = actions.shape[:2]
            # (T, B, ...) -> (T * B, ...) for the reward and termination functions, back to (T, B)
            flat = (states[:-1].flatten(0, 1), actions.flatten(0, 1), states[1:].flatten(0, 1))
            rewards = self._imagined_reward(*flat).float().reshape(horizon, batch)
            continues = 1.0 - self._imagined_done(*flat).detach().float().reshape(horizon, batch)
        next_values = self.critic_target(self._policy_input(states[1:].flatten(0, 1))).reshape(horizon, batch)
        returns = lambda_returns(rewards, next_values, continues, self.gamma, self.return_lambda)  # (T, B)
        # w_t = c_0 ... c_{t-1}: a step after a termination carries no weight
        weights = th.cat([th.ones_like(continues[:1]), th.cumprod(continues, 0)[:-1]]).detach()
        actor_loss = -(weights * (returns - self.entropy_coef * trajectory.log_probs)).sum(0).mean()
        values = self.critic(self._policy_input(states[:-1].detach().flatten(0, 1))).reshape(horizon, batch)
        critic_loss = 0.5 * (weights * (values - returns.detach()) ** 2).sum(0).mean()
        # (T + 1, B, obs_dim) states and (T, B) terms -> (B,): the rows whose whole trajectory is finite
        finite_rows = th.isfinite(states).all(-1).all(0)
        for term in (rewards, continues, next_values, trajectory.log_probs, values):
            finite_rows = finite_rows & th.isfinite(term).all(0)
        return actor_loss, critic_loss, returns, rewards, finite_rows.detach()

    def _random_state(self) -> tuple[th.Tensor, th.Tensor | None, th.Tensor]:
        """The random state an imagination draws from: torch's (the actor's noise; CUDA's on a GPU) and the elites'."""
        cuda = th.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None
        return th.get_rng_state(), cuda, self._elite_generator.get_state()

    def _set_random_state(self, state: tuple[th.Tensor, th.Tensor | None, th.Tensor]) -> None:
        cpu, cuda, elites = state
        th.set_rng_state(cpu)
        if cuda is not None:
            th.cuda.set_rng_state(cuda, self.device)
        self._elite_generator.set_state(elites)


def _check_learner_keywords(agent: DreamerLearner) -> None:
    """Refuse behaviour-learning keywords that would silently do something else than asked, naming the fix."""
    check_integers(
        {name: getattr(agent, name) for name in ("imagination_horizon", "target_update_interval", "batch_size")}, 1
    )
    if not (is_number(agent.return_lambda) and 0.0 <= agent.return_lambda <= 1.0):
        raise ValueError(f"return_lambda must be in [0, 1] (0: one-step targets), got {agent.return_lambda}")
    if not (is_number(agent.gamma) and 0.0 < agent.gamma <= 1.0):
        raise ValueError(f"gamma must be in (0, 1], got {agent.gamma}")
    if not (is_number(agent.entropy_coef) and math.isfinite(agent.entropy_coef) and agent.entropy_coef >= 0.0):
        raise ValueError(f"entropy_coef must be a finite number of at least 0, got {agent.entropy_coef!r}")
    # inf would clip nothing while looking like a bound
    check_positive({"max_grad_norm": agent.max_grad_norm})

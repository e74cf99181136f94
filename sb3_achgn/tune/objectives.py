"""The two objectives a study can optimise: a world model's validation MAE, or ACHGNDyna's evaluation return.

Both report an intermediate value after every evaluation (``trial.report``) and stop when the pruner says so
(``optuna.TrialPruned``), as rl_zoo3's tuner does with its ``TrialEvalCallback``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import optuna
import torch as th
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv

from sb3_achgn.benchmarks.supervised import CpuPreset, PaperPreset, SmokePreset, SystemData, make_data
from sb3_achgn.dyna import ACHGNDyna
from sb3_achgn.tune.search_space import SearchSpace, world_model_entry
from sb3_achgn.tune.zoo import merge_kwargs
from sb3_achgn.world_models import TrainerConfig, TrainingDivergedError, WorldModelTrainer, make_world_model


@dataclass
class FastPreset(CpuPreset):
    """The tuner's default: a third of the cpu preset's data, 1000 gradient steps, validation every 100.

    Tuning never looks at the test windows (the supervised benchmark's job), so few are made. No early stopping:
    the pruner stops the hopeless trials.
    """

    train_trajectories: int = 100
    test_trajectories: int = 10
    test_windows: int = 200
    val_windows: int = 250
    gradient_steps: int = 1000
    eval_every: int = 100
    patience: int = 0


MAE_PRESETS: dict[str, type[CpuPreset]] = {
    "smoke": SmokePreset,
    "fast": FastPreset,
    "cpu": CpuPreset,
    "paper": PaperPreset,
}
"""``--preset`` for ``--objective mae``: the supervised benchmark's presets and the faster tuning one."""


@dataclass
class ReturnPreset:
    """``--objective return``: ACHGNDyna trained for 15k steps (as ``make run`` does), evaluated 5 times.

    The algorithm's fields left None take the zoo entry's value (``zoo_configs/achgn_dyna.yml``), else ACHGNDyna's
    default.
    """

    n_timesteps: int = 15_000
    """Environment steps of training per trial."""
    n_evaluations: int = 5
    """Evaluations per trial (each reported to the pruner), evenly spaced."""
    eval_episodes: int = 3
    """Deterministic episodes per evaluation."""
    max_episode_steps: int | None = None
    """Shorter episodes than the environment's (None: the environment's)."""
    learning_starts: int | None = None
    """SAC's learning_starts."""
    model_learning_starts: int | None = None
    """Environment steps before the first world-model refit."""
    model_train_freq: int | None = None
    """Environment steps between world-model refits."""
    model_gradient_steps: int | None = None
    """The most world-model gradient steps per refit."""
    branches_per_step: int | None = None
    """Imagined branches per environment step."""
    gradient_steps: int | None = None
    """SAC's updates per environment step."""
    ensemble_size: int | None = None
    """World-model ensemble members (``n_elites`` follows, up to 5)."""
    batch_size: int | None = None
    """SAC's batch size."""
    seed: int = 0
    """Seeds the agent and the environments of every trial alike."""


@dataclass
class SmokeReturnPreset(ReturnPreset):
    """Seconds: for tests."""

    n_timesteps: int = 300
    n_evaluations: int = 3
    eval_episodes: int = 1
    max_episode_steps: int | None = 50
    learning_starts: int | None = 50
    model_learning_starts: int | None = 100
    model_train_freq: int | None = 100
    model_gradient_steps: int | None = 5
    branches_per_step: int | None = 4
    gradient_steps: int | None = 1
    ensemble_size: int | None = 2
    batch_size: int | None = 32


RETURN_PRESETS: dict[str, type[ReturnPreset]] = {"smoke": SmokeReturnPreset, "fast": ReturnPreset}
"""``--preset`` for ``--objective return``."""


def suggest_world_model(
    trial: optuna.Trial, space: SearchSpace, base_kwargs: dict[str, Any]
) -> tuple[str, dict[str, Any]]:
    """Sample the trial's thresholds; record and return the world model they make (registry name, keywords)."""
    name, kwargs = world_model_entry(space.suggest(trial))
    trial.set_user_attr("world_model", name)
    return name, merge_kwargs(base_kwargs, kwargs)


class MAEObjective:
    """Validation MAE (open loop, 32 steps, raw units) of the world model a trial's thresholds make.

    The supervised protocol of :mod:`sb3_achgn.benchmarks.supervised` on one system: its data (made once, shared
    by all trials of this process), the same initialisation and batch seed in every trial, AdamW for the preset's
    gradient steps; validation every ``eval_every`` steps, reported with ``step`` = gradient steps done. The value
    is the best validation MAE (the trainer keeps the best model). A non-finite validation MAE, or training that
    keeps producing non-finite losses (:class:`TrainingDivergedError`), fails the trial.
    """

    def __init__(
        self,
        system: str,
        preset: CpuPreset,
        space: SearchSpace,
        base_kwargs: dict[str, Any] | None = None,
        device: str = "cpu",
    ) -> None:
        self.system, self.preset, self.space, self.device = system, preset, space, device
        self.base_kwargs = dict(base_kwargs or {})
        self._data: SystemData | None = None

    @property
    def data(self) -> SystemData:
        if self._data is None:
            self._data = make_data(self.system, self.preset)
        return self._data

    def __call__(self, trial: optuna.Trial) -> float:
        name, kwargs = suggest_world_model(trial, self.space, self.base_kwargs)
        preset = self.preset
        th.manual_seed(preset.seed)  # the same initialisation in every trial
        model = make_world_model(name, system=self.system, **kwargs)
        config = TrainerConfig(
            gradient_steps=preset.gradient_steps, batch_size=preset.batch_size, learning_rate=preset.learning_rate,
            eval_every=preset.eval_every, patience=preset.patience, seed=preset.seed, device=self.device,
            progress_bar=False,
        )  # fmt: skip
        trainer = WorldModelTrainer(model, config)

        def report(entry: dict[str, Any]) -> None:
            step, mae = entry["step"], entry["val_mae"]
            if not math.isfinite(mae):
                raise TrainingDivergedError(f"validation MAE is {mae} at step {step}")
            trial.report(mae, step)
            if trial.should_prune():
                raise optuna.TrialPruned(f"validation MAE {mae:.4g} at step {step}")

        try:
            result = trainer.fit(self.data.train, self.data.val, callback=report)
        finally:
            trial.set_user_attr("nonfinite_steps", trainer.nonfinite_steps)
        trial.set_user_attr("best_step", result.best_step)
        return float(result.best_val_mae)


class TrialEvalCallback(EvalCallback):
    """SB3's :class:`EvalCallback` that reports each evaluation's mean return to a trial and stops if pruned.

    The step reported is the number of environment steps done; ``pruned`` tells the objective to raise
    :class:`optuna.TrialPruned` after ``learn`` returns.
    """

    def __init__(self, eval_env: VecEnv, trial: optuna.Trial, n_eval_episodes: int, eval_freq: int) -> None:
        super().__init__(eval_env, n_eval_episodes=n_eval_episodes, eval_freq=eval_freq, deterministic=True, verbose=0)
        self.trial = trial
        self.pruned = False
        self.n_reported = 0

    def _on_step(self) -> bool:
        continue_training = super()._on_step()
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            value = float(self.last_mean_reward)
            if not math.isfinite(value):
                raise ValueError(f"evaluation return is {value} at step {self.num_timesteps}")
            self.trial.report(value, self.num_timesteps)
            self.n_reported += 1
            if self.trial.should_prune():
                self.pruned = True
                return False
        return continue_training


class ReturnObjective:
    """Mean evaluation return of ACHGNDyna with the world model a trial's thresholds make (maximised).

    The other hyperparameters are the preset's where it sets them, else ``hyperparameters`` (the zoo entry's),
    else ACHGNDyna's defaults; each trial starts from the same seed.
    World-model refits that diverge are survived by ACHGNDyna (it keeps its last good model) and counted in the
    trial's ``world_model_failures``; a non-finite return fails the trial.
    """

    def __init__(
        self,
        env_id: str,
        preset: ReturnPreset,
        space: SearchSpace,
        base_kwargs: dict[str, Any] | None = None,
        hyperparameters: dict[str, Any] | None = None,
        device: str = "cpu",
    ) -> None:
        self.env_id, self.preset, self.space, self.device = env_id, preset, space, device
        self.base_kwargs = dict(base_kwargs or {})
        budget = ("n_timesteps", "n_evaluations", "eval_episodes", "max_episode_steps", "seed")
        chosen = {key: value for key, value in asdict(preset).items() if key not in budget and value is not None}
        if "ensemble_size" in chosen:
            chosen["n_elites"] = min(5, chosen["ensemble_size"])
        self.hyperparameters = {**(hyperparameters or {}), **chosen}

    @property
    def eval_every(self) -> int:
        return max(1, self.preset.n_timesteps // self.preset.n_evaluations)

    def __call__(self, trial: optuna.Trial) -> float:
        name, kwargs = suggest_world_model(trial, self.space, self.base_kwargs)
        preset = self.preset
        env_kwargs = {} if preset.max_episode_steps is None else {"max_episode_steps": preset.max_episode_steps}
        env = make_vec_env(self.env_id, n_envs=1, seed=preset.seed, env_kwargs=env_kwargs)
        eval_env = make_vec_env(self.env_id, n_envs=1, seed=preset.seed + 1, env_kwargs=env_kwargs)
        callback = TrialEvalCallback(eval_env, trial, preset.eval_episodes, self.eval_every)
        try:
            model = ACHGNDyna(
                "MlpPolicy", env, **self.hyperparameters, world_model=name, world_model_kwargs=kwargs,
                seed=preset.seed, device=self.device,
            )  # fmt: skip
            model.learn(preset.n_timesteps, callback=callback)
            trial.set_user_attr("world_model_failures", model.world_model_failures)
        finally:
            env.close()
            eval_env.close()
        if callback.pruned:
            raise optuna.TrialPruned(f"mean return {callback.last_mean_reward:.4g} at step {callback.num_timesteps}")
        if callback.n_reported == 0:
            raise ValueError(f"no evaluation in {preset.n_timesteps} steps; lower eval_freq or raise n_timesteps")
        return float(callback.last_mean_reward)

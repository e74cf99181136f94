"""The two objectives a study can optimise: a world model's validation MAE, or ACHGNDyna's evaluation return.

Both report an intermediate value after every evaluation (``trial.report``) and stop when the pruner says so
(``optuna.TrialPruned``), as rl_zoo3's tuner does with its ``TrialEvalCallback`` (which the return objective uses).
A trial whose parameters are those of a finished trial is not trained again (:func:`reuse_finished`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, replace
from typing import Any

import optuna
import torch as th
from optuna.trial import TrialState
from rl_zoo3.callbacks import TrialEvalCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_achgn.benchmarks.protocol import SupervisedProtocol, SystemData, make_data
from sb3_achgn.dyna import ACHGNDyna
from sb3_achgn.tune.presets import ReturnPreset
from sb3_achgn.tune.search_space import SearchSpace, world_model_entry
from sb3_achgn.tune.zoo import merge_kwargs
from sb3_achgn.world_models import TrainingDivergedError, WorldModelTrainer, make_world_model


def suggest_world_model(
    trial: optuna.Trial, space: SearchSpace, base_kwargs: dict[str, Any]
) -> tuple[str, dict[str, Any]]:
    """Sample the trial's thresholds; record and return the world model they make (registry name, keywords)."""
    name, kwargs = world_model_entry(space.suggest(trial))
    trial.set_user_attr("world_model", name)
    return name, merge_kwargs(base_kwargs, kwargs)


def reuse_finished(trial: optuna.Trial) -> float | None:
    """The value of a finished trial with the same parameters (``same_as`` records which), else None.

    Every trial trains on the same data from the same seed, so the same parameters give the same value: the
    switches are categorical, and with every constraint off a trial has no other parameter, so the sampler proposes
    such repeats. A repeat of a completed trial takes its value; a repeat of a pruned one is pruned.

    :raises optuna.TrialPruned: the twin was pruned.
    """
    states = (TrialState.COMPLETE, TrialState.PRUNED)
    for twin in trial.study.get_trials(deepcopy=False, states=states):
        if twin.params == trial.params:
            trial.set_user_attr("same_as", twin.number)
            if twin.state == TrialState.PRUNED:
                raise optuna.TrialPruned(f"the parameters of trial {twin.number}, which was pruned")
            return float(twin.value)
    return None


class MAEObjective:
    """Validation MAE (open loop, 32 steps, raw units) of the world model a trial's thresholds make.

    The supervised protocol (:mod:`sb3_achgn.benchmarks.protocol`) on one system: its data (made once, when the
    objective is, and shared by all trials of this process), the same initialisation and batch seed in every
    trial, the protocol's trainer; validation every ``eval_every`` steps, reported with ``step`` = gradient steps
    done. The value is the best validation MAE (the trainer keeps the best model). A non-finite validation MAE, or
    training that keeps producing non-finite losses (:class:`TrainingDivergedError`), fails the trial.
    """

    def __init__(
        self,
        system: str,
        protocol: SupervisedProtocol,
        space: SearchSpace,
        base_kwargs: dict[str, Any] | None = None,
        device: str = "cpu",
        data: SystemData | None = None,
    ) -> None:
        self.system, self.space = system, space
        self.protocol = replace(protocol, trainer=replace(protocol.trainer, device=device, progress_bar=False))
        self.base_kwargs = dict(base_kwargs or {})
        self.data = data if data is not None else make_data(system, protocol)

    @property
    def steps_per_evaluation(self) -> int:
        """The step of the pruner between two reports."""
        return self.protocol.trainer.eval_every

    def __call__(self, trial: optuna.Trial) -> float:
        name, kwargs = suggest_world_model(trial, self.space, self.base_kwargs)
        if (value := reuse_finished(trial)) is not None:
            return value
        th.manual_seed(self.protocol.seed)  # the same initialisation in every trial
        model = make_world_model(name, system=self.system, **kwargs)
        trainer = WorldModelTrainer(model, self.protocol.trainer)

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


class ReturnObjective:
    """Mean evaluation return of ACHGNDyna with the world model a trial's thresholds make (maximised).

    The other hyperparameters are the preset's where it sets them, else ``hyperparameters`` (the zoo entry's),
    else ACHGNDyna's defaults; each trial starts from the same seed. Evaluations are rl_zoo3's
    :class:`~rl_zoo3.callbacks.TrialEvalCallback`: ``step`` = the evaluation's number (1, 2, ...).
    World-model refits that diverge are survived by ACHGNDyna (it keeps its last good model) and counted in the
    trial's ``world_model_failures``; a non-finite return fails the trial.
    """

    steps_per_evaluation = 1
    """The step of the pruner between two reports."""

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
        if (value := reuse_finished(trial)) is not None:
            return value
        preset = self.preset
        env_kwargs = {} if preset.max_episode_steps is None else {"max_episode_steps": preset.max_episode_steps}
        env = make_vec_env(self.env_id, n_envs=1, seed=preset.seed, env_kwargs=env_kwargs)
        eval_env = make_vec_env(self.env_id, n_envs=1, seed=preset.seed + 1, env_kwargs=env_kwargs)
        callback = TrialEvalCallback(eval_env, trial, n_eval_episodes=preset.eval_episodes, eval_freq=self.eval_every)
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
        if callback.is_pruned:
            raise optuna.TrialPruned(f"mean return {callback.last_mean_reward:.4g} at evaluation {callback.eval_idx}")
        if callback.eval_idx == 0:
            raise ValueError(f"no evaluation in {preset.n_timesteps} steps; lower eval_freq or raise n_timesteps")
        value = float(callback.last_mean_reward)
        if not math.isfinite(value):
            raise ValueError(f"evaluation return is {value} at evaluation {callback.eval_idx}")
        return value

"""The speed benchmark's Dreamer section: ACHGNDreamer's wall-clock per environment step against SAC's.

SB3's SAC and one ACHGNDreamer per world model are built alike: the same system, seed, learning starts and one
update per environment step (SAC's gradient step; the Dreamer's behaviour update, ``imagination_horizon`` steps
through the model from ``batch_size`` states), so what the Dreamer adds is the imagined unroll and its world model's
refits: ``model_updates`` world-model gradient steps per environment step (the reference learner's 10), run as one
refit of ``model_updates * model_train_freq`` steps every ``model_train_freq`` steps. Each agent is warmed up past
its learning starts and its first refit, then the agents are timed in alternating rounds of ``steps`` environment
steps (``learn(steps, reset_num_timesteps=False)``) in one process (:func:`alternate_rounds`). Figures are medians
over rounds, in ms per environment step, with each Dreamer's ratio to SAC. A round of a multiple of
``model_train_freq`` steps holds the same number of refits each time.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_achgn.benchmarks.dyna_speed import SAC_KEYWORDS, against_sac, against_sac_table, alternate_rounds, vec_env
from sb3_achgn.dreamer import ACHGNDreamer
from sb3_achgn.envs.registration import resolve_env_id


def bench_dreamer_step_cost(
    system: str = "pendulum",
    world_models: Sequence[str] = ("achgn", "dnn"),
    model_updates: int = 10,
    model_train_freq: int = 250,
    steps: int = 250,
    repeats: int = 3,
    learning_starts: int = 500,
    dreamer_kwargs: Mapping[str, Any] | None = None,
    seed: int = 0,
    device: str = "cpu",
) -> dict[str, Any]:
    """Median ms per environment step of SAC and of ACHGNDreamer with each of ``world_models``, one update per step.

    :param model_updates: world-model gradient steps per environment step (the reference learner's 10).
    :param dreamer_kwargs: further ACHGNDreamer keywords (``imagination_horizon``, ``policy_kwargs``, ...); those
        that are SAC's are given to SAC too.
    """
    if steps % model_train_freq:
        raise ValueError(f"steps ({steps}) must be a multiple of model_train_freq ({model_train_freq})")
    env_id = resolve_env_id(system)
    keywords = {
        "learning_starts": learning_starts, "gradient_steps": 1, "train_freq": 1, "seed": seed, "device": device,
        "model_train_freq": model_train_freq, "model_gradient_steps": model_updates * model_train_freq,
        **dict(dreamer_kwargs or {}),
    }  # fmt: skip
    sac_keywords = {key: value for key, value in keywords.items() if key in SAC_KEYWORDS}
    dreamers = {
        name: ACHGNDreamer("MlpPolicy", vec_env(env_id, seed), world_model=name, **keywords) for name in world_models
    }
    agents: dict[str, BaseAlgorithm] = {"sac": SAC("MlpPolicy", vec_env(env_id, seed), **sac_keywords), **dreamers}
    some = next(iter(dreamers.values()))
    warmup = some.model_learning_starts + 1  # past the learning starts and the first refit
    for agent in agents.values():
        agent.learn(warmup)
    runs = alternate_rounds(agents, steps, repeats)
    sac_ms, dreamer_ms, ratios = against_sac(runs, world_models)
    return {
        "settings": {
            "system": system, "env_id": env_id, "world_models": list(world_models), "steps_per_round": steps,
            "repeats": repeats, "warmup_steps": warmup, "learning_starts": learning_starts,
            "model_updates_per_step": model_updates, "model_train_freq": model_train_freq,
            "imagination_horizon": some.imagination_horizon, "batch_size": some.batch_size,
            "sac_batch_size": agents["sac"].batch_size, "sac_keywords": sorted(sac_keywords), "seed": seed,
            "device": device, "torch_threads": th.get_num_threads(),
        },
        "sac_ms_per_step": sac_ms,
        "dreamer_ms_per_step": dreamer_ms,
        "ratio_vs_sac": ratios,
        "runs": runs,
    }  # fmt: skip


def dreamer_markdown(result: dict[str, Any]) -> str:
    """The Dreamer's step-cost table: a row for SAC, one per world model."""
    s = result["settings"]
    lines = [
        "### ACHGNDreamer against SAC: wall-clock per environment step",
        "",
        f"{s['env_id']}, one update per environment step for both: SAC's gradient step (batch {s['sac_batch_size']}), "
        f"the Dreamer's behaviour update ({s['imagination_horizon']} imagined steps from {s['batch_size']} states); "
        f"the Dreamer's world model makes {s['model_updates_per_step']} gradient steps per environment step (one refit "
        f"every {s['model_train_freq']} steps). Medians of {s['repeats']} alternating rounds of "
        f"{s['steps_per_round']} steps after {s['warmup_steps']} warm-up steps; {s['torch_threads']} torch threads, "
        f"{s['device']}.",
        "",
    ]
    return "\n".join([*lines, against_sac_table(result, "ACHGNDreamer", result["dreamer_ms_per_step"])])

"""The speed benchmark's Dyna section: imagination throughput, and ACHGNDyna's wall-clock per step against SAC's.

Both agents are built with the same SAC settings on the same system and seed, warmed up past their learning
starts (so SAC trains every step and the world model is refitted every ``model_train_freq`` steps), then timed in
alternating rounds of ``steps`` environment steps each (``learn(..., reset_num_timesteps=False)``) in one process;
the figures are medians over rounds. Imagination is timed on the warmed-up agent: ``rollout_batch_size`` branches
of ``horizon`` steps (actor, world-model step, decode, reward, buffer writes), as transitions per second.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env

from sb3_achgn.dyna import ACHGNDyna
from sb3_achgn.envs.registration import resolve_env_id


def bench_dyna(
    system: str = "pendulum",
    world_model: str = "achgn",
    steps: int = 500,
    repeats: int = 3,
    learning_starts: int = 500,
    horizon: int = 1,
    rollout_batch_size: int = 400,
    imagination_rounds: int = 20,
    seed: int = 0,
) -> dict[str, Any]:
    """Median ms per environment step of SAC and ACHGNDyna, and imagined transitions per second."""
    env_id = resolve_env_id(system)
    shared = {"learning_starts": learning_starts, "seed": seed, "device": "cpu"}
    sac = SAC("MlpPolicy", make_vec_env(env_id, n_envs=1, seed=seed), **shared)
    dyna = ACHGNDyna(
        "MlpPolicy", make_vec_env(env_id, n_envs=1, seed=seed), world_model=world_model,
        model_learning_starts=learning_starts, rollout_horizon=horizon, rollout_batch_size=rollout_batch_size,
        **shared,
    )  # fmt: skip
    agents = {"sac": sac, "achgn_dyna": dyna}
    for agent in agents.values():  # past the learning starts, through the first world-model refit
        agent.learn(learning_starts + dyna.model_train_freq + 1)
    ms_per_step: dict[str, list[float]] = {name: [] for name in agents}
    for _ in range(repeats):
        for name, agent in agents.items():
            start = time.perf_counter()
            agent.learn(steps, reset_num_timesteps=False)
            ms_per_step[name].append(1000.0 * (time.perf_counter() - start) / steps)
    rates = []
    for _ in range(imagination_rounds):
        start = time.perf_counter()
        dyna._imagine()
        seconds = time.perf_counter() - start
        stored = dyna.logger.name_to_value["dyna/imagined_transitions"]
        rates.append(stored / seconds)
    medians = {name: statistics.median(values) for name, values in ms_per_step.items()}
    return {
        "settings": {
            "system": system, "env_id": env_id, "world_model": world_model, "steps_per_round": steps,
            "repeats": repeats, "learning_starts": learning_starts, "horizon": horizon,
            "rollout_batch_size": rollout_batch_size, "imagination_rounds": imagination_rounds,
            "model_train_freq": dyna.model_train_freq, "model_gradient_steps": dyna.model_gradient_steps,
            "torch_threads": th.get_num_threads(),
        },
        "ms_per_step": medians,
        "runs": ms_per_step,
        "dyna_vs_sac": medians["achgn_dyna"] / medians["sac"],
        "imagined_transitions_per_s": statistics.median(rates),
    }  # fmt: skip


def dyna_markdown(result: dict[str, Any]) -> str:
    s = result["settings"]
    return "\n".join([
        "### ACHGNDyna against SAC, and imagination",
        "",
        f"{s['env_id']}, world model {s['world_model']}, SAC defaults (batch 256, 1 gradient step per env step), "
        f"world-model refit every {s['model_train_freq']} steps ({s['model_gradient_steps']} gradient steps); "
        f"medians of {s['repeats']} alternating rounds of {s['steps_per_round']} steps after {s['learning_starts']} "
        f"learning starts; {s['torch_threads']} torch threads.",
        "",
        "| agent | ms per env step | ratio vs SAC |",
        "|---|---:|---:|",
        f"| SAC | {result['ms_per_step']['sac']:.2f} | 1.00x |",
        f"| ACHGNDyna | {result['ms_per_step']['achgn_dyna']:.2f} | {result['dyna_vs_sac']:.2f}x |",
        "",
        f"Imagination: {result['imagined_transitions_per_s']:,.0f} imagined transitions/s "
        f"({s['rollout_batch_size']} branches x {s['horizon']} step(s), "
        f"median of {s['imagination_rounds']} refreshes).",
        "",
    ])  # fmt: skip

"""The speed benchmark's Dyna section: ACHGNDyna's wall-clock per environment step against SAC's, and the cost of one
world-model refit against the size of the replay buffer.

Step cost (:func:`bench_step_cost`). SB3's SAC and one ACHGNDyna per world model are built alike: the same system,
seed, learning starts, ``gradient_steps`` G (updates per environment step) and every SAC keyword of
``dyna_kwargs``, so what differs is the world model's refits and the imagination. Each agent is warmed up past its
learning starts and through its first two refits (the second warm-started, as every later one is), then the agents
are timed in alternating rounds of ``steps`` environment steps (``learn(steps, reset_num_timesteps=False)``) in one
process. Figures are medians over rounds, in ms per environment step, with each ACHGNDyna's ratio to SAC. A round of
a multiple of ``model_train_freq`` and ``rollout_freq`` steps holds the same number of refits and refreshes each time.

Refit cost (:func:`bench_refit_cost`). One ACHGNDyna per buffer size (``buffer_size=`` that size), its replay buffer
filled to the brim without simulating: a few real episodes of random actions (:func:`random_episodes`) are tiled
into SB3's ReplayBuffer arrays (:func:`fill_replay_buffer`), with an episode end (``dones`` and ``timeouts``) every
episode, so every window cut from it is a real one. Early stopping is off (``model_patience=0``): each refit runs
exactly ``model_gradient_steps`` steps. After one untimed refit per agent (the first also fits the normalization),
the sizes alternate over ``repeats`` rounds: the wall-clock of ``agent._refit()`` (window cutting, training,
held-out checks), the trainer's part of it, and :func:`sample_refit_windows` alone. Figures are medians, with the
ratio of the largest size to the smallest: about 1 where a refit's cost does not grow with the buffer.
"""

from __future__ import annotations

import inspect
import statistics
import time
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecEnv

from sb3_achgn.dyna import ACHGNDyna
from sb3_achgn.dyna.windows import valid_window_starts
from sb3_achgn.envs.registration import resolve_env_id
from sb3_achgn.utils.tables import markdown_table

SAC_KEYWORDS = frozenset(inspect.signature(SAC.__init__).parameters) - {"self", "policy", "env", "_init_setup_model"}
"""The keywords of ``dyna_kwargs`` that SAC is given too, so that both agents differ only by the world model."""
TIMES = ("refit_s", "training_s", "windows_s")
"""A refit's timed parts: all of ``_refit()``, the trainer's share of it, and the window cutting timed alone."""


class Transitions(NamedTuple):
    """Consecutive real transitions as SB3's buffer stores them (actions rescaled to [-1, 1], as SAC's are).

    ``observations``, ``next_observations`` ``(n, obs_dim)``; ``actions`` ``(n, act_dim)``; ``rewards``, ``dones``
    (every episode end) and ``timeouts`` (the ends that are truncations) ``(n,)``.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    dones: np.ndarray
    timeouts: np.ndarray


def vec_env(env_id: str, seed: int) -> VecEnv:
    return make_vec_env(env_id, n_envs=1, seed=seed)


def _dyna_keywords(
    own: dict[str, Any], defaults: dict[str, Any], dyna_kwargs: Mapping[str, Any] | None
) -> dict[str, Any]:
    """ACHGNDyna's keywords: the benchmark's ``own``, over ``dyna_kwargs``, over ``defaults``.

    A key of ``dyna_kwargs`` that is one of the benchmark's own parameters is refused, not silently overridden.
    """
    extra = dict(dyna_kwargs or {})
    clash = sorted(set(own) & set(extra))
    if clash:
        raise ValueError(f"dyna_kwargs sets {', '.join(clash)}: the benchmark's own parameters; pass them as such")
    return {**defaults, **extra, **own}


# -- step cost -------------------------------------------------------------------------------------------------------
def alternate_rounds(agents: Mapping[str, BaseAlgorithm], steps: int, repeats: int) -> dict[str, list[float]]:
    """ms per environment step of each agent, over ``repeats`` rounds in which each learns ``steps`` steps in turn."""
    runs: dict[str, list[float]] = {name: [] for name in agents}
    for _ in range(repeats):
        for name, agent in agents.items():
            start = time.perf_counter()
            agent.learn(steps, reset_num_timesteps=False)
            runs[name].append(1000.0 * (time.perf_counter() - start) / steps)
    return runs


def against_sac(
    runs: Mapping[str, list[float]], world_models: Sequence[str]
) -> tuple[float, dict[str, float], dict[str, float]]:
    """SAC's median ms per step, each world model's agent's, and their ratios to SAC's, from alternating rounds."""
    medians = {name: statistics.median(values) for name, values in runs.items()}
    return (
        medians["sac"],
        {name: medians[name] for name in world_models},
        {name: medians[name] / medians["sac"] for name in world_models},
    )


def bench_step_cost(
    system: str = "Pendulum-v1",
    world_models: Sequence[str] = ("achgn",),
    ensemble_size: int = 7,
    gradient_steps: int = 10,
    branches_per_step: int = 100,
    steps: int = 500,
    repeats: int = 3,
    learning_starts: int = 500,
    dyna_kwargs: Mapping[str, Any] | None = None,
    seed: int = 0,
    device: str = "cpu",
) -> dict[str, Any]:
    """Median ms per environment step of SAC and of ACHGNDyna with each of ``world_models``, at G updates per step.

    :param dyna_kwargs: further ACHGNDyna keywords (``model_train_freq``, ``rollout_freq``, ``policy_kwargs``,
        ...); those that are SAC's are given to SAC too. ``n_elites`` defaults to ``min(5, ensemble_size)`` and
        ``model_learning_starts`` to ``learning_starts``.
    """
    env_id = resolve_env_id(system)
    own = {
        "learning_starts": learning_starts, "gradient_steps": gradient_steps, "seed": seed, "device": device,
        "ensemble_size": ensemble_size, "branches_per_step": branches_per_step,
    }  # fmt: skip
    defaults = {"n_elites": min(5, ensemble_size), "model_learning_starts": learning_starts}
    keywords = _dyna_keywords(own, defaults, dyna_kwargs)
    sac_keywords = {key: value for key, value in keywords.items() if key in SAC_KEYWORDS}
    dynas = {name: ACHGNDyna("MlpPolicy", vec_env(env_id, seed), world_model=name, **keywords) for name in world_models}
    agents: dict[str, BaseAlgorithm] = {"sac": SAC("MlpPolicy", vec_env(env_id, seed), **sac_keywords), **dynas}
    some = next(iter(dynas.values()))
    warmup = some.model_learning_starts + some.model_train_freq + 1  # past the learning starts, through 2 refits
    for agent in agents.values():
        agent.learn(warmup)
    for name, dyna in dynas.items():
        if dyna.last_refit is None:
            raise RuntimeError(f"ACHGNDyna ({name}) made no world-model refit in {warmup} warm-up steps")
    runs = alternate_rounds(agents, steps, repeats)
    sac_ms, dyna_ms, ratios = against_sac(runs, world_models)
    return {
        "settings": {
            "system": system, "env_id": env_id, "world_models": list(world_models), "steps_per_round": steps,
            "repeats": repeats, "warmup_steps": warmup, "learning_starts": learning_starts,
            "gradient_steps": {name: agent.gradient_steps for name, agent in agents.items()},
            "batch_size": some.batch_size, "ensemble_size": ensemble_size, "n_elites": some.n_elites,
            "branches_per_step": branches_per_step, "model_train_freq": some.model_train_freq,
            "rollout_freq": some.rollout_freq, "model_gradient_steps": some.model_gradient_steps,
            "real_ratio": some.real_ratio, "sac_keywords": sorted(sac_keywords), "seed": seed, "device": device,
            "torch_threads": th.get_num_threads(),
        },
        "sac_ms_per_step": sac_ms,
        "dyna_ms_per_step": dyna_ms,
        "ratio_vs_sac": ratios,
        "last_refit_steps": {name: dyna.last_refit.steps for name, dyna in dynas.items()},
        "runs": runs,
    }  # fmt: skip


def step_cost_markdown(result: dict[str, Any]) -> str:
    """The step-cost table: a row for SAC, one per world model."""
    s = result["settings"]
    lines = [
        "### ACHGNDyna against SAC: wall-clock per environment step",
        "",
        f"{s['env_id']}, {s['gradient_steps']['sac']} gradient steps per environment step for both (batch "
        f"{s['batch_size']}); ACHGNDyna: ensemble of {s['ensemble_size']} ({s['n_elites']} elites), refit every "
        f"{s['model_train_freq']} steps (at most {s['model_gradient_steps']} gradient steps, early-stopped), "
        f"{s['branches_per_step']} branches per step refreshed every {s['rollout_freq']} steps, real ratio "
        f"{s['real_ratio']}. Medians of {s['repeats']} alternating rounds of {s['steps_per_round']} steps after "
        f"{s['warmup_steps']} warm-up steps; {s['torch_threads']} torch threads, {s['device']}.",
        "",
    ]
    return "\n".join([*lines, against_sac_table(result, "ACHGNDyna", result["dyna_ms_per_step"])])


def against_sac_table(result: dict[str, Any], agent: str, ms_per_step: Mapping[str, float]) -> str:
    """A row for SAC, then one per world model of ``agent``: ms per environment step and the ratio to SAC's."""
    cells = [["SAC", "-", f"{result['sac_ms_per_step']:.2f}", "1.00x"]]
    for name in result["settings"]["world_models"]:
        cells.append([agent, name, f"{ms_per_step[name]:.2f}", f"{result['ratio_vs_sac'][name]:.2f}x"])
    frame = pd.DataFrame(cells, columns=["agent", "world model", "ms per env step", "ratio vs SAC"])
    return markdown_table(frame, align=("left", "left", "right", "right"))


# -- refit cost ------------------------------------------------------------------------------------------------------
def random_episodes(env_id: str, n_episodes: int = 5, episode_length: int = 200, seed: int = 0) -> Transitions:
    """``n_episodes`` real episodes of uniformly random actions, each ending at the env's own end or after
    ``episode_length`` steps (a timeout), whichever comes first."""
    env = gym.make(env_id)
    low, high = env.action_space.low, env.action_space.high
    rng = np.random.default_rng(seed)
    rows: list[tuple[Any, ...]] = []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        for t in range(episode_length):
            action = rng.uniform(-1.0, 1.0, size=low.shape).astype(np.float32)  # as SAC's buffer stores it
            next_obs, reward, terminated, truncated, _ = env.step(low + 0.5 * (action + 1.0) * (high - low))
            end = terminated or truncated or t == episode_length - 1
            rows.append((obs, action, reward, next_obs, end, end and not terminated))
            obs = next_obs
            if end:
                break
    env.close()
    return Transitions(*(np.asarray(column) for column in zip(*rows, strict=True)))


def fill_replay_buffer(buffer: ReplayBuffer, transitions: Transitions, n_transitions: int) -> None:
    """Write ``n_transitions`` into ``buffer`` by tiling ``transitions``; ``pos`` and ``full`` as after as many steps.

    Each tile starts where an episode starts (``transitions`` must end with an episode end), so a window of the
    buffer never joins two episodes, and a next observation is the following observation within an episode.
    """
    if buffer.n_envs != 1 or buffer.optimize_memory_usage:
        raise ValueError("fill_replay_buffer fills a ReplayBuffer of one env, without optimize_memory_usage")
    if not 0 < n_transitions <= buffer.buffer_size:
        raise ValueError(f"n_transitions must be in [1, buffer_size={buffer.buffer_size}], got {n_transitions}")
    if not transitions.dones[-1]:
        raise ValueError("the transitions must end with an episode end, or the tiles would join two episodes")
    index = np.arange(n_transitions) % len(transitions.dones)  # (n_transitions,) into the tiled transitions
    # (n_transitions, ...) -> the buffer's (n_transitions, n_envs=1, ...)
    buffer.observations[:n_transitions, 0] = transitions.observations[index]
    buffer.next_observations[:n_transitions, 0] = transitions.next_observations[index]
    buffer.actions[:n_transitions, 0] = transitions.actions[index]
    buffer.rewards[:n_transitions, 0] = transitions.rewards[index]
    buffer.dones[:n_transitions, 0] = transitions.dones[index]
    buffer.timeouts[:n_transitions, 0] = transitions.timeouts[index]
    buffer.pos = n_transitions % buffer.buffer_size
    buffer.full = n_transitions == buffer.buffer_size


def refit_agent(
    env_id: str,
    world_model: str,
    transitions: Transitions,
    n_transitions: int,
    model_gradient_steps: int,
    ensemble_size: int,
    dyna_kwargs: Mapping[str, Any] | None = None,
    seed: int = 0,
    device: str = "cpu",
) -> ACHGNDyna:
    """An ACHGNDyna with a replay buffer of ``n_transitions``, filled with them, whose refits never stop early."""
    own = {
        "buffer_size": n_transitions, "ensemble_size": ensemble_size, "model_gradient_steps": model_gradient_steps,
        "model_patience": 0, "seed": seed, "device": device,
    }  # fmt: skip
    # One branch per step: the imagined buffer is allocated at set-up, and imagination is not timed here.
    defaults = {"n_elites": min(5, ensemble_size), "branches_per_step": 1}
    agent = ACHGNDyna(
        "MlpPolicy", vec_env(env_id, seed), world_model=world_model, **_dyna_keywords(own, defaults, dyna_kwargs)
    )
    agent.set_logger(Logger(folder=None, output_formats=[]))  # _refit records world_model/...; no learn() set one
    fill_replay_buffer(agent.replay_buffer, transitions, n_transitions)
    return agent


def time_refit(agent: ACHGNDyna) -> tuple[float, float]:
    """Seconds of one ``agent._refit()``, and of the trainer's part of it (``last_refit.wall_clock_s``)."""
    agent.last_refit = None
    start = time.perf_counter()
    agent._refit()
    seconds = time.perf_counter() - start
    result = agent.last_refit
    if result is None or result.steps != agent.model_gradient_steps:
        done = "no refit (too little data, or it diverged)" if result is None else f"{result.steps} steps"
        raise RuntimeError(f"a refit of {agent.model_gradient_steps} gradient steps was timed, but it made {done}")
    return seconds, result.wall_clock_s


def time_windows(agent: ACHGNDyna, rng: np.random.Generator) -> float:
    """Seconds of cutting one refit's windows from ``agent``'s replay buffer, as ``_refit()`` cuts them."""
    start = time.perf_counter()
    agent.refit_windows(rng)
    return time.perf_counter() - start


def _refit_row(agent: ACHGNDyna, runs: dict[str, list[float]]) -> dict[str, Any]:
    """One buffer size's figures: how full, how many valid windows and where, the median times."""
    ages, _ = valid_window_starts(agent.replay_buffer, agent.model_window)
    return {
        "transitions": int(agent.replay_buffer.size()), "valid_starts": len(ages), "first_start": int(ages.min()),
        "last_start": int(ages.max()), "train_windows": int(agent.last_refit.n_train),
        "holdout_windows": int(agent.last_refit.n_holdout),
        **{key: statistics.median(values) for key, values in runs.items()}, "runs": runs,
    }  # fmt: skip


def bench_refit_cost(
    system: str = "Pendulum-v1",
    world_model: str = "achgn",
    sizes: Sequence[int] = (10_000, 1_000_000),
    model_gradient_steps: int = 500,
    ensemble_size: int = 7,
    repeats: int = 3,
    n_episodes: int = 5,
    episode_length: int = 200,
    dyna_kwargs: Mapping[str, Any] | None = None,
    seed: int = 0,
    device: str = "cpu",
) -> dict[str, Any]:
    """Median seconds of one refit of ``model_gradient_steps`` steps with the replay buffer filled to each of ``sizes``.

    :param sizes: replay-buffer sizes (at least two), each its agent's ``buffer_size`` and filled to it.
    :param n_episodes: real episodes of random actions tiled into the buffers, of ``episode_length`` steps.
    :param dyna_kwargs: further ACHGNDyna keywords (``world_model_kwargs``, ``model_window``,
        ``model_max_windows``, ...).
    """
    sizes = sorted(set(sizes))
    if len(sizes) < 2:
        raise ValueError(f"the refit cost compares at least two buffer sizes, got {sizes}")
    env_id = resolve_env_id(system)
    transitions = random_episodes(env_id, n_episodes, episode_length, seed)
    agents = {
        size: refit_agent(env_id, world_model, transitions, size, model_gradient_steps, ensemble_size, dyna_kwargs,
                          seed, device)
        for size in sizes
    }  # fmt: skip
    for agent in agents.values():
        time_refit(agent)  # untimed: the first refit also fits the normalization
    runs: dict[int, dict[str, list[float]]] = {size: {key: [] for key in TIMES} for size in sizes}
    rng = np.random.default_rng(seed)
    for _ in range(repeats):
        for size, agent in agents.items():
            refit_s, training_s = time_refit(agent)
            runs[size]["refit_s"].append(refit_s)
            runs[size]["training_s"].append(training_s)
            runs[size]["windows_s"].append(time_windows(agent, rng))
    rows = [_refit_row(agents[size], runs[size]) for size in sizes]
    some = agents[sizes[0]]
    return {
        "settings": {
            "system": system, "env_id": env_id, "world_model": world_model, "sizes": sizes,
            "model_gradient_steps": model_gradient_steps, "ensemble_size": ensemble_size,
            "model_batch_size": some.model_batch_size, "model_window": some.model_window,
            "model_max_windows": some.model_max_windows, "model_eval_every": some.model_eval_every,
            "real_transitions": len(transitions.dones), "n_episodes": n_episodes, "repeats": repeats, "seed": seed,
            "device": device, "torch_threads": th.get_num_threads(),
        },
        "rows": rows,
        "ratio": {key: rows[-1][key] / rows[0][key] for key in TIMES},  # the largest size's over the smallest's
    }  # fmt: skip


def refit_cost_markdown(results: Sequence[dict[str, Any]]) -> str:
    """The refit-cost table: a row per world model and buffer size, and the ratio of the largest to the smallest."""
    s = results[0]["settings"]
    largest, smallest = s["sizes"][-1], s["sizes"][0]
    lines = [
        "### World-model refit cost against replay-buffer size",
        "",
        f"{s['env_id']}, ensemble of {s['ensemble_size']}, one refit = {s['model_gradient_steps']} gradient steps "
        f"(early stopping off; held-out check every {s['model_eval_every']}), batch {s['model_batch_size']} windows "
        f"of {s['model_window']} steps, at most {s['model_max_windows']:,} training windows. Each buffer is filled "
        f"by tiling {s['real_transitions']:,} real transitions ({s['n_episodes']} random-action episodes). Medians "
        f"of {s['repeats']} alternating rounds after one untimed refit; {s['torch_threads']} torch threads, "
        f"{s['device']}.",
        "",
    ]
    cells = []
    for result in results:
        name, ratio = result["settings"]["world_model"], result["ratio"]
        for row in result["rows"]:
            counts = [f"{row[key]:,}" for key in ("transitions", "valid_starts", "train_windows")]
            times = [f"{row['refit_s']:.3f}", f"{row['training_s']:.3f}", f"{row['windows_s']:.4f}"]
            cells.append([name, *counts, *times])
        times = [f"{ratio['refit_s']:.2f}x", f"{ratio['training_s']:.2f}x", f"{ratio['windows_s']:.1f}x"]
        cells.append([name, f"ratio {largest:,} / {smallest:,}", "", "", *times])
    columns = [
        "world model", "replay transitions", "valid windows", "training windows", "refit (s)",
        "of which training (s)", "window cutting alone (s)",
    ]  # fmt: skip
    frame = pd.DataFrame(cells, columns=columns)
    return "\n".join([*lines, markdown_table(frame, align=("left", *["right"] * 6))])


def dyna_markdown(result: dict[str, Any]) -> str:
    """The section's two tables, from ``{"step_cost": ..., "refit_cost": [...]}``."""
    return "\n".join([step_cost_markdown(result["step_cost"]), refit_cost_markdown(result["refit_cost"])])

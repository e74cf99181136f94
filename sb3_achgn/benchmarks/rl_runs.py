"""One run of the RL benchmark: train, record, write its CSV and JSON; check a finished run before resuming; read
runs back (docs/benchmarks.md, "Reinforcement-learning benchmark")."""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch as th

from sb3_achgn.benchmarks.rl_presets import (
    DREAMER,
    DYNA_AGENTS,
    LATER_SETTINGS,
    ORACLE,
    ORACLE_SETTINGS,
    RUN_SETTINGS,
    RLPreset,
    parse_algo,
    run_path,
    split_algo,
)
from sb3_achgn.envs.registration import resolve_env_id

RUN_COLUMNS = ("kind", "timestep", "return", "return_std", "wall_s")
"""A run's CSV: one row per evaluation (``kind`` ``eval``) and per training episode (``episode``)."""
WHOLE_RANGE_ROW = "whole_range_mae"
"""A run CSV's rows of this kind hold, in ``return``, a Dyna's one-step world-model error from whole-range states
at each evaluation (:func:`whole_range_model_error`); the report draws them (``model_error.png``) and tables the
last one beside the final model's replay error, apart from the returns."""
CSV_LINE_END = "\r\n"
"""The line ending of every CSV of the benchmark: ``csv.writer``'s, which wrote the committed results."""


def write_csv(frame: pd.DataFrame, path: Path) -> None:
    """``frame`` as the benchmark's CSVs are written: floats as Python's shortest round-trip repr (pandas 2 writes
    17 significant digits), ``csv.writer``'s line ending, so rebuilt files equal the committed ones byte for byte."""
    frame.to_csv(path, index=False, lineterminator=CSV_LINE_END, float_format=lambda value: repr(float(value)))


def run_one(
    system: str, algo: str, seed: int, preset: RLPreset, output: Path, torch_threads: int = 1, progress: bool = False
) -> dict[str, Any]:
    """Train one (system, algorithm, seed), writing its CSV and then its JSON; returns the JSON's content."""
    import torch as th
    from sb3_contrib import TQC, CrossQ
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    from sb3_achgn import dyna as dyna_agents
    from sb3_achgn.data import make_pixel_env
    from sb3_achgn.dreamer import ACHGNDreamer
    from sb3_achgn.dyna.oracle import TrueDynamicsModelEnv
    from sb3_achgn.dyna.pixels import PixelFeatures

    th.set_num_threads(torch_threads)
    env_id = resolve_env_id(system)
    name, extra = parse_algo(algo)  # parsed anew: SB3 may write into it
    env_kwargs = {} if preset.max_episode_steps is None else {"max_episode_steps": preset.max_episode_steps}
    policy, policy_defaults, maker = "MlpPolicy", {}, env_id
    if preset.frame_size is not None:  # the seven systems through rendered frames, SAC's CNN on 32-pixel stacks
        maker, env_kwargs = make_pixel_env, {"name": env_id, "frame_size": preset.frame_size, **env_kwargs}
        policy, policy_defaults = "CnnPolicy", {"features_extractor_class": PixelFeatures}
        th.set_flush_denormal(True)  # the pixel models' convolutions run 4.7x slower on denormal floats on a CPU
    env = make_vec_env(maker, n_envs=1, seed=seed, env_kwargs=env_kwargs)
    eval_env = make_vec_env(maker, n_envs=1, seed=seed + 10_000, env_kwargs=env_kwargs)
    # SAC's updates per step are the same for every algorithm (SB3's 1 unless the preset or a bracket says), so
    # that ACHGNDyna's own default of 10 does not stand in for the model's contribution.
    # Deep copies: SB3 writes into the dicts it is given (``policy_kwargs["use_sde"]``), and this run's JSON
    # records the preset's own.
    kwargs: dict[str, Any] = {
        "learning_starts": preset.learning_starts, "gradient_steps": 1, **copy.deepcopy(preset.sac_kwargs),
        "seed": seed,
    }  # fmt: skip
    if policy_defaults:
        kwargs["policy_kwargs"] = {**policy_defaults, **kwargs.get("policy_kwargs", {})}
    base, world = split_algo(name)
    if world is None:
        agent = {"sac": SAC, "crossq": CrossQ, "tqc": TQC}[base]
        model = agent(policy, env, device="cpu", **{**kwargs, **extra})
    elif base == DREAMER:  # its model's first refit when its behaviour learning starts (its default)
        dreamer = copy.deepcopy(preset.dreamer_kwargs)
        model = ACHGNDreamer(policy, env, device="cpu", world_model=world, **{**kwargs, **dreamer, **extra})
    else:
        dyna = {"model_learning_starts": preset.learning_starts, **copy.deepcopy(preset.dyna_kwargs)}
        agent = getattr(dyna_agents, DYNA_AGENTS[base])
        if world == ORACLE and preset.frame_size is not None:
            raise ValueError(f"{algo}: the true dynamics step state vectors, not frames; drop --frame-size")
        world_kwargs = dict(ORACLE_SETTINGS) if world == ORACLE else {"world_model": world}
        model = agent(policy, env, device="cpu", **{**kwargs, **dyna, **world_kwargs, **extra})
        if world == ORACLE:  # the same Dyna, its imagination through the simulator's own step
            model.model_env = TrueDynamicsModelEnv(
                env_id, model.world_model, model._imagined_reward, model._imagined_done, model._to_env_action
            )

    timesteps = preset.steps_for(system)
    learned_model = world not in (None, ORACLE)  # a world model that imagines (the oracle's is never used)
    rows: list[tuple[str, int, float, float, float]] = []  # (kind, step, return, std, wall-clock)

    class Recorder(BaseCallback):
        """Training episodes from the Monitor's ``info["episode"]``; evaluations every ``eval_freq`` steps."""

        def __init__(self) -> None:
            super().__init__()
            self.start = time.perf_counter()
            self.eval_seconds = 0.0

        def wall(self) -> float:
            return time.perf_counter() - self.start - self.eval_seconds

        def wall_before(self, began: float) -> float:
            return began - self.start - self.eval_seconds

        def evaluate(self) -> None:
            began = time.perf_counter()
            returns, _ = evaluate_policy(
                self.model, eval_env, n_eval_episodes=preset.eval_episodes, deterministic=True,
                return_episode_rewards=True,
            )  # fmt: skip
            if learned_model:  # the world model then, where whole-range branches start (untimed)
                error = whole_range_model_error(self.model, env_id, seed)
                if error is not None:
                    rows.append((WHOLE_RANGE_ROW, self.num_timesteps, error, 0.0, self.wall_before(began)))
            self.eval_seconds += time.perf_counter() - began
            rows.append(("eval", self.num_timesteps, float(np.mean(returns)), float(np.std(returns)), self.wall()))

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    rows.append(("episode", self.num_timesteps, float(info["episode"]["r"]), 0.0, self.wall()))
            if self.num_timesteps % preset.eval_freq == 0 or self.num_timesteps == timesteps:
                self.evaluate()
            return True

    recorder = Recorder()
    model.learn(timesteps, callback=recorder, progress_bar=progress)
    train_seconds = recorder.wall()
    model_error = replay_model_error(model, seed) if learned_model else None
    whole_range_error = whole_range_model_error(model, env_id, seed) if learned_model else None
    path = run_path(output, system, algo, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_csv(pd.DataFrame(rows, columns=list(RUN_COLUMNS)), path.with_suffix(".csv"))
    summary = {
        "system": system, "env_id": env_id, "algo": algo, "seed": seed, "timesteps": timesteps,
        "train_seconds": train_seconds, "eval_seconds": recorder.eval_seconds,
        "ms_per_step": 1000.0 * train_seconds / timesteps, "torch_threads": torch_threads,
        "preset": {k: getattr(preset, k) for k in RUN_SETTINGS},
        "world_model_failures": getattr(model, "world_model_failures", None),
        "nonfinite_updates": getattr(model, "nonfinite_updates", None),  # the Dreamer's skipped behaviour updates
        "world_model_replay_mae": model_error, "world_model_whole_range_mae": whole_range_error,
    }  # fmt: skip
    temporary = path.with_suffix(".json.tmp")
    temporary.write_text(json.dumps(summary, indent=2) + "\n")
    temporary.replace(path.with_suffix(".json"))  # the JSON, written last, marks the run finished
    return summary


def run_one_star(args: tuple[Any, ...]) -> dict[str, Any]:
    """:func:`run_one` on one tuple of arguments (what a process pool submits)."""
    return run_one(*args)


def replay_model_error(model: Any, seed: int, n_windows: int = 256, steps: int = 32) -> dict[str, float] | None:
    """The final world model's open-loop MAE on windows of the agent's own replay buffer (1 step and 1..32; a pixel
    model's in pixel values in [0, 1], predicted from its k seed frames)."""
    from sb3_achgn.dyna.windows import sample_buffer_windows
    from sb3_achgn.world_models import evaluate

    try:
        windows = sample_buffer_windows(model.replay_buffer, n_windows, steps, np.random.default_rng(seed))
    except ValueError:  # episodes shorter than the window
        return None
    windows = model.model_windows(windows)  # a pixel model's frames from the buffer's stacks
    per_step = evaluate(model.world_model, windows).per_step
    # A pixel model's window starts with its k - 1 seed frames, given, not predicted: they are left out.
    first = model.world_model.n_encoder_frames - 1 if model.pixel_model else 0
    return {"one_step": float(per_step[first]), "mean_1_to_32": float(per_step[first:].mean())}


def whole_range_model_error(model: Any, env_id: str, seed: int, n: int = 1024) -> float | None:
    """The final world model's one-step MAE (observation units) from ``n`` states over the task's whole range (the
    Dyna's whole-range draw) under uniform random actions, against the exact step: how right it is where
    whole-range branches start, off the states the agent visited. None for frames or a task without both."""
    from sb3_achgn.dyna import ModelEnv, true_dynamics

    if not hasattr(model, "whole_range_starts") or not model._has_whole_range():  # the Dreamer; frames
        return None
    try:
        exact = true_dynamics(env_id)
    except ValueError:  # no exact step for this task
        return None
    rng = np.random.default_rng(seed)
    observations = model.whole_range_starts(n, rng).astype(np.float32)
    actions = rng.uniform(-1.0, 1.0, size=(n, *model.action_space.shape)).astype(np.float32)  # the buffer's units
    obs, act = th.as_tensor(observations), th.as_tensor(actions)
    target = exact(observations.astype(np.float64), model._to_env_action(act).numpy().astype(np.float64))
    generator = th.Generator().manual_seed(seed)
    predicted, _ = ModelEnv(model.world_model, model._imagined_reward, generator=generator).predict(obs, act)
    return float(np.abs(predicted.cpu().numpy().astype(np.float64) - target).mean())


def check_finished_run(path: Path, preset: RLPreset, system: str) -> None:
    """Raise if the finished run at ``path`` was made with other settings than ``preset`` asks for ``system``."""
    meta = json.loads(path.with_suffix(".json").read_text())
    settings = {key: meta["preset"].get(key, LATER_SETTINGS.get(key)) for key in RUN_SETTINGS}
    recorded = {"timesteps": meta["timesteps"], **settings}
    wanted = {"timesteps": preset.steps_for(system), **{k: getattr(preset, k) for k in RUN_SETTINGS}}
    differ = [f"{key} {recorded[key]!r} (asked: {wanted[key]!r})" for key in wanted if recorded[key] != wanted[key]]
    if differ:
        raise ValueError(
            f"the finished run {path.with_suffix('.json')} was made with other settings: {'; '.join(differ)}. "
            "Give another --output, or the same settings to resume"
        )


@dataclass
class Run:
    """One finished run, read back from its CSV and JSON."""

    system: str
    algo: str
    seed: int
    eval_steps: np.ndarray
    eval_returns: np.ndarray
    episode_steps: np.ndarray
    episode_returns: np.ndarray
    ms_per_step: float
    eval_seconds: np.ndarray | None = None
    """Training wall-clock (evaluations excluded) at each evaluation, seconds."""
    train_seconds: float | None = None
    """The whole run's training wall-clock, seconds."""
    model_error_steps: np.ndarray | None = None
    """A Dyna's evaluations at which its one-step whole-range world-model error was measured (None: no such rows)."""
    model_errors: np.ndarray | None = None
    """That error at each of them (:func:`whole_range_model_error`, observation units)."""
    replay_mae: dict[str, float] | None = None
    """The final world model's open-loop MAE on its own replay windows (:func:`replay_model_error`), if measured."""


def read_run(path: Path) -> Run:
    """The run at ``path`` (without suffix); returns read back exactly as written."""
    meta = json.loads(path.with_suffix(".json").read_text())
    table = pd.read_csv(path.with_suffix(".csv"), float_precision="round_trip")  # exact, as csv wrote them
    evals, episodes = table[table["kind"] == "eval"], table[table["kind"] == "episode"]
    errors = table[table["kind"] == WHOLE_RANGE_ROW]
    return Run(
        meta["system"], meta["algo"], int(meta["seed"]), evals["timestep"].to_numpy(int),
        evals["return"].to_numpy(float), episodes["timestep"].to_numpy(int), episodes["return"].to_numpy(float),
        float(meta["ms_per_step"]), evals["wall_s"].to_numpy(float), float(meta["train_seconds"]),
        errors["timestep"].to_numpy(int) if len(errors) else None,
        errors["return"].to_numpy(float) if len(errors) else None, meta.get("world_model_replay_mae"),
    )  # fmt: skip


def read_runs(output: Path) -> list[Run]:
    """Every finished run (one with its JSON) under ``output/runs``, by folder and then by seed as a number
    (seed 2 before seed 10, so per-seed lists of the report follow the seeds)."""
    paths = (output / "runs").glob("*/*/seed*.json")
    ordered = sorted(paths, key=lambda path: (path.parent, int(path.stem.removeprefix("seed"))))
    return [read_run(path.with_suffix("")) for path in ordered]

"""``python -m sb3_achgn.benchmarks.rl``: model-free agents against their Dyna with each world model (paper Fig. 4).

What it measures (docs/benchmarks.md, "Reinforcement-learning benchmark"): for every (system, algorithm, seed), the
deterministic evaluation return every ``--eval-freq`` steps, every training episode's return, and the wall-clock
per environment step (training only: the evaluations' time is measured and subtracted). Every algorithm gets
the same agent settings (``--sac-kwargs``: the updates per step above all), the same budget and the same seeds.
``sac``, ``crossq`` and ``tqc`` are the model-free agents (SB3's SAC, sb3-contrib's CrossQ and TQC); a world-model
name alone (``achgn``) is ACHGNDyna (SAC) with it, and ``crossq:achgn`` / ``tqc:dnn_residual`` the Dyna over
CrossQ / TQC. An algorithm may carry agent or Dyna keywords in brackets, to compare variants:
``achgn[rollout_horizon=5,real_ratio=0.25]``, ``sac[gradient_steps=4]`` or ``crossq:achgn[branches_per_step=50]``.

Each run is its own process (``--jobs`` of them at a time, one torch thread each by default) and writes
``runs/<system>/<algo>/seed<k>.csv`` (rows ``eval`` and ``episode``: step, return, wall-clock) and, last,
``seed<k>.json`` (its settings and timings): a run with its JSON is finished and is skipped when the benchmark
is started again, so a long benchmark resumes. The report (``summary.md`` / ``summary.json`` /
``summary.csv``) holds the global normalized regret (``regret``, below), the steps to reach each system's return
threshold, the final returns (mean and IQM) and the milliseconds per environment step as a ratio to SAC's, with
the command line and the machine, and first the model's effect: every Dyna algorithm beside its model-free base at
the same agent keywords; ``learning_curves.png`` draws the evaluation returns with 95% bands.
"""

from __future__ import annotations

import argparse
import ast
import csv
import json
import math
import multiprocessing
import re
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.markdown import Markdown
from tqdm.auto import tqdm

from sb3_achgn.benchmarks.common import command_line, machine_info, machine_line, write_report
from sb3_achgn.envs.registration import resolve_env_id
from sb3_achgn.envs.systems import SYSTEMS
from sb3_achgn.envs.thresholds import RETURN_THRESHOLDS
from sb3_achgn.utils.paths import default_output
from sb3_achgn.world_models import WORLD_MODELS

#: Return thresholds for "steps to threshold" (override with ``--threshold system=value``), by short name or id.
THRESHOLDS: dict[str, float] = {key: value for key, value in RETURN_THRESHOLDS.items() if "/" not in key}
DYNA_MODELS = ("achgn", "achgn_star", "dnn", "lnn", "hgn")
BASE_AGENTS = {"sac": "SAC", "crossq": "CrossQ", "tqc": "TQC"}
"""The model-free agents, by their names here and their labels."""
DYNA_AGENTS = {"sac": "ACHGNDyna", "crossq": "ACHGNDynaCrossQ", "tqc": "ACHGNDynaTQC"}
"""The Dyna class over each of them (sb3_achgn.dyna)."""


@dataclass(frozen=True)
class RLPreset:
    """A budget of the RL benchmark; every field can be overridden on the command line."""

    systems: tuple[str, ...]
    """Systems (short names) or Gymnasium ids."""
    algos: tuple[str, ...]
    """``sac``/``crossq``/``tqc``, world-model names (ACHGNDyna) and ``crossq:<model>`` / ``tqc:<model>``, each
    optionally with keywords in brackets."""
    seeds: tuple[int, ...]
    """One run per seed and (system, algorithm)."""
    timesteps: int
    """Environment steps per run (systems not in ``system_timesteps``)."""
    eval_freq: int
    """Environment steps between evaluations."""
    eval_episodes: int
    """Deterministic evaluation episodes per evaluation."""
    learning_starts: int = 1000
    """Random steps before SAC (and the world model) start training."""
    max_episode_steps: int | None = None
    """Shorter episodes than the env's own (None: the env's)."""
    sac_kwargs: dict[str, Any] = field(default_factory=dict)
    """Agent keywords shared by every algorithm (each Dyna agent is its base agent plus its own)."""
    dyna_kwargs: dict[str, Any] = field(default_factory=dict)
    """ACHGNDyna keywords for every Dyna algorithm."""
    system_timesteps: dict[str, int] = field(default_factory=dict)
    """Per-system budgets that replace ``timesteps`` (every algorithm of a system gets the same)."""

    def steps_for(self, system: str) -> int:
        """The environment steps of each run on ``system``."""
        return int(self.system_timesteps.get(system, self.timesteps))


#: The preset fields that shape one run besides its budget (recorded in its JSON; a resume must match them).
RUN_SETTINGS = ("eval_freq", "eval_episodes", "learning_starts", "max_episode_steps", "sac_kwargs", "dyna_kwargs")


PRESETS: dict[str, RLPreset] = {
    # A few hundred steps on short episodes: the benchmark's own test.
    "smoke": RLPreset(
        systems=("pendulum",), algos=("sac", "achgn"), seeds=(0,), timesteps=400, eval_freq=200, eval_episodes=1,
        learning_starts=100, max_episode_steps=100,
        dyna_kwargs={
            "model_train_freq": 100, "model_gradient_steps": 5, "branches_per_step": 4, "ensemble_size": 2,
            "n_elites": 2,
        },
    ),
    # This machine (2 cores): three of the seven systems, the algorithms the issue names, three seeds. The swing-up
    # pendulum learns nothing in 10k steps, so it gets 20k; reacher and cartpole get 10k (27 runs: about 1 h 40 min).
    "cpu": RLPreset(
        systems=("pendulum", "reacher", "cartpole"), algos=("sac", "achgn", "dnn"), seeds=(0, 1, 2),
        timesteps=10_000, eval_freq=2500, eval_episodes=3, system_timesteps={"pendulum": 20_000},
    ),
    # The paper's scale (a GPU and days): every system and every world model.
    "paper": RLPreset(
        systems=tuple(SYSTEMS), algos=("sac", *DYNA_MODELS), seeds=(0, 1, 2, 3, 4), timesteps=250_000,
        eval_freq=5000, eval_episodes=10,
    ),
}  # fmt: skip


# -- one run ---------------------------------------------------------------------------------------------------
def split_algo(name: str) -> tuple[str, str | None]:
    """The base agent and the world model: ``"crossq:achgn"`` -> ``("crossq", "achgn")``, ``"achgn"`` ->
    ``("sac", "achgn")``, ``"tqc"`` -> ``("tqc", None)``."""
    base, sep, world = name.partition(":")
    if not sep and base not in BASE_AGENTS:
        base, world = "sac", name
    if base not in BASE_AGENTS or (world and world not in WORLD_MODELS) or (sep and not world):
        raise ValueError(
            f"unknown algorithm {name!r}: use {', '.join(BASE_AGENTS)}, a world-model name ({', '.join(WORLD_MODELS)})"
            " for ACHGNDyna, or crossq:<world model> / tqc:<world model>"
        )
    return base, world or None


def algo_label(spec: str) -> str:
    """A reader's name: ``"crossq:achgn[real_ratio=0.2]"`` -> ``"ACHGNDynaCrossQ-achgn[real_ratio=0.2]"``."""
    name, _ = parse_algo(spec)
    base, world = split_algo(name)
    label = BASE_AGENTS[base] if world is None else f"{DYNA_AGENTS[base]}-{world}"
    return label + (spec[spec.index("[") :].strip() if "[" in spec else "")


def parse_algo(spec: str) -> tuple[str, dict[str, Any]]:
    """``"achgn[rollout_horizon=5]"`` -> ``("achgn", {"rollout_horizon": 5})``; values are Python literals."""
    match = re.fullmatch(r"\s*([A-Za-z0-9_]+(?::[A-Za-z0-9_]+)?)\s*(?:\[(.*)\])?\s*", spec)
    if match is None:
        raise ValueError(f"cannot read the algorithm {spec!r}: write a name, optionally with name[key=value,...]")
    name, body = match.group(1), match.group(2)
    split_algo(name)  # an unknown name fails here
    kwargs: dict[str, Any] = {}
    for item in filter(None, (part.strip() for part in (body or "").split(","))):
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"cannot read {item!r} in {spec!r}: write key=value")
        try:
            kwargs[key.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            kwargs[key.strip()] = value.strip()
    return name, kwargs


def slug(text: str) -> str:
    """A folder name for a system or an algorithm spec."""
    return re.sub(r"[^A-Za-z0-9_.=+-]+", "-", text).strip("-")


def run_path(output: Path, system: str, algo: str, seed: int) -> Path:
    return output / "runs" / slug(system) / slug(algo) / f"seed{seed}"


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

    th.set_num_threads(torch_threads)
    env_id = resolve_env_id(system)
    name, extra = parse_algo(algo)
    env_kwargs = {} if preset.max_episode_steps is None else {"max_episode_steps": preset.max_episode_steps}
    env = make_vec_env(env_id, n_envs=1, seed=seed, env_kwargs=env_kwargs)
    eval_env = make_vec_env(env_id, n_envs=1, seed=seed + 10_000, env_kwargs=env_kwargs)
    # SAC's updates per step are the same for every algorithm (SB3's 1 unless the preset or a bracket says), so
    # that ACHGNDyna's own default of 10 does not stand in for the model's contribution.
    kwargs: dict[str, Any] = {
        "learning_starts": preset.learning_starts, "gradient_steps": 1, **preset.sac_kwargs, "seed": seed
    }  # fmt: skip
    base, world = split_algo(name)
    if world is None:
        agent = {"sac": SAC, "crossq": CrossQ, "tqc": TQC}[base]
        model = agent("MlpPolicy", env, device="cpu", **{**kwargs, **extra})
    else:
        dyna = {"model_learning_starts": preset.learning_starts, **preset.dyna_kwargs}
        agent = getattr(dyna_agents, DYNA_AGENTS[base])
        model = agent("MlpPolicy", env, device="cpu", world_model=world, **{**kwargs, **dyna, **extra})

    timesteps = preset.steps_for(system)
    rows: list[tuple[str, int, float, float, float]] = []  # (kind, step, return, std, wall-clock)

    class Recorder(BaseCallback):
        """Training episodes from the Monitor's ``info["episode"]``; evaluations every ``eval_freq`` steps."""

        def __init__(self) -> None:
            super().__init__()
            self.start = time.perf_counter()
            self.eval_seconds = 0.0

        def wall(self) -> float:
            return time.perf_counter() - self.start - self.eval_seconds

        def evaluate(self) -> None:
            began = time.perf_counter()
            returns, _ = evaluate_policy(
                self.model, eval_env, n_eval_episodes=preset.eval_episodes, deterministic=True,
                return_episode_rewards=True,
            )  # fmt: skip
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
    model_error = None if world is None else replay_model_error(model, seed)
    path = run_path(output, system, algo, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.with_suffix(".csv").open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["kind", "timestep", "return", "return_std", "wall_s"])
        writer.writerows(rows)
    summary = {
        "system": system, "env_id": env_id, "algo": algo, "seed": seed, "timesteps": timesteps,
        "train_seconds": train_seconds, "eval_seconds": recorder.eval_seconds,
        "ms_per_step": 1000.0 * train_seconds / timesteps, "torch_threads": torch_threads,
        "preset": {k: getattr(preset, k) for k in RUN_SETTINGS},
        "world_model_failures": getattr(model, "world_model_failures", None),
        "world_model_replay_mae": model_error,
    }  # fmt: skip
    temporary = path.with_suffix(".json.tmp")
    temporary.write_text(json.dumps(summary, indent=2) + "\n")
    temporary.replace(path.with_suffix(".json"))  # the JSON, written last, marks the run finished
    return summary


def check_finished_run(path: Path, preset: RLPreset, system: str) -> None:
    """Raise if the finished run at ``path`` was made with other settings than ``preset`` asks for ``system``."""
    meta = json.loads(path.with_suffix(".json").read_text())
    recorded = {"timesteps": meta["timesteps"], **{k: meta["preset"].get(k) for k in RUN_SETTINGS}}
    wanted = {"timesteps": preset.steps_for(system), **{k: getattr(preset, k) for k in RUN_SETTINGS}}
    differ = [f"{key} {recorded[key]!r} (asked: {wanted[key]!r})" for key in wanted if recorded[key] != wanted[key]]
    if differ:
        raise ValueError(
            f"the finished run {path.with_suffix('.json')} was made with other settings: {'; '.join(differ)}. "
            "Give another --output, or the same settings to resume"
        )


def replay_model_error(model: Any, seed: int, n_windows: int = 256, steps: int = 32) -> dict[str, float] | None:
    """The final world model's open-loop MAE on windows of the agent's own replay buffer (1 step and 1..32)."""
    from sb3_achgn.dyna.windows import sample_buffer_windows
    from sb3_achgn.world_models import evaluate

    try:
        windows = sample_buffer_windows(model.replay_buffer, n_windows, steps, np.random.default_rng(seed))
    except ValueError:  # episodes shorter than the window
        return None
    result = evaluate(model.world_model, windows)
    return {"one_step": float(result.per_step[0]), "mean_1_to_32": float(result.mae)}


def _run_one_star(args: tuple[Any, ...]) -> dict[str, Any]:
    return run_one(*args)


# -- reading runs back -----------------------------------------------------------------------------------------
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


def read_run(path: Path) -> Run:
    meta = json.loads(path.with_suffix(".json").read_text())
    columns: dict[str, list[tuple[int, float]]] = {"eval": [], "episode": []}
    with path.with_suffix(".csv").open() as file:
        for row in csv.DictReader(file):
            columns[row["kind"]].append((int(row["timestep"]), float(row["return"])))
    evals = np.array(columns["eval"], dtype=float).reshape(-1, 2)
    episodes = np.array(columns["episode"], dtype=float).reshape(-1, 2)
    return Run(
        meta["system"], meta["algo"], int(meta["seed"]), evals[:, 0].astype(int), evals[:, 1],
        episodes[:, 0].astype(int), episodes[:, 1], float(meta["ms_per_step"]),
    )  # fmt: skip


def read_runs(output: Path) -> list[Run]:
    return [read_run(path.with_suffix("")) for path in sorted((output / "runs").glob("*/*/seed*.json"))]


# -- the measures ----------------------------------------------------------------------------------------------
def final_return(eval_returns: np.ndarray, last: int = 3) -> float:
    """A run's final return: the mean of its last ``last`` evaluations."""
    return float(np.mean(eval_returns[-last:]))


def global_normalized_regret(episode_returns: np.ndarray, best_return: float) -> float:
    """Sum over training episodes of (R* - R_i) / |R*| (docs/benchmarks.md): episodes of return lost.

    ``R*`` is the best final return among the compared algorithms on the system. docs/benchmarks.md divides by ``R*``;
    dividing by ``|R*|`` is the same for the seven systems (returns in [0, 1000]) and keeps the regret positive
    when returns are negative (Pendulum-v1, Reacher-v5).
    """
    if best_return == 0:
        raise ValueError("the best return is 0: the normalized regret is undefined")
    returns = np.asarray(episode_returns, dtype=float)
    return float(np.sum(best_return - returns) / abs(best_return))


def convergence_episode(episode_returns: np.ndarray, final: float, tolerance: float = 0.05) -> int:
    """Index of the first episode from which every later return is within ``tolerance·|final|`` below ``final``."""
    returns = np.asarray(episode_returns, dtype=float)
    below = np.flatnonzero(returns < final - tolerance * abs(final))
    return 0 if len(below) == 0 else min(int(below[-1]) + 1, len(returns) - 1)


def local_normalized_regret(episode_returns: np.ndarray, final: float, tolerance: float = 0.05) -> float:
    """The per-run ("local") variant: the run's own final return, summed up to its convergence episode."""
    if final == 0:
        raise ValueError("the final return is 0: the normalized regret is undefined")
    returns = np.asarray(episode_returns, dtype=float)
    stop = convergence_episode(returns, final, tolerance)
    return float(np.sum(final - returns[: stop + 1]) / abs(final))


def steps_to_threshold(eval_steps: np.ndarray, eval_returns: np.ndarray, threshold: float) -> int | None:
    """The first evaluation step whose mean return reaches ``threshold`` (None if none does)."""
    reached = np.flatnonzero(np.asarray(eval_returns) >= threshold)
    return int(eval_steps[reached[0]]) if len(reached) else None


def mean_ci(values: list[float] | np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of the 95% Student-t interval over seeds (0 for one seed)."""
    from scipy import stats

    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return float(values.mean()), 0.0
    sem = values.std(ddof=1) / math.sqrt(len(values))
    return float(values.mean()), float(stats.t.ppf(0.975, len(values) - 1) * sem)


def summarize(
    runs: list[Run], thresholds: dict[str, float], last: int = 3, regret: str = "global"
) -> list[dict[str, Any]]:
    """One row per (system, algorithm): regret, steps to threshold, final return and speed, over seeds."""
    from scipy import stats

    groups: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        groups.setdefault((run.system, run.algo), []).append(run)
    finals = {key: np.mean([final_return(r.eval_returns, last) for r in group]) for key, group in groups.items()}
    rows = []
    for (system, algo), group in sorted(groups.items()):
        best = max(value for (s, _), value in finals.items() if s == system)
        if regret == "global":
            regrets = [global_normalized_regret(r.episode_returns, best) for r in group]
        else:
            regrets = [local_normalized_regret(r.episode_returns, final_return(r.eval_returns, last)) for r in group]
        threshold = thresholds.get(system)
        steps = [
            None if threshold is None else steps_to_threshold(r.eval_steps, r.eval_returns, threshold) for r in group
        ]
        reached = [s for s in steps if s is not None]
        sac = groups.get((system, "sac"))
        ms = float(np.mean([r.ms_per_step for r in group]))
        regret_mean, regret_ci = mean_ci(regrets)
        final_mean, final_ci = mean_ci([final_return(r.eval_returns, last) for r in group])
        # IQM (Agarwal et al. 2021): the 25 %-trimmed mean of the last evaluations of every seed, pooled
        iqm = float(stats.trim_mean(np.concatenate([r.eval_returns[-last:] for r in group]), 0.25))
        rows.append({
            "system": system, "algo": algo, "seeds": len(group), "best_return": float(best),
            "regret": regret_mean, "regret_ci95": regret_ci, "regret_kind": regret,
            "final_return": final_mean, "final_return_ci95": final_ci, "final_return_iqm": iqm,
            "threshold": threshold, "steps_to_threshold": steps, "reached": len(reached),
            "median_steps_to_threshold": float(np.median(reached)) if len(reached) == len(group) else None,
            "ms_per_step": ms,
            "ms_per_step_vs_sac": ms / float(np.mean([r.ms_per_step for r in sac])) if sac else None,
        })  # fmt: skip
    return rows


def base_of(spec: str, dyna_keywords: frozenset[str]) -> str | None:
    """The model-free run a Dyna spec is compared with: its base agent with the same agent keywords (``None`` for a
    model-free spec). ``"crossq:achgn[gradient_steps=4,real_ratio=0.2]"`` -> ``"crossq[gradient_steps=4]"``."""
    name, extra = parse_algo(spec)
    base, world = split_algo(name)
    if world is None:
        return None
    agent = {key: value for key, value in extra.items() if key not in dyna_keywords}
    return base + (f"[{','.join(f'{key}={value!r}' for key, value in agent.items())}]" if agent else "")


def model_effect(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every Dyna row beside its model-free base (same system, same agent keywords) where both were run."""
    from sb3_achgn.dyna import DynaMixin

    dyna_keywords = DynaMixin.keywords()

    def key(system: str, spec: str) -> tuple[str, str, str]:
        name, extra = parse_algo(spec)  # specs that differ only in spacing or order are the same algorithm
        return system, name, repr(sorted(extra.items()))

    by_key = {key(row["system"], row["algo"]): row for row in rows}
    effects = []
    for row in rows:
        base_spec = base_of(row["algo"], dyna_keywords)
        base = by_key.get(key(row["system"], base_spec)) if base_spec is not None else None
        if base is None:
            continue
        with_model, without = row["median_steps_to_threshold"], base["median_steps_to_threshold"]
        effects.append({
            "system": row["system"], "base": base["algo"], "dyna": row["algo"],
            "base_steps": base["steps_to_threshold"], "dyna_steps": row["steps_to_threshold"],
            "steps_ratio": with_model / without if with_model is not None and without else None,
            "base_regret": (base["regret"], base["regret_ci95"]), "dyna_regret": (row["regret"], row["regret_ci95"]),
            "base_iqm": base["final_return_iqm"], "dyna_iqm": row["final_return_iqm"],
            "ms_ratio": row["ms_per_step"] / base["ms_per_step"],
        })  # fmt: skip
    return effects


def markdown_model_effect(effects: list[dict[str, Any]]) -> str:
    if not effects:
        return ""
    lines = [
        "## The world model's effect (each Dyna agent beside its base agent, same agent keywords)", "",
        "Steps ratio: median steps to threshold with the model over without (below 1: the model helps; — where a "
        "seed did not reach it). Wall-clock ratio: ms per step with over without.", "",
        "| system | base | with the world model | steps to threshold (base → Dyna) | steps ratio "
        "| regret (base → Dyna) | final IQM (base → Dyna) | wall-clock ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for effect in effects:
        base_steps, dyna_steps = (
            ", ".join("—" if s is None else str(s) for s in effect[key]) for key in ("base_steps", "dyna_steps")
        )
        lines.append(
            f"| {effect['system']} | {algo_label(effect['base'])} | {algo_label(effect['dyna'])} | {base_steps} → "
            f"{dyna_steps} | {_ratio(effect['steps_ratio'])} | {effect['base_regret'][0]:.2f} ± "
            f"{effect['base_regret'][1]:.2f} → {effect['dyna_regret'][0]:.2f} ± {effect['dyna_regret'][1]:.2f} | "
            f"{effect['base_iqm']:.1f} → {effect['dyna_iqm']:.1f} | {_ratio(effect['ms_ratio'])} |"
        )
    return "\n".join(lines) + "\n\n"


def write_summary_csv(rows: list[dict[str, Any]], path: Path) -> None:
    with path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow({**row, "steps_to_threshold": " ".join(str(s) for s in row["steps_to_threshold"])})


def _number(value: float | None, digits: int = 1) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def _ratio(value: float | None) -> str:
    return "—" if value is None else f"{value:.2f}x"


def markdown_summary(rows: list[dict[str, Any]], command: str, machine: dict[str, Any]) -> str:
    kind = rows[0]["regret_kind"] if rows else "global"
    lines = [
        "# RL benchmark: model-free agents against their Dyna", "", f"Command: `{command}`", "",
        machine_line(machine), "", markdown_model_effect(model_effect(rows)) + "## Every algorithm", "",
        f"Regret: {kind} normalized regret (episodes of return lost; lower is better), mean ± 95% CI over seeds. "
        "Steps to threshold: the first evaluation at or above it, per seed (— not reached in the budget). "
        "Final IQM: the interquartile mean of the last 3 evaluations of every seed, pooled. "
        "ms/step: training wall-clock per environment step (evaluations excluded), and its ratio to SAC's.", "",
        "| system | algorithm | seeds | final return | final IQM | regret | threshold | steps to threshold | ms/step "
        "| vs SAC |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for row in rows:
        steps = ", ".join("—" if s is None else str(s) for s in row["steps_to_threshold"])
        lines.append(
            f"| {row['system']} | {algo_label(row['algo'])} | {row['seeds']} | {row['final_return']:.1f} ± "
            f"{row['final_return_ci95']:.1f} | {row['final_return_iqm']:.1f} | {row['regret']:.2f} ± "
            f"{row['regret_ci95']:.2f} | "
            f"{_number(row['threshold'], 0)} | {steps} | {row['ms_per_step']:.1f} | "
            f"{_ratio(row['ms_per_step_vs_sac'])} |"
        )
    return "\n".join(lines) + "\n"


def checkpoint_returns(runs: list[Run], fractions: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)) -> list[dict[str, Any]]:
    """Evaluation return (mean and 95% CI over seeds) at fixed fractions of each system's budget."""
    rows = []
    for system in sorted({run.system for run in runs}):
        group = [run for run in runs if run.system == system]
        budget = max(int(run.eval_steps[-1]) for run in group)
        for algo in sorted({run.algo for run in group}):
            seeds = [run for run in group if run.algo == algo]
            cells = {}
            for fraction in fractions:
                step = round(fraction * budget)
                # Each seed's last evaluation at or before the checkpoint (the evaluations share one schedule).
                values = [
                    run.eval_returns[run.eval_steps <= step][-1] for run in seeds if (run.eval_steps <= step).any()
                ]
                if len(values) == len(seeds):
                    cells[step] = mean_ci(values)
            rows.append({"system": system, "algo": algo, "returns": cells})
    return rows


def markdown_checkpoints(rows: list[dict[str, Any]]) -> str:
    lines = ["", "Evaluation return at fixed checkpoints (mean ± 95% CI over seeds):", ""]
    for system in dict.fromkeys(row["system"] for row in rows):
        group = [row for row in rows if row["system"] == system]
        steps = sorted({step for row in group for step in row["returns"]})
        lines += [f"| {system} | " + " | ".join(f"{step} steps" for step in steps) + " |"]
        lines += ["|---|" + "---|" * len(steps)]
        for row in group:
            cells = [row["returns"].get(step) for step in steps]
            text = ["—" if cell is None else f"{cell[0]:.1f} ± {cell[1]:.1f}" for cell in cells]
            lines.append(f"| {algo_label(row['algo'])} | " + " | ".join(text) + " |")
        lines.append("")
    return "\n".join(lines)


def plot_learning_curves(runs: list[Run], thresholds: dict[str, float], path: Path) -> Path:
    """Evaluation return against environment steps, mean and 95% band over seeds, one panel per system."""
    from sb3_achgn.utils.figures import subplots

    systems = sorted({run.system for run in runs})
    figure, axes = subplots(1, len(systems), figsize=(5 * len(systems), 3.8), squeeze=False)
    for axis, system in zip(axes[0], systems, strict=True):
        algos = sorted({run.algo for run in runs if run.system == system})
        for algo in algos:
            group = [run for run in runs if run.system == system and run.algo == algo]
            length = min(len(run.eval_steps) for run in group)
            steps = group[0].eval_steps[:length]
            returns = np.stack([run.eval_returns[:length] for run in group])  # (seeds, evaluations)
            stats = np.array([mean_ci(column) for column in returns.T]).reshape(-1, 2)
            axis.plot(steps, stats[:, 0], "o-", ms=3, label=f"{algo_label(algo)} ({len(group)} seeds)")
            axis.fill_between(steps, stats[:, 0] - stats[:, 1], stats[:, 0] + stats[:, 1], alpha=0.2)
        if system in thresholds:
            axis.axhline(thresholds[system], color="gray", ls="--", lw=1, label="threshold")
        axis.set_title(system)
        axis.set_xlabel("environment steps")
        axis.set_ylabel("evaluation return")
        axis.legend(fontsize=7, loc="best")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    return path


def report(output: Path, thresholds: dict[str, float], command: str, regret: str = "global") -> dict[str, Any]:
    """Read every finished run under ``output`` and write the summary table, CSV and the learning curves."""
    runs = read_runs(output)
    if not runs:
        raise FileNotFoundError(f"no finished runs under {output / 'runs'}: run the benchmark first")
    rows = summarize(runs, thresholds, regret=regret)
    machine = machine_info()
    checkpoints = checkpoint_returns(runs)
    markdown = markdown_summary(rows, command, machine) + markdown_checkpoints(checkpoints)
    payload = {
        "command": command, "machine": machine, "model_effect": model_effect(rows), "rows": rows,
        "checkpoints": checkpoints,
    }  # fmt: skip
    write_report(output, "summary", payload, markdown)
    write_summary_csv(rows, output / "summary.csv")
    plot_learning_curves(runs, thresholds, output / "learning_curves.png")
    return {"rows": rows, "markdown": markdown}


# -- command line ----------------------------------------------------------------------------------------------
def _split(text: str) -> list[str]:
    """Split on commas outside brackets (``achgn[a=1,b=2],sac``)."""
    parts, depth, current = [], 0, ""
    for char in text:
        depth += (char == "[") - (char == "]")
        if char == "," and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += char
    return [part.strip() for part in [*parts, current] if part.strip()]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_achgn.benchmarks.rl", description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )  # fmt: skip
    parser.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    parser.add_argument("--systems", help="comma-separated short names or Gymnasium ids (default: the preset's)")
    parser.add_argument(
        "--algos", help="comma-separated: sac, crossq, tqc, a world model (ACHGNDyna: achgn, dnn_residual, ...), "
        "crossq:<model>, tqc:<model>, each optionally name[key=value,...]",
    )  # fmt: skip
    parser.add_argument("--seeds", help="comma-separated seeds (default: the preset's)")
    parser.add_argument("--timesteps", type=int, help="steps per run on every system (replaces per-system budgets)")
    parser.add_argument(
        "--system-timesteps", action="append", default=[], metavar="SYSTEM=STEPS",
        help="the budget of one system (repeatable); every algorithm on it gets the same",
    )  # fmt: skip
    parser.add_argument("--eval-freq", type=int)
    parser.add_argument("--eval-episodes", type=int)
    parser.add_argument("--learning-starts", type=int)
    parser.add_argument("--max-episode-steps", type=int)
    parser.add_argument(
        "--sac-kwargs", type=json.loads, help="JSON dict of agent keywords for every algorithm (SAC, CrossQ, TQC)"
    )
    parser.add_argument("--dyna-kwargs", type=json.loads, help="JSON dict of Dyna keywords for every Dyna algorithm")
    parser.add_argument("--threshold", action="append", default=[], metavar="SYSTEM=VALUE")
    parser.add_argument("--regret", choices=("global", "local"), default="global")
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel processes")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--output", type=Path, help="folder (default: runs/rl-<time>); finished runs are skipped")
    parser.add_argument("--report-only", action="store_true", help="only rebuild the report from finished runs")
    return parser


def preset_from_args(args: argparse.Namespace) -> RLPreset:
    preset = PRESETS[args.preset]
    changes: dict[str, Any] = {}
    if args.systems:
        changes["systems"] = tuple(_split(args.systems))
    if args.algos:
        changes["algos"] = tuple(_split(args.algos))
    if args.seeds:
        changes["seeds"] = tuple(int(seed) for seed in _split(args.seeds))
    for name in ("timesteps", "eval_freq", "eval_episodes", "learning_starts", "max_episode_steps"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    if args.timesteps is not None or args.system_timesteps:
        # --timesteps replaces every per-system budget; --system-timesteps then sets some again.
        budgets = {} if args.timesteps is not None else dict(preset.system_timesteps)
        systems = changes.get("systems", preset.systems)
        for item in args.system_timesteps:
            system, sep, value = (part.strip() for part in item.partition("="))
            if not sep or not value.isdigit() or int(value) <= 0:
                raise ValueError(f"cannot read --system-timesteps {item!r}: write SYSTEM=STEPS, e.g. pendulum=20000")
            if system not in systems:
                raise ValueError(
                    f"--system-timesteps names {system!r}, which is not among the systems {', '.join(systems)}"
                )
            budgets[system] = int(value)
        changes["system_timesteps"] = budgets
    if args.sac_kwargs is not None:
        changes["sac_kwargs"] = args.sac_kwargs
    if args.dyna_kwargs is not None:
        changes["dyna_kwargs"] = args.dyna_kwargs
    preset = replace(preset, **changes)
    if not (preset.systems and preset.algos and preset.seeds):
        raise ValueError("nothing to run: give at least one system, one algorithm and one seed")
    for system in preset.systems:
        resolve_env_id(system)  # an unknown name fails here, before any process starts
    for algo in preset.algos:
        parse_algo(algo)
    return preset


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    preset = preset_from_args(args)
    thresholds = dict(THRESHOLDS)
    for item in args.threshold:
        system, _, value = item.partition("=")
        thresholds[system.strip()] = float(value)
    output = args.output or default_output("rl")
    command = command_line("sb3_achgn.benchmarks.rl", argv)
    settings = output / "settings.json"
    if args.report_only and settings.exists():  # the report names the command that ran the runs
        command = json.loads(settings.read_text())["command"]
    if not args.report_only:
        jobs = []
        for system in preset.systems:
            for seed in preset.seeds:
                for algo in preset.algos:
                    path = run_path(output, system, algo, seed)
                    if path.with_suffix(".json").exists():
                        check_finished_run(path, preset, system)
                    else:
                        jobs.append((system, algo, seed, preset, output, args.torch_threads))
        output.mkdir(parents=True, exist_ok=True)  # after the check: a refused resume leaves settings.json as it was
        settings.write_text(json.dumps({"command": command, **asdict(preset)}, indent=2) + "\n")
        total = len(preset.systems) * len(preset.algos) * len(preset.seeds)
        print(f"RL benchmark: {total} runs, {total - len(jobs)} already finished, {len(jobs)} to run -> {output}")
        # Each run in a fresh process (max_tasks_per_child=1): no state leaks between runs, and a crash is one run's.
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max(1, args.jobs), mp_context=context, max_tasks_per_child=1) as pool:
            futures = {pool.submit(_run_one_star, job): job for job in jobs}
            with tqdm(total=len(jobs), desc="RL runs", unit="run") as bar:
                for future in as_completed(futures):
                    system, algo, seed = futures[future][:3]
                    result = future.result()
                    bar.set_postfix_str(f"{system} {algo} seed {seed}: {result['ms_per_step']:.1f} ms/step")
                    bar.update()
    result = report(output, thresholds, command, args.regret)
    Console().print(Markdown(result["markdown"]))
    print(f"report: {output / 'summary.md'}; curves: {output / 'learning_curves.png'}")
    return {"output": output, **result}


if __name__ == "__main__":
    main()

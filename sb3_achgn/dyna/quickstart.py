"""``python -m sb3_achgn.dyna`` (``make run``): train ACHGNDyna until it solves a task, evaluate it, plot.

Trains on one task (Pendulum-v1 by default) with SB3's progress bar and an ``EvalCallback`` that stops training
once the evaluation return reaches the task's threshold (SB3's ``StopTrainingOnRewardThreshold``), then
evaluates the final policy and a uniformly random one on the same seeded evaluation episodes, prints the return
with the task's scale and, from the committed RL benchmark, the steps SAC took to the same threshold; writes the
learning curve (``learning_curve.png`` beside ``evaluations.npz`` and the training ``monitor.csv``) and saves
the agent (``model.zip``).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import EvalCallback, StopTrainingOnRewardThreshold
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import load_results

from sb3_achgn.dyna.dyna import ACHGNDyna
from sb3_achgn.envs.registration import resolve_env_id
from sb3_achgn.envs.thresholds import RETURN_THRESHOLDS
from sb3_achgn.utils.figures import subplots
from sb3_achgn.utils.paths import default_output
from sb3_achgn.utils.progress import show_progress

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"
REFERENCES = (
    RESULTS / "rl-pendulum-v1-ensemble-of-one" / "summary.json",
    RESULTS / "rl-pendulum-v1-refit-patience" / "summary.json",
    RESULTS / "rl-pendulum-v1-lnn" / "summary.json",
    RESULTS / "rl-pendulum-v1-mbpo" / "summary.json",
    RESULTS / "rl-pendulum-v1-sac" / "summary.json",
)
"""The committed RL benchmarks whose SAC rows ``main`` prints beside ACHGNDyna's steps (in a source checkout): SAC
at 10 updates per step beside the default Dyna (two sets of held-out seeds) and the LNN Dyna, at 10 and 20 beside
the other Dynas, and at SB3's 1."""
SCALES = {"Pendulum-v1": "returns are at most 0; -200 and above counts as solved"}
"""How to read a task's return; the seven systems' lie in [0, 1000]."""


def random_policy_returns(env_id: str, n_episodes: int, seed: int, env_kwargs: dict[str, Any]) -> np.ndarray:
    """Returns of a uniformly random policy on ``n_episodes`` evaluation episodes seeded as the agent's."""
    env = make_vec_env(env_id, n_envs=1, seed=seed, env_kwargs=env_kwargs)
    env.action_space.seed(seed)
    returns, total = [], 0.0
    env.reset()
    while len(returns) < n_episodes:
        _, reward, done, _ = env.step(np.array([env.action_space.sample()]))
        total += float(reward[0])
        if done[0]:
            returns.append(total)
            total = 0.0
    return np.array(returns)


def training_episodes(output: Path) -> tuple[np.ndarray, np.ndarray]:
    """Lengths and returns of the training episodes, from SB3's ``*.monitor.csv`` (``monitor.load_results``)."""
    if not list(output.glob("*.monitor.csv")):
        return np.array([], dtype=int), np.array([])
    episodes = load_results(str(output))  # sorted by wall-clock, as the episodes happened
    return episodes["l"].to_numpy(dtype=int), episodes["r"].to_numpy(dtype=float)


def plot_learning_curve(output: Path, env_id: str, random_mean: float) -> Path:
    evaluations = np.load(output / "evaluations.npz")
    steps, results = evaluations["timesteps"], evaluations["results"]
    figure, axis = subplots(figsize=(7, 4))
    mean, std = results.mean(1), results.std(1)
    axis.plot(steps, mean, "o-", label="ACHGNDyna, evaluation (deterministic)")
    axis.fill_between(steps, mean - std, mean + std, alpha=0.2)
    lengths, returns = training_episodes(output)
    if len(returns):
        axis.plot(np.cumsum(lengths), returns, ".", alpha=0.6, label="training episodes")
    axis.axhline(random_mean, color="gray", ls="--", label="random policy")
    axis.set_xlabel("environment steps")
    axis.set_ylabel("episode return")
    axis.set_title(f"ACHGNDyna on {env_id}")
    axis.legend(loc="best", fontsize=8)
    figure.tight_layout()
    path = output / "learning_curve.png"
    figure.savefig(path, dpi=100)
    return path


def reference_sac_steps(env_id: str, paths: tuple[Path, ...] = REFERENCES) -> dict[str, list[int | None]]:
    """SAC's steps to the threshold per seed in the committed benchmarks (empty: none), keyed by where and how:
    ``"rl-pendulum-v1-mbpo: sac, 10 updates per step"``."""
    found = {}
    for path in paths:
        if not path.exists():
            continue
        settings = json.loads((path.parent / "settings.json").read_text())
        for row in json.loads(path.read_text())["rows"]:
            if row["system"] != env_id or not row["algo"].startswith("sac"):
                continue
            # the updates per step: the bracket's, else the benchmark's SAC keywords', else the benchmark's 1
            bracket = re.search(r"gradient_steps=(\d+)", row["algo"])
            updates = int(bracket.group(1)) if bracket else settings["sac_kwargs"].get("gradient_steps", 1)
            found[f"{path.parent.name}: {row['algo']}, {updates} updates per step"] = row["steps_to_threshold"]
    return found


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m sb3_achgn.dyna", description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Pendulum-v1", help="a system's short name or any Gymnasium id")
    parser.add_argument("--timesteps", type=int, default=5000, help="the most environment steps of training")
    parser.add_argument(
        "--world-model", default=None,
        help="a world-model registry name (default: AC-HGN in its best form for the task, as ACHGNDyna chooses)",
    )  # fmt: skip
    parser.add_argument(
        "--branch-starts", choices=("replay", "whole_range"), default=None,
        help="where imagined branches start: replay states, or half of them over the task's whole range (default: "
        "as ACHGNDyna chooses: the whole range for a world model that reads the task's coordinates)",
    )  # fmt: skip
    parser.add_argument(
        "--clip-sigma", type=float, default=None,
        help="drop imagined observations beyond this many standard deviations of the real ones (default: 10 with "
        "replay starts, none with whole-range starts)",
    )  # fmt: skip
    parser.add_argument("--eval-freq", type=int, default=250, help="environment steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--learning-starts", type=int, default=250)
    parser.add_argument("--threshold", type=float, default=None, help="stop at this return (default: the task's)")
    parser.add_argument("--max-episode-steps", type=int, default=None, help="shorter episodes (default: the env's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--output", type=Path, default=None, help="folder (default: runs/achgn_dyna-<time>)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (default: one on a terminal)")
    args = parser.parse_args(argv)
    env_id = resolve_env_id(args.env)
    threshold = args.threshold if args.threshold is not None else RETURN_THRESHOLDS.get(env_id)
    output = args.output or default_output("achgn_dyna")
    output.mkdir(parents=True, exist_ok=True)

    env_kwargs = {} if args.max_episode_steps is None else {"max_episode_steps": args.max_episode_steps}
    env = make_vec_env(env_id, n_envs=1, seed=args.seed, monitor_dir=str(output), env_kwargs=env_kwargs)
    eval_env = make_vec_env(env_id, n_envs=1, seed=args.seed + 1, env_kwargs=env_kwargs)
    stop = None if threshold is None else StopTrainingOnRewardThreshold(reward_threshold=threshold, verbose=0)
    callback = EvalCallback(
        eval_env, n_eval_episodes=args.eval_episodes, eval_freq=args.eval_freq, log_path=str(output), verbose=0,
        callback_on_new_best=stop,
    )  # fmt: skip
    model = ACHGNDyna(
        "MlpPolicy", env, world_model=args.world_model, learning_starts=args.learning_starts,
        model_learning_starts=args.learning_starts, branch_starts=args.branch_starts, clip_sigma=args.clip_sigma,
        seed=args.seed, device=args.device,
    )  # fmt: skip
    model.learn(args.timesteps, callback=callback, progress_bar=show_progress() and not args.no_progress)
    model.save(output / "model")
    evaluations = np.load(output / "evaluations.npz")
    reached = [int(step) for step, value in zip(evaluations["timesteps"], evaluations["results"].mean(1), strict=True)
               if threshold is not None and value >= threshold]  # fmt: skip

    final_env = make_vec_env(env_id, n_envs=1, seed=args.seed + 2, env_kwargs=env_kwargs)
    returns, _ = evaluate_policy(model, final_env, n_eval_episodes=args.eval_episodes, return_episode_rewards=True)
    random_returns = random_policy_returns(env_id, args.eval_episodes, args.seed + 2, env_kwargs)
    curve = plot_learning_curve(output, env_id, float(random_returns.mean()))
    result = {
        "env": env_id,
        "timesteps": model.num_timesteps,
        "threshold": threshold,
        "steps_to_threshold": reached[0] if reached else None,
        "eval_mean": float(np.mean(returns)),
        "eval_std": float(np.std(returns)),
        "random_mean": float(random_returns.mean()),
        "sac_steps_to_threshold": reference_sac_steps(env_id),
        "files": {"model": output / "model.zip", "learning_curve": curve, "evaluations": output / "evaluations.npz"},
    }
    scale = SCALES.get(env_id, "returns in [0, 1000]" if env_id.startswith("sb3_achgn/") else "")
    where = f"{model.world_model_name}, {model.branch_starts} branches"
    print(f"ACHGNDyna ({where}) on {env_id}, {model.num_timesteps} steps, seed {args.seed} ({scale}):")
    print(f"  mean evaluation return {result['eval_mean']:.1f} ± {result['eval_std']:.1f} over {args.eval_episodes} "
          f"episodes; random policy {result['random_mean']:.1f}")  # fmt: skip
    if threshold is not None:
        solved = f"at {result['steps_to_threshold']} steps" if reached else f"not within {model.num_timesteps} steps"
        print(f"  threshold {threshold:g} reached {solved} (evaluations every {args.eval_freq} steps)")
    for algo, steps in result["sac_steps_to_threshold"].items():
        listed = ", ".join("not reached" if step is None else str(step) for step in steps)
        print(f"  SAC to the same threshold in docs/results/{algo}: {listed} steps, one per seed")
    for name, path in result["files"].items():
        print(f"  {name}: {path}")
    return result

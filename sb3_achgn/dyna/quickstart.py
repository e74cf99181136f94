"""``python -m sb3_achgn.dyna`` (``make run``): train ACHGNDyna briefly, evaluate it against a random policy, plot.

Trains on one system (the pendulum swing-up by default) with SB3's progress bar and an ``EvalCallback``, then
evaluates the final policy and a uniformly random one on the same seeded evaluation episodes, writes the
learning curve (``learning_curve.png`` beside ``evaluations.npz`` and the training ``monitor.csv``) and saves
the agent (``model.zip``).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_achgn.benchmarks.plots import subplots
from sb3_achgn.data.preview import default_output
from sb3_achgn.dyna.dyna import ACHGNDyna
from sb3_achgn.envs.registration import resolve_env_id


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
    """Lengths and returns of the training episodes from SB3's ``*.monitor.csv`` (a JSON line, then a CSV)."""
    lengths, returns = [], []
    for path in sorted(output.glob("*.monitor.csv")):
        with path.open() as file:
            file.readline()  # the metadata line
            for row in csv.DictReader(file):
                lengths.append(int(row["l"]))
                returns.append(float(row["r"]))
    return np.array(lengths), np.array(returns)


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


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m sb3_achgn.dyna", description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="pendulum", help="a system's short name or any Gymnasium id")
    parser.add_argument("--timesteps", type=int, default=15_000, help="environment steps of training")
    parser.add_argument("--world-model", default="achgn", help="a world-model registry name")
    parser.add_argument("--eval-freq", type=int, default=2500, help="environment steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=3)
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument("--max-episode-steps", type=int, default=None, help="shorter episodes (default: the env's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--output", type=Path, default=None, help="folder (default: runs/achgn_dyna-<time>)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    env_id = resolve_env_id(args.env)
    output = args.output or default_output("achgn_dyna")
    output.mkdir(parents=True, exist_ok=True)

    env_kwargs = {} if args.max_episode_steps is None else {"max_episode_steps": args.max_episode_steps}
    env = make_vec_env(env_id, n_envs=1, seed=args.seed, monitor_dir=str(output), env_kwargs=env_kwargs)
    eval_env = make_vec_env(env_id, n_envs=1, seed=args.seed + 1, env_kwargs=env_kwargs)
    callback = EvalCallback(
        eval_env, n_eval_episodes=args.eval_episodes, eval_freq=args.eval_freq, log_path=str(output), verbose=0
    )
    model = ACHGNDyna(
        "MlpPolicy", env, world_model=args.world_model, learning_starts=args.learning_starts,
        model_learning_starts=args.learning_starts, seed=args.seed, device=args.device,
    )  # fmt: skip
    model.learn(args.timesteps, callback=callback, progress_bar=not args.no_progress)
    model.save(output / "model")

    final_env = make_vec_env(env_id, n_envs=1, seed=args.seed + 2, env_kwargs=env_kwargs)
    returns, _ = evaluate_policy(model, final_env, n_eval_episodes=args.eval_episodes, return_episode_rewards=True)
    random_returns = random_policy_returns(env_id, args.eval_episodes, args.seed + 2, env_kwargs)
    curve = plot_learning_curve(output, env_id, float(random_returns.mean()))
    result = {
        "env": env_id,
        "timesteps": args.timesteps,
        "eval_mean": float(np.mean(returns)),
        "eval_std": float(np.std(returns)),
        "random_mean": float(random_returns.mean()),
        "files": {"model": output / "model.zip", "learning_curve": curve, "evaluations": output / "evaluations.npz"},
    }
    print(f"ACHGNDyna ({args.world_model}) on {env_id}, {args.timesteps} steps, seed {args.seed}:")
    print(f"  mean evaluation return {result['eval_mean']:.1f} ± {result['eval_std']:.1f} over {args.eval_episodes} "
          f"episodes; random policy {result['random_mean']:.1f}")  # fmt: skip
    for name, path in result["files"].items():
        print(f"  {name}: {path}")
    return result

"""Why a Dreamer falls back: one ACHGNDreamer run, probed every ``every`` environment steps.

    python -m sb3_achgn.benchmarks.dreamer_probe --system pendulum --world-model achgn --seed 1 --output DIR

At every probe the agent acts deterministically for one evaluation episode (its own seed, so that the training's
random streams are untouched), and the probe writes what could explain a return that falls: the actor's mean |μ|
before the tanh, its log sigma and the fraction of saturated actions (|tanh μ| > 0.95) on 32 states of the episode; the
critic's V(s) there against the real discounted return-to-go; the imagined λ-return of those states; the world
model's 1- and 16-step error along the episode with its own actions, and the reward the model's predicted states
earn against the real one; the refits so far. ``probe.csv`` and ``probe.png`` go to ``--output``
(docs/dreamer.md, "Why the Dreamer fell back", reads them).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch as th
import tyro

from sb3_achgn.utils.cli import parse_assignments
from sb3_achgn.utils.progress import show_progress

PROBE_STATES = 32
"""States of each evaluation episode the actor and critic are read on (evenly spaced)."""
COLUMNS = ("return", "actor_mean_abs", "action_saturation", "value", "return_to_go", "imagined_return", "mae_16")


@dataclass
class ProbeArgs:
    """One Dreamer run, probed."""

    system: str = "pendulum"
    """One of the seven systems (or a Gymnasium id with closed-form rewards)."""
    world_model: str = "achgn"
    """The Dreamer's world model (a registry name)."""
    seed: int = 1
    """The agent's seed (the evaluation episodes use 10_000 + step)."""
    timesteps: int = 5000
    """Environment steps."""
    every: int = 250
    """Steps between probes."""
    output: Path = Path("runs/dreamer-probe")
    """Folder for probe.csv, probe.png and settings.json."""
    kwargs: list[str] = field(
        default_factory=lambda: [
            "learning_starts=1000", "gradient_steps=1", "model_train_freq=1000", "model_gradient_steps=1000",
        ]
    )  # fmt: skip
    """ACHGNDreamer keywords as KEY=VALUE (default: the RL benchmark's Dreamer runs, one model update per step)."""
    stop_refits_at: int | None = None
    """From this step on, no more refits (an intervention: does the fall come with a refit?); None: refits go on."""
    torch_threads: int = 1
    """Torch threads."""


def returns_to_go(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """``(T + 1,)``: the discounted sum of the rewards from each step on, 0 after the last."""
    following = np.zeros(len(rewards) + 1)
    for t in reversed(range(len(rewards))):
        following[t] = rewards[t] + gamma * following[t + 1]
    return following


def evaluation_episode(agent: Any, env: Any, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One deterministic episode: observations ``(T + 1, o)``, actions ``(T, a)`` in [-1, 1], rewards ``(T,)``."""
    obs, _ = env.reset(seed=seed)
    observations, actions, rewards, done = [obs], [], [], False
    while not done:
        action, _ = agent.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        actions.append(agent.policy.scale_action(action))
        rewards.append(reward)
        done = terminated or truncated
    return np.asarray(observations, np.float32), np.asarray(actions, np.float32), np.asarray(rewards, np.float64)


def probe(agent: Any, env: Any, step: int) -> dict[str, float]:
    """The probe's row at ``step`` (the module's docstring says what each entry is)."""
    from sb3_achgn.data.dataset import Windows
    from sb3_achgn.dreamer.dreamer import SATURATED
    from sb3_achgn.world_models import predict
    from sb3_achgn.world_models.evaluation import score

    observations, actions, rewards = evaluation_episode(agent, env, 10_000 + step)
    horizon = agent.imagination_horizon
    starts = np.linspace(0, len(actions) - horizon - 1, PROBE_STATES).astype(int)
    to_go = returns_to_go(rewards, agent.gamma)
    row = {"step": step, "return": float(rewards.sum()), "return_to_go": float(to_go[starts].mean())}
    states = th.as_tensor(observations[starts])
    with th.no_grad():
        mean, log_std, _ = agent.actor.get_action_dist_params(agent._policy_input(states))
        row["actor_mean_abs"] = float(mean.abs().mean())
        row["actor_log_std"] = float(log_std.mean())
        row["action_saturation"] = float((th.tanh(mean).abs() > SATURATED).float().mean())
        row["value"] = float(agent.critic(agent._policy_input(states)).mean())
    if agent.last_refit is None:
        return row
    random_state = agent._random_state()  # the imagination draws the actor's noise: put the streams back after
    with th.no_grad():
        returns = agent._behaviour_losses(states)[2]
    agent._set_random_state(random_state)
    row["imagined_return"] = float(returns[0].mean())
    windows = Windows(
        np.stack([observations[i : i + horizon + 1] for i in starts]),
        np.stack([actions[i : i + horizon] for i in starts]),
        np.stack([rewards[i : i + horizon] for i in starts]),
    )
    predictions = predict(agent.world_model, windows)  # (W, H + 1, obs_dim), once for the error and the reward
    per_step = score(predictions, windows).per_step
    row["mae_1"], row["mae_16"] = float(per_step[0]), float(per_step[-1])
    predicted = th.as_tensor(predictions, dtype=th.float32)
    with th.no_grad():
        env_actions = agent._to_env_action(th.as_tensor(windows.actions).flatten(0, 1))
        imagined = agent._imagined_reward(predicted[:, :-1].flatten(0, 1), env_actions, predicted[:, 1:].flatten(0, 1))
    row["imagined_reward"], row["real_reward"] = float(imagined.mean()), float(windows.rewards.mean())
    return row


def run(args: ProbeArgs) -> pd.DataFrame:
    """Train the probed Dreamer; write and return its rows."""
    import gymnasium as gym
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_achgn.dreamer import ACHGNDreamer
    from sb3_achgn.envs.registration import resolve_env_id

    th.set_num_threads(args.torch_threads)
    env_id = resolve_env_id(args.system)
    agent = ACHGNDreamer(
        "MlpPolicy", make_vec_env(env_id, n_envs=1, seed=args.seed), world_model=args.world_model, seed=args.seed,
        device="cpu", **parse_assignments(args.kwargs),
    )  # fmt: skip
    eval_env = gym.make(env_id)
    rows: list[dict[str, float]] = []

    class Probe(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.refits, self.last = 0, None

        def _on_step(self) -> bool:
            if args.stop_refits_at is not None and self.num_timesteps == args.stop_refits_at:
                agent.model_train_freq = args.timesteps + 1  # no refit is due again within the run
            if agent.last_refit is not self.last:
                self.last, self.refits = agent.last_refit, self.refits + 1
            if self.num_timesteps % args.every == 0:
                rows.append({**probe(agent, eval_env, self.num_timesteps), "refits": self.refits})
            return True

    agent.learn(args.timesteps, callback=Probe(), progress_bar=show_progress())
    frame = pd.DataFrame(rows)
    args.output.mkdir(parents=True, exist_ok=True)
    frame.to_csv(args.output / "probe.csv", index=False)
    settings = {**asdict(args), "output": str(args.output)}
    (args.output / "settings.json").write_text(json.dumps(settings, indent=2) + "\n")
    plot(frame, args, args.output / "probe.png")
    return frame


def plot(frame: pd.DataFrame, args: ProbeArgs, path: Path) -> None:
    """Return, actor |μ| and saturation, value against return-to-go, model error; a vertical line at the first probe
    after each refit."""
    from sb3_achgn.utils.figures import subplots

    fig, axes = subplots(4, 1, figsize=(7.0, 9.0), sharex=True)
    refits = frame["step"][frame["refits"].diff().fillna(frame["refits"]) > 0]
    axes[0].plot(frame["step"], frame["return"], marker="o")
    axes[0].set_ylabel("evaluation return")
    axes[1].semilogy(frame["step"], frame["actor_mean_abs"], marker="o", label="actor |μ| (pre-tanh)")
    axes[1].set_ylabel("|μ|")
    twin = axes[1].twinx()
    twin.plot(frame["step"], frame["action_saturation"], color="tab:red", linestyle="--", label="saturated")
    twin.set_ylabel("saturated fraction")
    axes[2].plot(frame["step"], frame["value"], marker="o", label="critic V(s)")
    axes[2].plot(frame["step"], frame["return_to_go"], marker="s", label="real return-to-go")
    if "imagined_return" in frame:
        axes[2].plot(frame["step"], frame["imagined_return"], linestyle=":", label="imagined λ-return")
    axes[2].legend(fontsize=8)
    if "mae_16" in frame:
        axes[3].plot(frame["step"], frame["mae_16"], marker="o")
    axes[3].set_ylabel("16-step MAE on the episode")
    axes[3].set_xlabel("environment steps")
    for ax in axes:
        for step in refits:
            ax.axvline(step, color="0.8", linewidth=0.8)
    title = f"ACHGNDreamer ({args.world_model}) on {args.system}, seed {args.seed}"
    axes[0].set_title(f"{title}; grey: the first probe after a refit", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> pd.DataFrame:
    return run(tyro.cli(ProbeArgs, args=argv, description=__doc__.splitlines()[0]))


if __name__ == "__main__":
    main()

"""``python -m sb3_achgn.data``: generate a dataset for each system, summarise it and draw it.

For every system: N trajectories of L steps with uniform random actions (:func:`generate_trajectories`),
saved as ``<system>.npz`` (with every state's rendered frame, ``frames``, under ``--render SIZE``); one summary
line; and ``<system>.png``, a rendered frame of the first trajectory's last state beside a plot of its generalized
coordinates and rewards.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table
from tqdm.auto import tqdm

from sb3_achgn.data.dataset import TrajectoryDataset
from sb3_achgn.data.generate import generate_trajectories
from sb3_achgn.envs import get_physics_spec, make, parse_systems
from sb3_achgn.utils.figures import subplots
from sb3_achgn.utils.paths import default_output
from sb3_achgn.utils.progress import show_progress


def draw(dataset: TrajectoryDataset, path: Path, trajectory: int = 0) -> Path:
    """Rendered last frame of one trajectory beside its coordinates and rewards over time."""
    spec = get_physics_spec(dataset.system)
    q, q_dot = spec.obs_to_generalized(dataset.observations[trajectory])
    env = make(spec.name, render_mode="rgb_array", width=360, height=300)
    env.reset(seed=dataset.seed)  # Gymnasium renders only after a reset
    env.unwrapped.set_state(q[-1], q_dot[-1])
    frame = env.render()
    env.close()

    time_axis = np.arange(dataset.length + 1) * dataset.dt
    figure, (image, coords) = subplots(1, 2, figsize=(10, 3.6), gridspec_kw={"width_ratios": [1, 1.6]})
    image.imshow(frame)
    image.set_axis_off()
    image.set_title(f"{spec.name} at t = {time_axis[-1]:.2f} s")
    for i, (kind, name) in enumerate(zip(spec.coordinates, spec.coordinate_names, strict=True)):
        if kind == "slide":
            coords.plot(time_axis, q[:, i], label=f"{name} [m]")
        else:  # arctan2 wraps at pi; unwrap for a continuous curve
            coords.plot(time_axis, np.unwrap(q[:, i]), label=f"{name} [rad]")
    coords.plot(time_axis[1:], dataset.rewards[trajectory], "k--", lw=1, label="reward")
    coords.set_xlabel("time [s]")
    coords.set_title("uniform random actions, trajectory 0")
    coords.legend(loc="best", fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    return path


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(prog="python -m sb3_achgn.data", description=__doc__.splitlines()[0])
    parser.add_argument("--systems", default="all", help="'all' or a comma-separated list, e.g. pendulum,cartpole")
    parser.add_argument("--n-trajectories", type=int, default=64, help="trajectories per system (N)")
    parser.add_argument("--length", type=int, default=500, help="steps per trajectory (L)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="MuJoCo rollout threads (default: all CPUs)")
    parser.add_argument("--output", type=Path, default=None, help="folder to write to (default: runs/data-<time>)")
    parser.add_argument("--no-pictures", action="store_true", help="skip the rendered pictures")
    parser.add_argument(
        "--render", type=int, default=None, metavar="SIZE",
        help="also render every state into SIZE x SIZE RGB frames, saved in the .npz as 'frames' (e.g. 64)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    systems = parse_systems(args.systems)
    output = args.output or default_output("data")
    output.mkdir(parents=True, exist_ok=True)

    table = Table(title=f"{args.n_trajectories} trajectories x {args.length} steps per system, seed {args.seed}")
    for column in ("system", "obs", "act", "dt", "steps/s", "mean reward", "max |q|", "max |dq/dt|"):
        table.add_column(column, justify="left" if column == "system" else "right")
    for name in tqdm(systems, desc="systems", disable=not show_progress()):
        start = time.perf_counter()
        dataset = generate_trajectories(
            name, args.n_trajectories, args.length, args.seed, n_threads=args.threads, render=args.render
        )
        rate = dataset.n_trajectories * dataset.length / (time.perf_counter() - start)
        dataset.save(output / f"{name}.npz")
        spec = get_physics_spec(name)
        q, q_dot = spec.obs_to_generalized(dataset.observations)
        table.add_row(
            name,
            str(spec.obs_dim),
            str(spec.act_dim),
            f"{spec.dt:g}",
            f"{rate:,.0f}",
            f"{dataset.rewards.mean():.4f}",
            f"{np.abs(q).max():.3f}",
            f"{np.abs(q_dot).max():.3f}",
        )
        if not args.no_pictures:
            draw(dataset, output / f"{name}.png")
    console = Console()
    console.print(table)
    console.print(f"Datasets{'' if args.no_pictures else ' and pictures'} written to [bold]{output}[/bold]")
    return output

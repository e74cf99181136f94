"""``python -m sb3_achgn.benchmarks.speed``: speed figures of benchmarks.md, as ratios measured side by side.

Section ``world_model``: training throughput (transitions per second through a 16-step unroll, forward, backward
and an Adam step) of AC-HGN with the hand-written Hamiltonian gradient, against the same model and batch with
the autograd reference (``autograd.grad(create_graph=True)``), and optionally the hand-written one under
``torch.compile`` (checked to agree with eager first); alternating in one process, medians over repeats.

Section ``data``: environment steps per second of the batched generator (``mujoco.rollout``, all cores)
against a Python loop over ``env.step`` (an env from ``gymnasium.make``, as a user makes it), on the same
system, seed and kind of actions, alternating the two in one process; medians over repeats.

Section ``dyna`` (``dyna_speed``): ACHGNDyna's wall-clock per environment step against plain SAC's with the same
settings, alternating rounds in one process, and the imagination throughput (imagined transitions per second).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import torch as th
from rich.console import Console
from tqdm.auto import tqdm

from sb3_achgn.benchmarks.common import command_line, machine_info, machine_line, write_report
from sb3_achgn.benchmarks.dyna_speed import bench_dyna, dyna_markdown
from sb3_achgn.benchmarks.world_model_speed import bench_world_model, world_model_markdown
from sb3_achgn.data.generate import generate_trajectories, generate_with_env_loop
from sb3_achgn.data.preview import default_output, parse_systems


def steps_per_second(generator: Any, system: str, n_trajectories: int, length: int, **kwargs: Any) -> float:
    start = time.perf_counter()
    generator(system, n_trajectories, length, **kwargs)
    return n_trajectories * length / (time.perf_counter() - start)


def bench_data(
    systems: list[str],
    batched_trajectories: int,
    loop_trajectories: int,
    length: int,
    repeats: int,
    threads: int | None,
) -> list[dict[str, Any]]:
    """Median steps/s of the batched generator and of the env.step loop, per system."""
    rows = []
    for name in tqdm(systems, desc="data generation"):
        batched, loop = [], []
        for repeat in range(repeats):
            batched.append(
                steps_per_second(
                    generate_trajectories, name, batched_trajectories, length, seed=repeat, n_threads=threads
                )
            )
            loop.append(steps_per_second(generate_with_env_loop, name, loop_trajectories, length, seed=repeat))
        rows.append(
            {
                "system": name,
                "batched_steps_per_s": statistics.median(batched),
                "loop_steps_per_s": statistics.median(loop),
                "ratio": statistics.median(batched) / statistics.median(loop),
                "batched_runs": batched,
                "loop_runs": loop,
            }
        )
    return rows


def data_markdown(rows: list[dict[str, Any]], settings: dict[str, Any]) -> str:
    lines = [
        "### Batched data generation against a loop over env.step",
        "",
        f"{settings['batched_trajectories']} (batched) and {settings['loop_trajectories']} (loop) trajectories of "
        f"{settings['length']} steps, medians of {settings['repeats']} alternating repeats, "
        f"rollout threads: {settings['threads'] or 'all cores'}.",
        "",
        "| system | mujoco.rollout (steps/s) | env.step loop (steps/s) | ratio |",
        "|---|---:|---:|---:|",
    ]
    for row in rows:
        lines.append(
            f"| {row['system']} | {row['batched_steps_per_s']:,.0f} | {row['loop_steps_per_s']:,.0f} | "
            f"{row['ratio']:.1f}x |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m sb3_achgn.benchmarks.speed", description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=["all", "world_model", "dyna", "data"], default="all", help="section to run")
    parser.add_argument("--systems", default="all", help="data section: 'all' or a comma-separated list")
    parser.add_argument("--batched-trajectories", type=int, default=256)
    parser.add_argument("--loop-trajectories", type=int, default=8)
    parser.add_argument("--length", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="MuJoCo rollout threads (default: all cores)")
    parser.add_argument("--wm-system", default="cart2pole", help="world-model section: the system's sizes")
    parser.add_argument("--wm-width", type=int, default=256)
    parser.add_argument("--wm-batch", type=int, default=256)
    parser.add_argument("--wm-unroll", type=int, default=16)
    parser.add_argument("--wm-iterations", type=int, default=10, help="training steps per timed round")
    parser.add_argument(
        "--compile", action="store_true", help="also time the hand-written gradient under torch.compile"
    )
    parser.add_argument("--dyna-system", default="pendulum", help="dyna section: the system")
    parser.add_argument("--dyna-world-model", default="achgn", help="dyna section: ACHGNDyna's world model")
    parser.add_argument("--dyna-steps", type=int, default=500, help="dyna section: environment steps per round")
    parser.add_argument("--torch-threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--output", type=Path, default=None, help="folder for speed.json and speed.md")
    args = parser.parse_args(argv)
    if args.torch_threads:
        th.set_num_threads(args.torch_threads)
    machine = machine_info()
    command = command_line("sb3_achgn.benchmarks.speed", argv)
    report: dict[str, Any] = {"command": command, "machine": machine}
    sections = [f"## Speed benchmark\n\n`{command}`\n\n{machine_line(machine)}\n"]
    if args.only in ("all", "world_model"):
        report["world_model"] = bench_world_model(
            args.wm_system, args.wm_width, args.wm_batch, args.wm_unroll, args.wm_iterations, args.repeats, args.compile
        )
        sections.append(world_model_markdown(report["world_model"]))
    if args.only in ("all", "dyna"):
        report["dyna"] = bench_dyna(args.dyna_system, args.dyna_world_model, args.dyna_steps, args.repeats)
        sections.append(dyna_markdown(report["dyna"]))
    if args.only in ("all", "data"):
        settings = {key: getattr(args, key) for key in ("batched_trajectories", "loop_trajectories", "length")}
        settings.update(repeats=args.repeats, threads=args.threads)
        rows = bench_data(
            parse_systems(args.systems),
            args.batched_trajectories,
            args.loop_trajectories,
            args.length,
            args.repeats,
            args.threads,
        )
        report["data"] = {"settings": settings, "rows": rows}
        sections.append(data_markdown(rows, settings))
    markdown = "\n".join(sections)
    json_path, _ = write_report(args.output or default_output("speed"), "speed", report, markdown)
    console = Console()
    console.print(markdown)
    console.print(f"Written to [bold]{json_path.parent}[/bold]")
    return report


if __name__ == "__main__":
    main()

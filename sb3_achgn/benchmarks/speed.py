"""``python -m sb3_achgn.benchmarks.speed``: speed figures of docs/benchmarks.md, as ratios measured side by side.

Section ``world_model``: training throughput (transitions per second through a 16-step unroll, forward, backward
and an Adam step) of AC-HGN with the hand-written Hamiltonian gradient, against the same model and batch with
the autograd reference (``autograd.grad(create_graph=True)``), and optionally the hand-written one under
``torch.compile`` (checked to agree with eager first); alternating in one process, medians over repeats.

Section ``forms`` (``form_speed``): milliseconds per gradient step of the Hamiltonian models' forms (the mechanical
AC-HGN as registered and as it was, AC-HGN in coordinates, the LNN, the residual MLP) against the paper-form AC-HGN,
alternating rounds in one process.

Section ``ensemble``: wall-clock per gradient step of a :class:`WorldModelEnsemble` of 7 members (each its own batch)
against one member with the same batch, against 7 separate members stepped one after another, and against one member
on all 7 batches at once (the same arithmetic, dense), for AC-HGN and ``dnn_residual``; alternating rounds in one
process, medians over repeats. Then what the ensemble is for: one model and an ensemble of 7 (5 elites) fitted alike
on pendulum data from whole-range initial states, and their held-out open-loop MAE (``--ens-accuracy-steps 0`` skips
it).

Section ``data``: environment steps per second of the batched generator (``mujoco.rollout``, all cores)
against a Python loop over ``env.step`` (an env from ``gymnasium.make``, as a user makes it), on the same
system, seed and kind of actions, alternating the two in one process; medians over repeats. Beside them, in the same
rounds, the batched generator that also renders every state (``render=32`` and ``render=64``: one frame per step
drawn by Mesa's EGL on the CPU), on fewer trajectories (``--render-trajectories``), and its rate against the plain one.

Section ``dyna`` (``dyna_speed``): ACHGNDyna's wall-clock per environment step against SB3's SAC at the same
updates per step, one row per world model, alternating rounds in one process; and the wall-clock of one world-model
refit (a fixed number of gradient steps) with the replay buffer filled to 1e4 and to 1e6 transitions, and their ratio.

Section ``pixels`` (``pixel_speed``): wall-clock of one gradient step of the pixel world models at each frame size,
against the state-vector AC-HGN with the same batch and window, alternating rounds in one process.

Section ``dreamer`` (``dreamer_speed``): ACHGNDreamer's wall-clock per environment step against SAC at one update per
step (a behaviour update through the model for the Dreamer), with its world model's updates per step on top, one row
per world model, alternating rounds in one process.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import pandas as pd
import torch as th
from rich.console import Console
from tqdm.auto import tqdm

from sb3_achgn.benchmarks.common import command_line, machine_info, machine_line, write_report
from sb3_achgn.benchmarks.dreamer_speed import bench_dreamer_step_cost, dreamer_markdown
from sb3_achgn.benchmarks.dyna_speed import bench_refit_cost, bench_step_cost, dyna_markdown
from sb3_achgn.benchmarks.form_speed import FORM_VARIANTS, bench_forms, forms_markdown
from sb3_achgn.benchmarks.pixel_speed import bench_pixels, pixel_markdown
from sb3_achgn.benchmarks.world_model_speed import (
    bench_ensemble,
    bench_ensemble_accuracy,
    bench_world_model,
    ensemble_accuracy_markdown,
    ensemble_markdown,
    world_model_markdown,
)
from sb3_achgn.data.generate import generate_trajectories, generate_with_env_loop
from sb3_achgn.envs.registration import parse_systems
from sb3_achgn.utils.cli import parse_assignments
from sb3_achgn.utils.paths import default_output
from sb3_achgn.utils.progress import show_progress
from sb3_achgn.utils.tables import markdown_table

SECTIONS = ("world_model", "forms", "ensemble", "dyna", "dreamer", "data", "pixels")
"""The report's sections, in order; ``--only`` picks one."""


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
    render_sizes: tuple[int, ...] = (),
    render_trajectories: int = 8,
) -> list[dict[str, Any]]:
    """Median steps/s of the batched generator and of the env.step loop, per system; and of the batched generator
    rendering frames of each of ``render_sizes`` (on ``render_trajectories`` trajectories), in the same rounds."""
    rows = []
    for name in tqdm(systems, desc="data generation", disable=not show_progress()):
        batched, loop = [], []
        rendered: dict[str, list[float]] = {str(size): [] for size in render_sizes}
        for repeat in range(repeats):
            batched.append(
                steps_per_second(
                    generate_trajectories, name, batched_trajectories, length, seed=repeat, n_threads=threads
                )
            )
            loop.append(steps_per_second(generate_with_env_loop, name, loop_trajectories, length, seed=repeat))
            for size in render_sizes:
                rendered[str(size)].append(
                    steps_per_second(
                        generate_trajectories, name, render_trajectories, length, seed=repeat, n_threads=threads,
                        render=size,
                    )
                )  # fmt: skip
        row = {
            "system": name,
            "batched_steps_per_s": statistics.median(batched),
            "loop_steps_per_s": statistics.median(loop),
            "ratio": statistics.median(batched) / statistics.median(loop),
            "batched_runs": batched,
            "loop_runs": loop,
        }
        if render_sizes:
            medians = {size: statistics.median(runs) for size, runs in rendered.items()}
            row["rendered_steps_per_s"] = medians
            row["rendered_ratio"] = {size: rate / row["batched_steps_per_s"] for size, rate in medians.items()}
            row["rendered_runs"] = rendered
        rows.append(row)
    return rows


def data_markdown(rows: list[dict[str, Any]], settings: dict[str, Any]) -> str:
    """The data-generation table: a row per system, steps/s of both generators and their ratio."""
    frame = pd.DataFrame(
        [
            {
                "system": row["system"],
                "mujoco.rollout (steps/s)": f"{row['batched_steps_per_s']:,.0f}",
                "env.step loop (steps/s)": f"{row['loop_steps_per_s']:,.0f}",
                "ratio": f"{row['ratio']:.1f}x",
            }
            for row in rows
        ],
        columns=["system", "mujoco.rollout (steps/s)", "env.step loop (steps/s)", "ratio"],
    )
    lines = [
        "### Batched data generation against a loop over env.step",
        "",
        f"{settings['batched_trajectories']} (batched) and {settings['loop_trajectories']} (loop) trajectories of "
        f"{settings['length']} steps, medians of {settings['repeats']} alternating repeats, "
        f"rollout threads: {settings['threads'] or 'all cores'}.",
        "",
        markdown_table(frame, align=("left", "right", "right", "right")),
    ]
    sizes = settings.get("render_sizes") or ()
    if sizes and all("rendered_steps_per_s" in row for row in rows):
        columns = ["system", "mujoco.rollout (steps/s)"]
        for size in sizes:
            columns += [f"+ {size} px frames (steps/s)", f"slowdown {size} px"]
        records = []
        for row in rows:
            record = {"system": row["system"], "mujoco.rollout (steps/s)": f"{row['batched_steps_per_s']:,.0f}"}
            for size in sizes:
                record[f"+ {size} px frames (steps/s)"] = f"{row['rendered_steps_per_s'][str(size)]:,.0f}"
                record[f"slowdown {size} px"] = f"{1 / row['rendered_ratio'][str(size)]:,.0f}x"
            records.append(record)
        lines += [
            "",
            "### Batched data generation with rendered frames",
            "",
            "The batched generator rendering every state (`generate_trajectories(..., render=size)`, one frame per "
            f"step, drawn on the CPU) on {settings['render_trajectories']} trajectories of {settings['length']} "
            "steps, in the same rounds as the table above; slowdown: the plain generator's rate over its rate.",
            "",
            markdown_table(pd.DataFrame(records, columns=columns), align=("left", *["right"] * (len(columns) - 1))),
        ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m sb3_achgn.benchmarks.speed", description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=["all", *SECTIONS], default="all", help="section to run")
    parser.add_argument("--systems", default="all", help="data section: 'all' or a comma-separated list")
    parser.add_argument("--batched-trajectories", type=int, default=256)
    parser.add_argument("--loop-trajectories", type=int, default=8)
    parser.add_argument("--length", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="MuJoCo rollout threads (default: all cores)")
    parser.add_argument(
        "--render-sizes", default="32,64", help="data section: frame sizes to generate with, comma-separated ('': none)"
    )
    parser.add_argument(
        "--render-trajectories", type=int, default=8, help="data section: trajectories of the rendering generator"
    )
    parser.add_argument("--wm-system", default="cart2pole", help="world-model section: the system's sizes")
    parser.add_argument("--wm-width", type=int, default=256)
    parser.add_argument("--wm-batch", type=int, default=256)
    parser.add_argument("--wm-unroll", type=int, default=16)
    parser.add_argument("--wm-iterations", type=int, default=10, help="training steps per timed round")
    parser.add_argument(
        "--compile", action="store_true", help="also time the hand-written gradient under torch.compile"
    )
    parser.add_argument(
        "--form-variants",
        default=";".join(FORM_VARIANTS),
        help="forms section: world models, name or name[key=value,...], separated by ';' (the first is the reference)",
    )
    parser.add_argument("--form-system", default="acrobot", help="forms section: the system's sizes")
    parser.add_argument("--form-batch", type=int, default=64, help="forms section: windows per batch")
    parser.add_argument("--form-unroll", type=int, default=16, help="forms section: steps per window")
    parser.add_argument("--form-iterations", type=int, default=10, help="forms section: steps per timed round")
    parser.add_argument("--ens-members", default="achgn,dnn_residual", help="ensemble section: member models")
    parser.add_argument("--ens-system", default="pendulum", help="ensemble section: the system's sizes")
    parser.add_argument("--ens-size", type=int, default=7, help="ensemble section: members")
    parser.add_argument("--ens-batch", type=int, default=64, help="ensemble section: windows per member")
    parser.add_argument("--ens-unroll", type=int, default=16, help="ensemble section: steps per window")
    parser.add_argument("--ens-iterations", type=int, default=10, help="ensemble section: steps per timed round")
    parser.add_argument("--ens-device", default="cpu", help="ensemble section: torch device")
    parser.add_argument(
        "--ens-accuracy-steps", type=int, default=1500, help="ensemble accuracy: gradient steps per fit (0: skip it)"
    )
    parser.add_argument("--ens-elites", type=int, default=5, help="ensemble accuracy: elites that predict")
    parser.add_argument("--ens-trajectories", type=int, default=100, help="ensemble accuracy: training trajectories")
    parser.add_argument("--ens-val-trajectories", type=int, default=25, help="ensemble accuracy: validation ones")
    parser.add_argument("--ens-test-trajectories", type=int, default=50, help="ensemble accuracy: test ones")
    parser.add_argument("--ens-length", type=int, default=200, help="ensemble accuracy: steps per trajectory")
    parser.add_argument("--dyna-system", default="Pendulum-v1", help="dyna section: the system or Gymnasium id")
    parser.add_argument(
        "--dyna-world-models", "--dyna-world-model", default="achgn", help="dyna section: world models, comma-separated"
    )
    parser.add_argument("--dyna-ensemble-size", type=int, default=7, help="dyna section: world-model members")
    parser.add_argument("--dyna-gradient-steps", type=int, default=10, help="dyna section: updates per env step, both")
    parser.add_argument("--dyna-branches-per-step", type=int, default=100, help="dyna section: imagined branches/step")
    parser.add_argument("--dyna-steps", type=int, default=500, help="dyna section: environment steps per round")
    parser.add_argument("--dyna-learning-starts", type=int, default=500, help="dyna section: learning starts, both")
    parser.add_argument(
        "--dyna-kwargs", nargs="+", default=[], metavar="KEY=VALUE",
        help="dyna section: further ACHGNDyna keywords, e.g. --dyna-kwargs real_ratio=0.25 rollout_horizon=2",
    )  # fmt: skip
    parser.add_argument(
        "--dyna-refit-sizes", default="10000,1000000", help="dyna refit cost: replay-buffer sizes, comma-separated"
    )
    parser.add_argument("--dyna-refit-steps", type=int, default=500, help="dyna refit cost: gradient steps per refit")
    parser.add_argument("--dyna-device", default="cpu", help="dyna section: torch device")
    parser.add_argument("--dreamer-system", default="pendulum", help="dreamer section: the system or Gymnasium id")
    parser.add_argument("--dreamer-world-models", default="achgn,dnn", help="dreamer section: comma-separated")
    parser.add_argument(
        "--dreamer-model-updates", type=int, default=10, help="dreamer section: world-model updates per env step"
    )
    parser.add_argument("--dreamer-model-train-freq", type=int, default=250, help="dreamer section: steps per refit")
    parser.add_argument("--dreamer-steps", type=int, default=250, help="dreamer section: steps per round (a multiple)")
    parser.add_argument("--dreamer-learning-starts", type=int, default=500, help="dreamer section: learning starts")
    parser.add_argument(
        "--dreamer-kwargs", nargs="+", default=[], metavar="KEY=VALUE",
        help="dreamer section: further ACHGNDreamer keywords, e.g. --dreamer-kwargs imagination_horizon=8",
    )  # fmt: skip
    parser.add_argument("--pixel-system", default="pendulum", help="pixels section: the system")
    parser.add_argument(
        "--pixel-models",
        default="pixel_achgn,pixel_dnn,pixel_achgn:per_frame,pixel_dnn:per_frame",
        help="pixels section: pixel world models, name or name:encoder (stacked by default)",
    )
    parser.add_argument("--pixel-sizes", default="32,64", help="pixels section: frame sizes, comma-separated")
    parser.add_argument("--pixel-batch", type=int, default=16, help="pixels section: windows per batch")
    parser.add_argument("--pixel-unroll", type=int, default=12, help="pixels section: steps per window")
    parser.add_argument("--pixel-iterations", type=int, default=5, help="pixels section: steps per timed round")
    parser.add_argument("--torch-threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--output", type=Path, default=None, help="folder for speed.json and speed.md")
    args = parser.parse_args(argv)
    dyna_kwargs = parse_assignments(args.dyna_kwargs, "--dyna-kwargs item")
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
    if args.only in ("all", "forms"):
        report["forms"] = bench_forms(
            args.form_system, tuple(v.strip() for v in args.form_variants.split(";") if v.strip()), args.form_batch,
            args.form_unroll, args.form_iterations, args.repeats,
        )  # fmt: skip
        sections.append(forms_markdown(report["forms"]))
    if args.only in ("all", "ensemble"):
        report["ensemble"] = bench_ensemble(
            tuple(args.ens_members.split(",")), args.ens_system, args.ens_size, args.ens_batch, args.ens_unroll,
            args.ens_iterations, args.repeats, args.ens_device,
        )  # fmt: skip
        sections.append(ensemble_markdown(report["ensemble"]))
        if args.ens_accuracy_steps > 0:
            report["ensemble"]["accuracy"] = bench_ensemble_accuracy(
                tuple(args.ens_members.split(",")), args.ens_system, args.ens_size, args.ens_elites,
                args.ens_accuracy_steps, args.ens_batch, args.ens_trajectories, args.ens_val_trajectories,
                args.ens_test_trajectories, args.ens_length, args.ens_unroll, device=args.ens_device,
            )  # fmt: skip
            sections.append(ensemble_accuracy_markdown(report["ensemble"]["accuracy"]))
    if args.only in ("all", "dyna"):
        world_models = tuple(args.dyna_world_models.split(","))
        # The step cost's early stopping (model_patience, model_gradient_steps as its cap) is not the refit cost's,
        # which runs --dyna-refit-steps steps without it.
        early_stopping = ("model_patience", "model_gradient_steps")
        refit_kwargs = {key: value for key, value in dyna_kwargs.items() if key not in early_stopping}
        report["dyna"] = {
            "step_cost": bench_step_cost(
                args.dyna_system, world_models, args.dyna_ensemble_size, args.dyna_gradient_steps,
                args.dyna_branches_per_step, args.dyna_steps, args.repeats, args.dyna_learning_starts,
                dyna_kwargs, device=args.dyna_device,
            ),
            "refit_cost": [
                bench_refit_cost(
                    args.dyna_system, name, [int(float(size)) for size in args.dyna_refit_sizes.split(",")],
                    args.dyna_refit_steps, args.dyna_ensemble_size, args.repeats, dyna_kwargs=refit_kwargs,
                    device=args.dyna_device,
                )
                for name in world_models
            ],
        }  # fmt: skip
        sections.append(dyna_markdown(report["dyna"]))
    if args.only in ("all", "dreamer"):
        report["dreamer"] = bench_dreamer_step_cost(
            args.dreamer_system, tuple(args.dreamer_world_models.split(",")), args.dreamer_model_updates,
            args.dreamer_model_train_freq, args.dreamer_steps, args.repeats, args.dreamer_learning_starts,
            parse_assignments(args.dreamer_kwargs, "--dreamer-kwargs item"), device=args.dyna_device,
        )  # fmt: skip
        sections.append(dreamer_markdown(report["dreamer"]))
    if args.only in ("all", "data"):
        settings = {key: getattr(args, key) for key in ("batched_trajectories", "loop_trajectories", "length")}
        render_sizes = tuple(int(size) for size in args.render_sizes.split(",") if size.strip())
        settings.update(
            repeats=args.repeats, threads=args.threads, render_sizes=render_sizes,
            render_trajectories=args.render_trajectories,
        )  # fmt: skip
        rows = bench_data(
            parse_systems(args.systems),
            args.batched_trajectories,
            args.loop_trajectories,
            args.length,
            args.repeats,
            args.threads,
            render_sizes,
            args.render_trajectories,
        )
        report["data"] = {"settings": settings, "rows": rows}
        sections.append(data_markdown(rows, settings))
    if args.only in ("all", "pixels"):
        report["pixels"] = bench_pixels(
            args.pixel_system, args.pixel_models.split(","), [int(size) for size in args.pixel_sizes.split(",")],
            args.pixel_batch, args.pixel_unroll, args.pixel_iterations, args.repeats,
        )  # fmt: skip
        sections.append(pixel_markdown(report["pixels"]))
    markdown = "\n".join(sections)
    json_path, _ = write_report(args.output or default_output("speed"), "speed", report, markdown)
    console = Console()
    console.print(markdown, markup=False)  # model keywords in brackets are not rich markup
    console.print(f"Written to [bold]{json_path.parent}[/bold]")
    return report


if __name__ == "__main__":
    main()

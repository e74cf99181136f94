"""``python -m sb3_achgn.benchmarks.rl``: model-free agents against their Dyna with each world model (paper Fig. 4).

What it measures (docs/benchmarks.md, "Reinforcement-learning benchmark"): for every (system, algorithm, seed), the
deterministic evaluation return every ``--eval-freq`` steps, every training episode's return, and the wall-clock
per environment step (training only: the evaluations' time is measured and subtracted). Every algorithm gets
the same agent settings (``--sac-kwargs``: the updates per step above all), the same budget and the same seeds.
``sac``, ``crossq`` and ``tqc`` are the model-free agents (SB3's SAC, sb3-contrib's CrossQ and TQC); a world-model
name alone (``achgn``) is ACHGNDyna (SAC) with it, and ``crossq:achgn`` / ``tqc:dnn_residual`` the Dyna over
CrossQ / TQC. An algorithm may carry agent or Dyna keywords in brackets, to compare variants:
``achgn[rollout_horizon=5,real_ratio=0.25]``, ``sac[gradient_steps=4]`` or ``crossq:achgn[branches_per_step=50]``.
Every mapping on this command line is KEY=VALUE items with Python-literal values: ``--sac-kwargs gradient_steps=10
'policy_kwargs={"net_arch": [256, 256]}'``, ``--system-timesteps pendulum=20000``, ``--threshold pendulum=300``.

Each run is its own process (``--jobs`` of them at a time, one torch thread each by default; they die with the
benchmark) and writes ``runs/<system>/<algo>/seed<k>.csv`` (rows ``eval`` and ``episode``: step, return,
wall-clock) and, last, ``seed<k>.json`` (its settings and timings): a run with its JSON is finished and is skipped
when the benchmark is started again, so a long benchmark resumes. The report (``summary.md`` / ``summary.json`` /
``summary.csv``) holds first the model's effect (every Dyna algorithm beside its model-free base at the same agent
keywords), then the interquartile mean of normalized scores over systems with stratified-bootstrap intervals
(rliable's, with ``performance_profile.png``), then per system the global normalized regret, the steps to each
system's return threshold, the final returns (mean and IQM) and the milliseconds per environment step as a ratio to
SAC's, with the command line and the machine, and last each Dyna's world-model error (whole-range and replay);
``learning_curves.png`` draws the evaluation returns with 95 % bands, ``model_error.png`` the world models' error.

The modules: :mod:`.rl_presets` (presets, algorithm specs), :mod:`.rl_runs` (one run, resuming, reading back),
:mod:`.rl_workers` (the processes), :mod:`.rl_metrics` (the measures), :mod:`.rl_report` (tables and figures).
"""

from __future__ import annotations

import argparse
import json
import math
from contextlib import closing
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markdown import Markdown
from tqdm.auto import tqdm

from sb3_achgn.benchmarks.common import command_line
from sb3_achgn.benchmarks.rl_metrics import (
    aggregate_scores,
    base_of,
    best_final_returns,
    checkpoint_returns,
    convergence_episode,
    final_return,
    global_normalized_regret,
    local_normalized_regret,
    mean_ci,
    model_effect,
    normalized_score,
    score_matrices,
    seconds_to_threshold,
    steps_to_threshold,
    summarize,
    time_to_threshold,
)
from sb3_achgn.benchmarks.rl_presets import (
    BASE_AGENTS,
    DYNA_AGENTS,
    DYNA_MODELS,
    PRESETS,
    RUN_SETTINGS,
    THRESHOLDS,
    RLPreset,
    algo_label,
    parse_algo,
    run_path,
    slug,
    split_algo,
)
from sb3_achgn.benchmarks.rl_report import (
    markdown_checkpoints,
    markdown_model_effect,
    markdown_summary,
    plot_learning_curves,
    report,
    write_summary_csv,
)
from sb3_achgn.benchmarks.rl_runs import Run, check_finished_run, read_run, read_runs, run_one, run_one_star
from sb3_achgn.benchmarks.rl_workers import run_in_processes
from sb3_achgn.envs.registration import resolve_env_id
from sb3_achgn.utils.cli import (
    check_writable_folder,
    nonnegative_int,
    parse_assignments,
    positive_int,
    split_top_level,
)
from sb3_achgn.utils.paths import default_output
from sb3_achgn.utils.progress import show_progress

__all__ = [
    "BASE_AGENTS", "DYNA_AGENTS", "DYNA_MODELS", "PRESETS", "RUN_SETTINGS", "THRESHOLDS", "RLPreset", "Run",
    "aggregate_scores", "algo_label", "base_of", "best_final_returns", "build_parser", "check_finished_run",
    "checkpoint_returns", "convergence_episode", "final_return", "global_normalized_regret", "local_normalized_regret",
    "main", "markdown_checkpoints", "markdown_model_effect", "markdown_summary", "mean_ci", "model_effect",
    "normalized_score", "parse_algo", "plot_learning_curves", "preset_from_args", "read_run", "read_runs",
    "report", "run_one", "run_path", "score_matrices", "seconds_to_threshold", "slug", "split_algo",
    "steps_to_threshold", "summarize", "time_to_threshold", "write_summary_csv",
]  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_achgn.benchmarks.rl", description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )  # fmt: skip
    parser.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    parser.add_argument("--systems", help="comma-separated short names or Gymnasium ids (default: the preset's)")
    parser.add_argument(
        "--algos", help="comma-separated: sac, crossq, tqc, a world model (ACHGNDyna: achgn, dnn_residual, ...), "
        "crossq:<model>, tqc:<model>, dreamer:<model> (ACHGNDreamer), each optionally name[key=value,...]",
    )  # fmt: skip
    parser.add_argument("--seeds", help="comma-separated seeds (default: the preset's)")
    parser.add_argument(
        "--timesteps", type=positive_int, help="steps per run on every system (replaces per-system budgets)"
    )
    parser.add_argument(
        "--system-timesteps", action="extend", nargs="+", default=[], metavar="SYSTEM=STEPS",
        help="the budget of some systems (repeatable); every algorithm on one gets the same",
    )  # fmt: skip
    parser.add_argument("--eval-freq", type=positive_int)
    parser.add_argument("--eval-episodes", type=positive_int)
    parser.add_argument("--learning-starts", type=nonnegative_int)
    parser.add_argument("--max-episode-steps", type=positive_int)
    parser.add_argument(
        "--frame-size", type=positive_int,
        help="observe the systems through 3 stacked frames of this many pixels (CnnPolicy)",
    )  # fmt: skip
    parser.add_argument(
        "--sac-kwargs", nargs="+", metavar="KEY=VALUE",
        help="agent keywords for every algorithm (SAC, CrossQ, TQC), e.g. gradient_steps=10 "
        "'policy_kwargs={\"net_arch\": [256, 256]}'",
    )  # fmt: skip
    parser.add_argument(
        "--dyna-kwargs", nargs="+", metavar="KEY=VALUE",
        help="Dyna keywords for every Dyna algorithm, e.g. rollout_horizon=5 real_ratio=0.25",
    )  # fmt: skip
    parser.add_argument(
        "--dreamer-kwargs", nargs="+", metavar="KEY=VALUE",
        help="ACHGNDreamer keywords for every dreamer:<model> algorithm, e.g. model_gradient_steps=2000",
    )  # fmt: skip
    parser.add_argument(
        "--threshold", action="extend", nargs="+", default=[], metavar="SYSTEM=VALUE",
        help="the return threshold of some of the systems run (steps to threshold)",
    )  # fmt: skip
    parser.add_argument("--regret", choices=("global", "local"), default="global")
    parser.add_argument("--jobs", type=positive_int, default=1, help="runs in parallel processes")
    parser.add_argument("--torch-threads", type=positive_int, default=1, help="torch threads per run")
    parser.add_argument("--output", type=Path, help="folder (default: runs/rl-<time>); finished runs are skipped")
    parser.add_argument("--report-only", action="store_true", help="only rebuild the report from finished runs")
    return parser


def _keywords(items: list[str], flag: str) -> dict[str, Any]:
    if any(item.lstrip().startswith("{") for item in items):
        raise ValueError(f"{flag} takes KEY=VALUE items, not JSON: e.g. {flag} gradient_steps=10")
    return parse_assignments(items, f"{flag} item")


def _system_budgets(items: list[str], systems: tuple[str, ...]) -> dict[str, int]:
    budgets = {}
    for item in items:
        (system, value), *_ = parse_assignments([item], "--system-timesteps item").items()
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ValueError(f"cannot read --system-timesteps {item!r}: write SYSTEM=STEPS, e.g. pendulum=20000")
        if system not in systems:
            raise ValueError(
                f"--system-timesteps names {system!r}, which is not among the systems {', '.join(systems)}"
            )
        budgets[system] = value
    return budgets


def thresholds_from_args(items: list[str], systems: tuple[str, ...] | None = None) -> dict[str, float]:
    """The return thresholds: :data:`THRESHOLDS` with ``--threshold SYSTEM=VALUE`` items over them; with
    ``systems``, an item must name one of them (another name would be ignored)."""
    thresholds = dict(THRESHOLDS)
    for system, value in parse_assignments(items, "--threshold item").items():
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ValueError(f"cannot read --threshold {system}={value!r}: write SYSTEM=VALUE, e.g. pendulum=300")
        if systems is not None and system not in systems:
            raise ValueError(
                f"--threshold names {system!r}, which is not among the systems {', '.join(systems)}: a threshold "
                "is given by the system's name as --systems gives it"
            )
        thresholds[system] = float(value)
    return thresholds


def preset_from_args(args: argparse.Namespace) -> RLPreset:
    preset = PRESETS[args.preset]
    changes: dict[str, Any] = {}
    if args.systems:
        changes["systems"] = tuple(split_top_level(args.systems))
    if args.algos:
        changes["algos"] = tuple(split_top_level(args.algos))
    if args.seeds:
        seeds = split_top_level(args.seeds)
        if not all(seed.lstrip("-").isdigit() for seed in seeds):
            raise ValueError(f"--seeds takes comma-separated integers, e.g. --seeds 0,1,2; got {args.seeds!r}")
        changes["seeds"] = tuple(int(seed) for seed in seeds)
    for name in ("timesteps", "eval_freq", "eval_episodes", "learning_starts", "max_episode_steps", "frame_size"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    if args.timesteps is not None or args.system_timesteps:
        # --timesteps replaces every per-system budget; --system-timesteps then sets some again.
        budgets = {} if args.timesteps is not None else dict(preset.system_timesteps)
        budgets.update(_system_budgets(args.system_timesteps, changes.get("systems", preset.systems)))
        changes["system_timesteps"] = budgets
    if args.sac_kwargs is not None:
        changes["sac_kwargs"] = _keywords(args.sac_kwargs, "--sac-kwargs")
    if args.dyna_kwargs is not None:
        changes["dyna_kwargs"] = _keywords(args.dyna_kwargs, "--dyna-kwargs")
    if args.dreamer_kwargs is not None:
        changes["dreamer_kwargs"] = _keywords(args.dreamer_kwargs, "--dreamer-kwargs")
    preset = replace(preset, **changes)
    if not (preset.systems and preset.algos and preset.seeds):
        raise ValueError("nothing to run: give at least one system, one algorithm and one seed")
    for system in preset.systems:
        resolve_env_id(system)  # an unknown name fails here, before any process starts
    for algo in preset.algos:
        parse_algo(algo)
    return preset


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = build_parser()
    args = parser.parse_args(argv)
    output = args.output or default_output("rl")
    try:  # argparse's usage error (exit code 2), as for a flag's type, before any run starts
        preset = preset_from_args(args)
        thresholds = thresholds_from_args(args.threshold, preset.systems)
    except ValueError as error:
        parser.error(str(error))
    try:
        check_writable_folder(output)
    except ValueError as error:
        parser.error(f"--output: {error}")
    command = command_line("sb3_achgn.benchmarks.rl", argv)
    settings = output / "settings.json"
    if args.report_only and settings.exists():  # the report names the command that ran the runs
        command = json.loads(settings.read_text())["command"]
    if not args.report_only:
        progress = show_progress()
        jobs = []
        for system in preset.systems:
            for seed in preset.seeds:
                for algo in preset.algos:
                    path = run_path(output, system, algo, seed)
                    if path.with_suffix(".json").exists():
                        check_finished_run(path, preset, system)
                    else:
                        # SB3's own bar inside a run only where it is the one process drawing
                        jobs.append(
                            (system, algo, seed, preset, output, args.torch_threads, progress and args.jobs == 1)
                        )
        output.mkdir(parents=True, exist_ok=True)  # after the check: a refused resume leaves settings.json as it was
        settings.write_text(json.dumps({"command": command, **asdict(preset)}, indent=2) + "\n")
        total = len(preset.systems) * len(preset.algos) * len(preset.seeds)
        print(f"RL benchmark: {total} runs, {total - len(jobs)} already finished, {len(jobs)} to run -> {output}")
        with (
            tqdm(total=len(jobs), desc="RL runs", unit="run", disable=not progress) as bar,
            closing(run_in_processes(run_one_star, jobs, args.jobs)) as results,
        ):
            for job, result in results:
                system, algo, seed = job[:3]
                bar.set_postfix_str(f"{system} {algo} seed {seed}: {result['ms_per_step']:.1f} ms/step")
                bar.update()
    result = report(output, thresholds, command, args.regret)
    Console().print(Markdown(result["markdown"]))
    drawn = ", ".join(path.name for path in result["figures"])
    print(f"report: {output / 'summary.md'}; figures: {drawn} beside it")
    return {"output": output, **result}


if __name__ == "__main__":
    main()

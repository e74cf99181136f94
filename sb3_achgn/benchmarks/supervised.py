"""``python -m sb3_achgn.benchmarks.supervised``: open-loop test MAE of the world models (paper Table 2 / Table 3).

What it measures (docs/achgn.md, "Supervised protocol"): for every system and every model, the mean absolute error of
32-step open-loop predictions (from the first observation and the actions alone, raw observation units, all
steps and observation dimensions) on windows of held-out test trajectories, with a 95% confidence interval over
windows, beside the paper's published number. Every model of a system trains on the same data, for the same
number of gradient steps, from the same seed, with early stopping on validation trajectories split from the
training ones; the wall-clock of each training is recorded.

Outputs in ``--output``: ``results.csv`` (one row per run, appended as runs finish, so ``--resume`` can skip
them), ``per_step.csv``, ``table.md`` / ``table.json``, ``supervised_mae.png`` (like the paper's Figure 2),
``error_per_step.png`` and the trained models under ``models/<system>_<model>.pt``.
"""

from __future__ import annotations

import argparse
import ast
import inspect
import json
import multiprocessing
import textwrap
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, fields
from itertools import pairwise
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch as th
import yaml
from tqdm.auto import tqdm

from sb3_achgn.benchmarks.common import command_line, machine_info, machine_line, publish
from sb3_achgn.benchmarks.plots import error_per_step_plot, supervised_bar_chart
from sb3_achgn.benchmarks.supervised_energy import hamiltonian_models, write_energy_report
from sb3_achgn.benchmarks.supervised_results import (
    LABELS,
    append_result,
    fmt,
    markdown_report,
    overall,
    paper_mae,
    read_results,
)
from sb3_achgn.data import TEST_WINDOW_STEPS, Windows, generate_trajectories
from sb3_achgn.envs.registration import parse_systems
from sb3_achgn.envs.systems import find_system
from sb3_achgn.utils.paths import default_output
from sb3_achgn.world_models import (
    PAPER_MODELS,
    REGULARIZED_MODELS,
    WORLD_MODELS,
    TrainerConfig,
    TrainingDivergedError,
    UnknownWorldModelError,
    WorldModelTrainer,
    evaluate,
    make_world_model,
    save_world_model,
)

TEST_SEED_OFFSET = 1000
"""Test trajectories are generated with ``seed + TEST_SEED_OFFSET``, so they share no trajectory with training."""

_TRAINER_FIELDS = ("gradient_steps", "batch_size", "learning_rate", "eval_every", "patience", "seed")


@dataclass
class CpuPreset:
    """The default: the whole 7 systems x 6 models table in about 35 minutes on 2 CPU cores with ``--jobs 2``."""

    train_trajectories: int = 300
    """Training trajectories per system, validation ones included (uniform random actions, env resets)."""
    length: int = 1000
    """Steps per training trajectory."""
    test_trajectories: int = 100
    """Held-out test trajectories per system (generated with seed + 1000)."""
    test_length: int = 1000
    """Steps per test trajectory; they are cut into non-overlapping 32-step windows."""
    initial_states: str = "paper"
    """Where trajectories start: 'paper' (each env's reset, hanging at rest) or 'whole_range' (angles uniform on the
    circle, velocities over each system's typical range: data that swing, as an agent's do)."""
    test_windows: int = 2000
    """32-step test windows per system, a random subset of those cut from the test trajectories."""
    val_fraction: float = 0.1
    """Fraction of the training trajectories held out for validation (early stopping, best-model selection)."""
    val_windows: int = 500
    """32-step validation windows, a random subset of those cut from the validation trajectories."""
    window_steps: int = 16
    """Steps T of the training windows (the unroll the loss backpropagates through)."""
    window_stride: int = 4
    """Steps between the starts of consecutive training windows of a trajectory."""
    gradient_steps: int = 4000
    """Optimizer steps per model, the same for every model (fewer if early stopping triggers)."""
    batch_size: int = 64
    """Training windows per gradient step."""
    learning_rate: float | None = None
    """AdamW learning rate; unset: each model's recommended one (HGN family 3e-3, DNN 1e-3, LNN 3e-4)."""
    eval_every: int = 500
    """Gradient steps between validation evaluations."""
    patience: int = 4
    """Validation evaluations without improvement before stopping early (0: never)."""
    seed: int = 0
    """Seeds the data, the split, the window subsets, model initialisation and batch sampling."""


@dataclass
class SmokePreset(CpuPreset):
    """Seconds on a laptop: for tests, and to see that everything runs."""

    train_trajectories: int = 16
    length: int = 200
    test_trajectories: int = 48
    test_length: int = 200
    test_windows: int = 256
    val_fraction: float = 0.25
    val_windows: int = 64
    window_stride: int = 8
    gradient_steps: int = 40
    batch_size: int = 32
    eval_every: int = 20
    patience: int = 0


@dataclass
class PaperPreset(CpuPreset):
    """The paper's data sizes (7200 x 1000 train, 10000 test windows of 32 steps), trained to convergence.

    The paper tests on 10000 separate 32-step trajectories; ours starting from the env's reset distribution (rest
    plus 0.01 noise) would test only the neighbourhood of rest, so, as in the cpu preset, the windows are cut from
    long held-out trajectories (``--test-trajectories 10000 --test-length 32`` follows the paper to the letter).
    """

    train_trajectories: int = 7200
    test_trajectories: int = 330
    test_windows: int = 10000
    val_fraction: float = 0.05
    val_windows: int = 2000
    window_stride: int = 8
    gradient_steps: int = 100_000
    batch_size: int = 128
    eval_every: int = 1000
    patience: int = 10


PRESETS: dict[str, type[CpuPreset]] = {"smoke": SmokePreset, "cpu": CpuPreset, "paper": PaperPreset}


class SystemData(NamedTuple):
    """The windows every model of one system is trained, validated and tested on."""

    train: Windows
    val: Windows
    test: Windows


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (CleanRL style), for ``--help``."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    return {
        node.target.id: after.value.value
        for node, after in pairwise(body)
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
        if isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)
    }


def parse_models(text: str) -> list[str]:
    """``"all"`` (Table 2's six), ``"regularized"`` (achgn and Table 3's variants) or a comma-separated list."""
    groups = {"all": list(PAPER_MODELS), "regularized": ["achgn", *REGULARIZED_MODELS]}
    names = groups.get(text.strip().lower()) or [name.strip() for name in text.split(",") if name.strip()]
    for name in (name for name in names if name not in WORLD_MODELS):
        valid = ", ".join(WORLD_MODELS)
        raise UnknownWorldModelError(f"Unknown world model {name!r}. Valid: 'all', 'regularized' or among {valid}.")
    return list(dict.fromkeys(names))


def read_world_model_kwargs(path: Path) -> dict[tuple[str, str], dict[str, Any]]:
    """``(system, model) -> keywords`` from rl-zoo style YAML (``zoo_configs/``, ``python -m sb3_achgn.tune``'s
    ``best.yml``): entries ``<env id or system>: {world_model: <name>, world_model_kwargs: {...}}``, other keys and
    entries of other environments ignored."""
    entries = yaml.safe_load(Path(path).read_text()) or {}
    found = {}
    for env, entry in entries.items() if isinstance(entries, dict) else ():
        spec = find_system(str(env))
        if spec is not None and isinstance(entry, dict) and "world_model" in entry:
            kwargs = entry.get("world_model_kwargs") or {}
            if not isinstance(kwargs, dict):
                raise ValueError(f"{path}: world_model_kwargs of {env} must be a mapping, got {kwargs!r}")
            found[spec.name, str(entry["world_model"])] = dict(kwargs)
    return found


def diagnostic_states(system: str, preset: CpuPreset, n: int = 4000) -> np.ndarray:
    """``(n, obs_dim)`` observations of held-out trajectories of the test distribution, for the force diagnostic."""
    trajectories = max(1, min(preset.test_trajectories, -(-n // preset.test_length)))
    seed = preset.seed + TEST_SEED_OFFSET
    data = generate_trajectories(system, trajectories, preset.test_length, seed, initial_states=preset.initial_states)
    observations = data.observations.reshape(-1, data.observations.shape[-1])
    chosen = np.random.default_rng(preset.seed).choice(len(observations), min(n, len(observations)), replace=False)
    return observations[np.sort(chosen)]


def make_data(system: str, preset: CpuPreset) -> SystemData:
    """Generate one system's training, validation and test windows (once, for every model)."""
    dataset = generate_trajectories(
        system, preset.train_trajectories, preset.length, preset.seed, initial_states=preset.initial_states
    )
    train, val = dataset.split(preset.val_fraction, preset.seed)
    seed = preset.seed + TEST_SEED_OFFSET
    held_out = generate_trajectories(
        system, preset.test_trajectories, preset.test_length, seed, initial_states=preset.initial_states
    )
    return SystemData(
        train.windows(preset.window_steps, preset.window_stride),
        val.test_windows(preset.val_windows, TEST_WINDOW_STEPS, seed=preset.seed),
        held_out.test_windows(preset.test_windows, TEST_WINDOW_STEPS, seed=preset.seed),
    )


def train_and_evaluate(
    system: str,
    name: str,
    data: SystemData,
    preset: CpuPreset,
    device: str,
    progress: bool,
    output: Path,
    model_kwargs: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], np.ndarray]:
    """Train one model on one system's data, test it, save it; returns the results row and the per-step MAE.

    :param model_kwargs: the model's keywords on top of the registry's preset (e.g. tuned GECO thresholds).
    """
    th.manual_seed(preset.seed)  # the same initialisation seed for every model
    model = make_world_model(name, system=system, **(model_kwargs or {}))
    shared = {key: getattr(preset, key) for key in _TRAINER_FIELDS}
    config = TrainerConfig(**shared, device=device, progress_bar=progress)
    trainer = WorldModelTrainer(model, config)
    start = time.perf_counter()
    try:
        result = trainer.fit(data.train, data.val)
        steps, best_step, best_val = result.steps, result.best_step, result.best_val_mae
        status = "stopped_early" if result.stopped_early else "ok"
    except TrainingDivergedError as error:  # the model holds its last good state; test that one
        tqdm.write(f"{system}/{name} diverged: {error}")
        steps, best_step, best_val, status = None, None, None, "diverged"
    seconds = time.perf_counter() - start
    test = evaluate(model, data.test)
    paper = paper_mae(system, name)
    row = dict(system=system, model=name, mae=test.mae, ci95=test.ci95, n_windows=test.n_windows)
    row |= dict(train_seconds=seconds, steps=steps, best_step=best_step, nonfinite_steps=trainer.nonfinite_steps)
    row |= dict(paper_mae=paper, best_val_mae=best_val, status=status)
    metadata = {"benchmark": "supervised", "settings": asdict(preset), "test_mae": test.mae}
    save_world_model(model, output / "models" / f"{system}_{name}.pt", metadata=metadata)
    return row, test.per_step


def run_system(
    system: str,
    names: list[str],
    preset: CpuPreset,
    device: str,
    progress: bool,
    output: Path,
    threads: int,
    model_kwargs: dict[tuple[str, str], dict[str, Any]] | None = None,
) -> list[tuple[dict[str, Any], np.ndarray]]:
    """All of one system's runs, in a worker process: the data once, then each model."""
    th.set_num_threads(threads)
    data = make_data(system, preset)
    kwargs = model_kwargs or {}
    return [
        train_and_evaluate(system, name, data, preset, device, progress, output, kwargs.get((system, name)))
        for name in names
    ]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_achgn.benchmarks.supervised", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--preset", choices=list(PRESETS), default="cpu", help="data sizes and budget (default: cpu)")
    parser.add_argument("--systems", default="all", help="'all' or a comma-separated list, e.g. pendulum,cartpole")
    parser.add_argument("--models", default="all", help="'all' (Table 2), 'regularized' (Table 3) or a list")
    parser.add_argument("--output", type=Path, default=None, help="folder (default: runs/supervised-<time>)")
    parser.add_argument("--resume", action="store_true", help="skip the runs already in OUTPUT/results.csv")
    parser.add_argument(
        "--world-model-kwargs",
        type=Path,
        default=None,
        metavar="YAML",
        help="model keywords from rl-zoo style entries (<env id>: {world_model, world_model_kwargs}), such as "
        "zoo_configs/ or the best.yml of python -m sb3_achgn.tune; applied to the runs of those systems and models",
    )
    parser.add_argument("--device", default="cpu", help="torch device for training and testing")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--jobs", type=int, default=1, help="systems trained in parallel processes (default: 1)")
    parser.add_argument(
        "--torch-threads",
        type=int,
        default=1,
        help="torch threads per process (default 1: small models gain nothing from more, and lose much under load)",
    )
    docs = field_docs(CpuPreset)
    for spec in fields(CpuPreset):
        defaults = ", ".join(f"{name} {getattr(preset(), spec.name)}" for name, preset in PRESETS.items())
        parser.add_argument(
            "--" + spec.name.replace("_", "-"),
            type={"int": int, "float": float, "float | None": float, "str": str}[str(spec.type)],
            default=None,
            help=f"{docs[spec.name]} [{defaults}]",
        )
    return parser


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        systems, models = parse_systems(args.systems), parse_models(args.models)
    except ValueError as error:
        parser.error(str(error))
    overrides = {spec.name: getattr(args, spec.name) for spec in fields(CpuPreset)}
    preset = PRESETS[args.preset](**{key: value for key, value in overrides.items() if value is not None})
    settings: dict[str, Any] = {"preset": args.preset, **asdict(preset)}
    model_kwargs: dict[tuple[str, str], dict[str, Any]] = {}
    if args.world_model_kwargs is not None:
        try:
            found = read_world_model_kwargs(args.world_model_kwargs)
        except (OSError, ValueError, yaml.YAMLError) as error:
            parser.error(f"--world-model-kwargs: {error}")
        model_kwargs = {key: value for key, value in found.items() if key[0] in systems and key[1] in models}
        if not model_kwargs:
            entries = ", ".join(f"{system}/{model}" for system, model in found) or "none"
            parser.error(f"{args.world_model_kwargs} has no entry for the runs asked for (its entries: {entries})")
        settings["world_model_kwargs"] = {f"{system}/{model}": kw for (system, model), kw in model_kwargs.items()}
    output: Path = args.output or default_output("supervised")
    output.mkdir(parents=True, exist_ok=True)
    settings_path = output / "settings.json"
    if args.resume and settings_path.exists() and json.loads(settings_path.read_text()) != settings:
        parser.error(f"{output} holds runs with other settings ({settings_path}); resume with the same flags")
    if not args.resume:
        for name in ("results.csv", "per_step.csv"):
            (output / name).unlink(missing_ok=True)
    settings_path.write_text(json.dumps(settings, indent=2) + "\n")
    done, per_step = read_results(output) if args.resume else ({}, {})
    progress = not args.no_progress

    th.set_num_threads(args.torch_threads)
    bar = tqdm(total=len(systems) * len(models), desc="supervised runs", disable=not progress)

    def record(row: dict[str, Any], errors: np.ndarray) -> None:
        append_result(output, row, errors)
        done[row["system"], row["model"]], per_step[row["system"], row["model"]] = row, errors
        bar.update()
        if progress:
            tqdm.write(
                f"{row['system']}/{row['model']}: MAE {fmt(row['mae'])} ± {fmt(row['ci95'], 2)}, "
                f"{row['train_seconds']:.0f} s"
            )

    todo = {system: [model for model in models if (system, model) not in done] for system in systems}
    bar.update(sum(len(models) - len(names) for names in todo.values()))
    todo = {system: names for system, names in todo.items() if names}
    if args.jobs > 1:
        # One process per system at a time; rows are appended here as systems finish.
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=args.jobs, mp_context=context) as pool:
            futures = [
                pool.submit(
                    run_system, system, names, preset, args.device, False, output, args.torch_threads, model_kwargs
                )
                for system, names in todo.items()
            ]
            for future in as_completed(futures):
                for row, errors in future.result():
                    record(row, errors)
    else:
        for system, names in todo.items():
            bar.set_postfix_str(f"{system}: generating data")
            data = make_data(system, preset)
            for name in names:
                bar.set_postfix_str(f"{system}/{name}")
                kwargs = model_kwargs.get((system, name))
                record(*train_and_evaluate(system, name, data, preset, args.device, progress, output, kwargs))
    bar.close()

    rows = [done[system, model] for system in systems for model in models]
    summary = overall(rows, systems, models)
    machine = machine_info()
    command = command_line("sb3_achgn.benchmarks.supervised", argv)
    head = (
        f"## Supervised world-model benchmark (paper Table 2)\n\n`{command}`\n\n{machine_line(machine)}\n\n"
        f"Preset {args.preset}: {json.dumps(asdict(preset))}. Initial states from each env's reset distribution, "
        "actions uniform in [-1, 1] held for one step; test windows of 32 steps predicted open loop from the first "
        f"observation, from trajectories generated with seed + {TEST_SEED_OFFSET}; model hyperparameters are the "
        "registry's presets; the best model by validation MAE is tested."
    )
    markdown = markdown_report(rows, summary, systems, models, head)
    if hamiltonian_models(models):
        bar = tqdm(systems, desc="energy diagnostics", disable=not progress)
        markdown += "\n" + write_energy_report(
            output, {system: diagnostic_states(system, preset) for system in bar}, models
        )
    labels = {model: LABELS.get(model, model) for model in models}
    supervised_bar_chart(rows, summary, systems, models, labels, output / "supervised_mae.png")
    error_per_step_plot(per_step, systems, models, labels, output / "error_per_step.png")
    report = dict(command=command, machine=machine, settings=settings, systems=systems, models=models, rows=rows)
    report |= dict(overall=summary, per_step={f"{s}/{m}": per_step[s, m].tolist() for s in systems for m in models})
    publish(output, "table", report, markdown)
    return report


if __name__ == "__main__":
    main()

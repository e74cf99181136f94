"""``python -m sb3_achgn.tune``: an Optuna study of AC-HGN's GECO thresholds (k_P, k_A, k_C; optionally k_R, nu).

Each trial samples the thresholds (log-uniform, a decade either side of the paper's Table 1 values) and whether
each constraint is on, trains the world model they make on one system's supervised data (``--objective mae``,
the default: validation MAE, minimised) or ACHGNDyna with it (``--objective return``: evaluation return,
maximised), and reports every evaluation so that a MedianPruner stops hopeless trials. A trial that raises
(training that diverges, a non-finite value, any error) is recorded as failed with its ``fail_reason`` and
the study goes on.

Several processes given one ``--storage`` and ``--study-name`` share the study: each runs ``--n-trials`` trials
(Optuna's meaning: per process), the trials add up and none is run twice. A journal file (``*.log``) serves
processes on one machine; a PostgreSQL URL serves machines. An existing study resumes; one made with other
settings is refused. Give each worker its own ``--seed`` (it seeds the sampler only: the data and every trial's
training are seeded by the preset's ``seed``, so trials from all workers compare alike).

Outputs in ``--output``: ``best.yml`` (the best thresholds as a ``zoo_configs`` entry), ``trials.csv``,
``optimization_history.png``, ``param_importances.png``, ``intermediate_values.png`` and, unless ``--storage``
is given, the study itself (``study.log``).
"""

from __future__ import annotations

import argparse
import os
import socket
import warnings
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import optuna
import torch as th
import yaml
from optuna.storages import BaseStorage
from optuna.trial import FrozenTrial
from rich.console import Console

from sb3_achgn.benchmarks.common import command_line
from sb3_achgn.benchmarks.supervised import field_docs
from sb3_achgn.envs.registration import resolve_env_id
from sb3_achgn.envs.systems import UnknownEnvironmentError, get_physics_spec
from sb3_achgn.tune.objectives import MAE_PRESETS, RETURN_PRESETS, MAEObjective, ReturnObjective
from sb3_achgn.tune.report import best_table, best_trial, best_yaml, env_label, save_plots, write_trials_csv
from sb3_achgn.tune.search_space import SearchSpace, parse_constraints
from sb3_achgn.tune.storage import StorageError, open_storage, storage_label
from sb3_achgn.tune.zoo import ZOO_CONFIG, ZooConfigError, base_world_model_kwargs, dyna_hyperparameters, read_entry
from sb3_achgn.utils.paths import default_output

OBJECTIVES = {"mae": "validation MAE", "return": "evaluation return"}
_FIELD_TYPES = {
    "int": (int,),
    "float": (int, float),
    "float | None": (int, float, type(None)),
    "int | None": (int, type(None)),
}


class TuneError(ValueError):
    """A study that cannot be run as asked (an existing study with other settings, an unknown preset field)."""


@dataclass
class TuneResult:
    """A finished (or interrupted) study, its best trial (None if none completed) and the files written."""

    study: optuna.Study
    best: FrozenTrial | None
    output: Path
    files: dict[str, Path | str] = field(default_factory=dict)


def make_sampler(seed: int | None, n_startup_trials: int = 10) -> optuna.samplers.TPESampler:
    """TPE with every argument that Optuna 4 and 5 default differently given explicitly.

    multivariate (4: False, 5: True for one objective) models the thresholds jointly; constant_liar
    (4: False, 5: True) keeps parallel workers from sampling next to each other's running trials.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)  # Optuna 4 marks both experimental
        return optuna.samplers.TPESampler(
            n_startup_trials=n_startup_trials, n_ei_candidates=24, seed=seed, multivariate=True, constant_liar=True
        )


def make_pruner(n_startup_trials: int = 5, n_warmup_steps: int = 0) -> optuna.pruners.MedianPruner:
    """Prune a trial whose latest value is worse than the median of earlier trials' at the same step."""
    return optuna.pruners.MedianPruner(n_startup_trials=n_startup_trials, n_warmup_steps=n_warmup_steps)


def make_preset(objective: str, name: str, overrides: dict[str, Any] | None = None) -> Any:
    """The preset ``name`` of ``objective`` with ``overrides`` (field -> value) applied."""
    presets = MAE_PRESETS if objective == "mae" else RETURN_PRESETS
    if name not in presets:
        raise TuneError(f"Unknown preset {name!r} for --objective {objective}; valid: {', '.join(presets)}")
    cls = presets[name]
    types = {spec.name: str(spec.type) for spec in fields(cls)}
    for key, value in (overrides or {}).items():
        if key not in types:
            raise TuneError(f"Unknown preset field {key!r} for --objective {objective}; valid: {', '.join(types)}")
        allowed = _FIELD_TYPES[types[key]]
        if isinstance(value, bool) or not isinstance(value, allowed):
            raise TuneError(f"Preset field {key} takes {types[key]}, got {value!r}")
    return cls(**(overrides or {}))


def _record_failures(objective: Any) -> Any:
    """The objective, storing which process ran a trial (``worker``: host:pid) and why one failed (``fail_reason``).

    Optuna logs a failed trial's exception but does not store it; the user attribute keeps it in the study.
    """
    worker = f"{socket.gethostname()}:{os.getpid()}"

    def run(trial: optuna.Trial) -> float:
        trial.set_user_attr("worker", worker)
        try:
            return objective(trial)
        except optuna.TrialPruned:
            raise
        except Exception as error:
            trial.set_user_attr("fail_reason", f"{type(error).__name__}: {error}")
            raise

    return run


def tune(
    env: str = "pendulum",
    *,
    objective: str = "mae",
    preset: str = "fast",
    overrides: dict[str, Any] | None = None,
    space: SearchSpace | None = None,
    n_trials: int | None = 20,
    timeout: float | None = None,
    n_jobs: int = 1,
    storage: str | BaseStorage | None = None,
    study_name: str | None = None,
    seed: int = 0,
    output: Path | str | None = None,
    device: str = "cpu",
    progress: bool = True,
    zoo_config: Path | str | None = ZOO_CONFIG,
    sampler_startup_trials: int = 10,
    pruner_startup_trials: int = 5,
    pruner_warmup_steps: int = 0,
    torch_threads: int | None = 1,
) -> TuneResult:
    """Run (or resume, or join) a study of the GECO thresholds on ``env``; see the module docstring.

    :param env: for ``objective="mae"`` one of the seven systems; for ``"return"`` any Gymnasium id as well.
    :param preset: ``smoke``, ``fast``, ``cpu`` or ``paper`` for mae; ``smoke`` or ``fast`` for return.
    :param overrides: preset fields to change, e.g. ``{"gradient_steps": 500}``.
    :param n_trials: trials this call runs (None: until ``timeout``).
    :param n_jobs: trials run in parallel threads of this process (for processes, share a storage).
    :param storage: a journal file ``*.log``, a database URL or an Optuna storage (default: OUTPUT/study.log).
    :param seed: seeds the TPE sampler.
    :param zoo_config: rl-zoo YAML whose entry for the env is the base of every trial (None: none).
    :param torch_threads: torch threads (small models gain nothing from more; None: leave torch's setting).
    """
    if objective not in OBJECTIVES:
        raise TuneError(f"Unknown objective {objective!r}; valid: {', '.join(OBJECTIVES)}")
    if objective == "mae":
        try:
            env_id = get_physics_spec(env).env_id
        except UnknownEnvironmentError as error:
            raise UnknownEnvironmentError(
                f"{error} --objective mae trains on the supervised data of one of these; --objective return takes "
                "any Gymnasium id."
            ) from error
    else:
        env_id = resolve_env_id(env)  # ACHGNDyna runs on any Gymnasium env
    settings_preset = make_preset(objective, preset, overrides)
    space = space or SearchSpace()
    entry = read_entry(env_id, Path(zoo_config) if zoo_config is not None else None)
    base_kwargs = base_world_model_kwargs(entry)
    hyperparameters = dyna_hyperparameters(entry) if objective == "return" else {}
    output = Path(output) if output is not None else default_output("tune")
    if storage is None:
        storage = str(output / "study.log")
    opened = open_storage(storage) if isinstance(storage, str) else storage
    study_name = study_name or f"{env_label(env_id)}-{objective}"
    direction = "minimize" if objective == "mae" else "maximize"
    sampler = make_sampler(seed, sampler_startup_trials)
    pruner = make_pruner(pruner_startup_trials, pruner_warmup_steps)
    study = optuna.create_study(
        storage=opened, sampler=sampler, pruner=pruner, study_name=study_name, direction=direction,
        load_if_exists=True,
    )  # fmt: skip
    settings = {
        "env": env_id, "objective": objective, "preset": preset, "preset_fields": asdict(settings_preset),
        "search_space": space.settings(), "base_world_model_kwargs": base_kwargs, "hyperparameters": hyperparameters,
    }  # fmt: skip
    stored = study.user_attrs.get("settings")
    if stored is None:
        study.set_user_attr("settings", settings)
    elif stored != settings:
        changed = sorted(key for key in settings if stored.get(key) != settings[key])
        raise TuneError(
            f"Study {study_name!r} in {storage_label(opened)} was made with other settings ({', '.join(changed)}: "
            f"{ {key: stored.get(key) for key in changed} }); give the same flags to resume it, or another "
            "--study-name"
        )
    if torch_threads is not None:
        th.set_num_threads(torch_threads)
    if objective == "mae":
        system = env_label(env_id)
        function: MAEObjective | ReturnObjective = MAEObjective(system, settings_preset, space, base_kwargs, device)
        function.data  # noqa: B018  (made once here, before any trial thread can race to make it)
    else:
        function = ReturnObjective(env_id, settings_preset, space, base_kwargs, hyperparameters, device)
    output.mkdir(parents=True, exist_ok=True)
    show_bar = progress and n_jobs == 1 and (n_trials is not None or timeout is not None)
    try:
        study.optimize(
            _record_failures(function), n_trials=n_trials, timeout=timeout, n_jobs=n_jobs, catch=(Exception,),
            gc_after_trial=True, show_progress_bar=show_bar,
        )  # fmt: skip
    except KeyboardInterrupt:  # the trial in progress is recorded as failed; report what there is
        print("Interrupted; reporting the trials finished so far.")
    return finish(study, env_id, space, entry, output, OBJECTIVES[objective], settings, storage_label(opened))


def finish(
    study: optuna.Study,
    env_id: str,
    space: SearchSpace,
    entry: dict[str, Any],
    output: Path,
    value_name: str,
    settings: dict[str, Any],
    storage_text: str,
) -> TuneResult:
    """Write the study's best thresholds, its trials and plots into ``output``; print the best trial as a table."""
    console = Console()
    files: dict[str, Path | str] = {"trials": write_trials_csv(study, output / "trials.csv")}
    best = best_trial(study)
    if best is None:
        console.print(f"No trial of study {study.study_name!r} has completed yet; no best thresholds to write.")
    else:
        console.print(best_table(study, best, space, value_name))
        header = (
            f"Best of Optuna study {study.study_name!r} ({storage_text}): trial {best.number}, {value_name} "
            f"{best.value:.6g}, preset {settings['preset']} ({settings['objective']} objective).\n"
            "This entry replaces the one of zoo_configs/achgn_dyna.yml as it is (the world model's keys are the "
            "tuned ones).\n"
            f"For the supervised benchmark: python -m sb3_achgn.benchmarks.supervised --systems {env_label(env_id)} "
            f"--models {best.user_attrs.get('world_model', 'achgn_all')} --world-model-kwargs {output / 'best.yml'}"
        )
        path = output / "best.yml"
        path.write_text(best_yaml(env_id, best, space, entry, header))
        files["best_yaml"] = path
        print(f"Best thresholds, {path}:\n{path.read_text()}")
    files |= save_plots(study, output, value_name)
    for name, where in files.items():
        print(f"  {name}: {where}")
    if storage_text != "in memory":
        print(f"Watch the study: optuna-dashboard {storage_text}")
    return TuneResult(study, best, output, files)


def _parse_override(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected FIELD=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    return key.strip().replace("-", "_"), yaml.safe_load(value)


def build_parser() -> argparse.ArgumentParser:
    sections = [("--objective mae (the supervised benchmark's)", MAE_PRESETS["cpu"])]
    sections += [("--objective return", RETURN_PRESETS["fast"])]
    epilog = "Preset fields for --set:\n" + "\n".join(
        f"  {title}:\n" + "\n".join(f"    {name}: {doc}" for name, doc in field_docs(cls).items())
        for title, cls in sections
    )
    parser = argparse.ArgumentParser(
        prog="python -m sb3_achgn.tune", description=__doc__.splitlines()[0], epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    add = parser.add_argument
    add("--env", default="pendulum", help="a system's short name or id (return: any Gymnasium id)")
    add("--objective", choices=list(OBJECTIVES), default="mae", help="validation MAE (default) or ACHGNDyna's return")
    add("--preset", default="fast", help="mae: smoke, fast (default), cpu, paper; return: smoke, fast")
    add("--set", dest="overrides", type=_parse_override, action="append", default=[], metavar="FIELD=VALUE",
        help="change a preset field (repeatable), e.g. --set gradient_steps=500")  # fmt: skip
    add("--constraints", default="all", help="constraints tuned: all (default), none or e.g. poisson,action")
    add("--always-on", action="store_true", help="keep the tuned constraints on (do not tune their switches)")
    add("--tune-k-r", action="store_true", help="also tune the reconstruction threshold k_R")
    add("--tune-nu", action="store_true", help="also tune GECO's multiplier rate nu")
    add("--span", type=float, default=10.0, help="ranges are [default / span, default * span] (default 10)")
    add("--n-trials", type=int, default=20, help="trials this process runs (default 20; Optuna's meaning)")
    add("--timeout", type=float, default=None, help="stop starting trials after this many seconds")
    add("--n-jobs", type=int, default=1, help="trials in parallel threads of this process (default 1)")
    add("--storage", default=None, help="journal file *.log or database URL (default: OUTPUT/study.log)")
    add("--study-name", default=None, help="an existing study resumes (default: <system>-<objective>)")
    add("--seed", type=int, default=0, help="seeds the sampler; give each worker its own (default 0)")
    add("--output", type=Path, default=None, help="folder (default: runs/tune-<time>)")
    add("--device", default="cpu", help="torch device of the trials")
    add("--zoo-config", default=str(ZOO_CONFIG), help="rl-zoo YAML whose entry for --env is every trial's base "
        "(default: the project's zoo_configs/achgn_dyna.yml, where it exists; 'none': no base)")  # fmt: skip
    add("--sampler-startup-trials", type=int, default=10, help="random trials before TPE takes over (default 10)")
    add("--pruner-startup-trials", type=int, default=5, help="trials before the pruner prunes (default 5)")
    add("--pruner-warmup-steps", type=int, default=0, help="steps of a trial before it may be pruned (default 0)")
    add("--torch-threads", type=int, default=1, help="torch threads (default 1)")
    add("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str] | None = None) -> TuneResult:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        space = SearchSpace(
            parse_constraints(args.constraints), switches=not args.always_on, k_reconstruction=args.tune_k_r,
            nu=args.tune_nu, span=args.span,
        )  # fmt: skip
    except ValueError as error:
        parser.error(str(error))
    print(command_line("sb3_achgn.tune", argv))
    try:
        return tune(
            args.env, objective=args.objective, preset=args.preset, overrides=dict(args.overrides), space=space,
            n_trials=args.n_trials, timeout=args.timeout, n_jobs=args.n_jobs, storage=args.storage,
            study_name=args.study_name, seed=args.seed, output=args.output, device=args.device,
            progress=not args.no_progress, sampler_startup_trials=args.sampler_startup_trials,
            pruner_startup_trials=args.pruner_startup_trials, pruner_warmup_steps=args.pruner_warmup_steps,
            torch_threads=args.torch_threads, zoo_config=None if args.zoo_config == "none" else args.zoo_config,
        )  # fmt: skip
    except (UnknownEnvironmentError, StorageError, TuneError, ZooConfigError) as error:
        parser.error(str(error))

"""``python -m sb3_achgn.tune``: an Optuna study of AC-HGN's GECO thresholds (k_P, k_A, k_C; optionally k_R, nu).

Each trial samples whether each constraint is on and the thresholds of those that are (log-uniform, a decade
either side of the paper's Table 1 values), trains the world model they make on one system's supervised data
(``--objective mae``, the default: validation MAE, minimised) or ACHGNDyna with it (``--objective return``:
evaluation return, maximised), and reports every evaluation so that a MedianPruner stops hopeless trials (after
three evaluations). A configuration already finished is not trained again (the trial takes its value, or is pruned
with it: ``same_as``). A trial that raises (training that diverges, a non-finite value, any error) is recorded as
failed with its ``fail_reason`` and the study goes on.

Several processes given one ``--storage`` and ``--study-name`` share the study: each runs ``--n-trials`` trials
(Optuna's meaning: per process), the trials add up and none is run twice. A journal file (``*.log``) serves
processes on one machine; a PostgreSQL URL serves machines. An existing study resumes; one made with other
settings is refused; a resumed study goes on from where it was (the sampler's seed is drawn from ``--seed`` and
the number of trials already in the study, so no start-up trial is replayed), and the running trials of workers
that were killed are failed first (:func:`sb3_achgn.tune.storage.fail_stale_trials`). Give each worker its own
``--seed`` (it seeds the sampler only: the data and every trial's training are seeded by the preset's ``seed``,
``--preset-seed``, so trials from all workers compare alike).

Outputs in ``--output``: ``best.yml`` (the best thresholds as a ``zoo_configs`` entry), ``trials.csv``,
``optimization_history.png``, ``param_importances.png``, ``intermediate_values.png`` and, unless ``--storage``
is given, the study itself (``study.log``).
"""

from __future__ import annotations

import typing
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import torch as th
from optuna.storages import BaseStorage
from optuna.trial import FrozenTrial
from rich.console import Console

from sb3_achgn.envs.registration import resolve_env_id
from sb3_achgn.envs.systems import UnknownEnvironmentError, get_physics_spec
from sb3_achgn.tune.objectives import MAEObjective, ReturnObjective
from sb3_achgn.tune.presets import PRESETS, field_problem, preset_fields, preset_settings, with_fields
from sb3_achgn.tune.report import best_table, best_trial, best_yaml, env_label, save_plots, write_trials_csv
from sb3_achgn.tune.search_space import SearchSpace
from sb3_achgn.tune.storage import fail_stale_trials, open_storage, storage_label, worker_name
from sb3_achgn.tune.zoo import ZOO_CONFIG, base_world_model_kwargs, dyna_hyperparameters, read_entry
from sb3_achgn.utils.paths import default_output

OBJECTIVES = {"mae": "validation MAE", "return": "evaluation return"}
PRUNER_WARMUP_EVALUATIONS = 3
"""Evaluations of a trial before the pruner may stop it (the earliest at the third): one or two validations of a
barely trained model say little about where it ends."""


class TuneError(ValueError):
    """A study that cannot be run as asked (an existing study with other settings, an unknown preset field)."""


@dataclass
class TuneResult:
    """A finished (or interrupted) study, its best trial (None if none completed), the files written and the trials
    this call ran."""

    study: optuna.Study
    best: FrozenTrial | None
    output: Path
    files: dict[str, Path | str] = field(default_factory=dict)
    trials: list[FrozenTrial] = field(default_factory=list)
    """The trials this process ran in this call (not the study's earlier ones, nor other workers')."""


def make_sampler(seed: int | None, n_startup_trials: int = 10) -> optuna.samplers.TPESampler:
    """TPE with every argument that Optuna 4 and 5 default differently given explicitly.

    multivariate (4: False, 5: True for one objective) models the thresholds jointly, group (the conditional
    space: each threshold only where its constraint is on) models each set of parameters sampled together;
    constant_liar (4: False, 5: True) keeps parallel workers from sampling next to each other's running trials.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)  # Optuna 4 marks them experimental
        return optuna.samplers.TPESampler(
            n_startup_trials=n_startup_trials, n_ei_candidates=24, seed=seed, multivariate=True, group=True,
            constant_liar=True,
        )  # fmt: skip


def sampler_seed(seed: int, n_trials: int) -> int:
    """The sampler's seed for a study that holds ``n_trials`` trials: ``seed`` for a new one, else one drawn from both.

    A resumed study's sampler must not start from the seed it started from: its random start-up trials would
    replay the first ones exactly.
    """
    return seed if n_trials == 0 else int(np.random.SeedSequence([seed, n_trials]).generate_state(1)[0])


def make_pruner(n_startup_trials: int = 5, n_warmup_steps: int = 0) -> optuna.pruners.MedianPruner:
    """Prune a trial whose latest value is worse than the median of earlier trials' at the same step.

    :param n_warmup_steps: no pruning before this step (the earliest at it).
    """
    return optuna.pruners.MedianPruner(n_startup_trials=n_startup_trials, n_warmup_steps=n_warmup_steps)


def _accepts(hint: Any, value: Any) -> bool:
    """Whether ``value`` fits a field annotated ``hint`` (an int where a float goes; a bool only where a bool goes)."""
    allowed = typing.get_args(hint) or (hint,)
    if value is None:
        return type(None) in allowed
    if isinstance(value, bool):
        return bool in allowed
    return any(isinstance(value, kind) for kind in allowed) or (float in allowed and isinstance(value, int))


def make_preset(objective: str, name: str, overrides: dict[str, Any] | None = None) -> Any:
    """The preset ``name`` of ``objective`` with ``overrides`` (flat field -> value, trainer fields too) applied."""
    presets = PRESETS[objective]
    if name not in presets:
        raise TuneError(f"Unknown preset {name!r} for --objective {objective}; valid: {', '.join(presets)}")
    known = preset_fields(presets[name])
    for key, value in (overrides or {}).items():
        if key not in known:
            raise TuneError(f"Unknown preset field {key!r} for --objective {objective}; valid: {', '.join(known)}")
        if not _accepts(known[key][0], value):
            kinds = typing.get_args(known[key][0]) or (known[key][0],)
            written = " | ".join("None" if kind is type(None) else kind.__name__ for kind in kinds)
            raise TuneError(f"Preset field {key} takes {written}, got {value!r}")
        problem = field_problem(key, value)
        if problem is not None:
            raise TuneError(f"Preset field {key} {problem}, got {value!r}")
    return with_fields(presets[name], overrides or {})


def _record_failures(objective: Any, seed: int) -> Any:
    """The objective, storing which process ran a trial (``worker``: host:pid), with which sampler seed, and why
    one failed (``fail_reason``).

    Optuna logs a failed trial's exception but does not store it; the user attribute keeps it in the study.
    """
    worker = worker_name()

    def run(trial: optuna.Trial) -> float:
        trial.set_user_attr("worker", worker)
        trial.set_user_attr("sampler_seed", seed)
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
    pruner_warmup_steps: int | None = None,
    torch_threads: int | None = 1,
) -> TuneResult:
    """Run (or resume, or join) a study of the GECO thresholds on ``env``; see the module docstring.

    :param env: for ``objective="mae"`` one of the seven systems; for ``"return"`` any Gymnasium id as well.
    :param preset: ``smoke``, ``fast``, ``cpu`` or ``paper`` for mae; ``smoke`` or ``fast`` for return.
    :param overrides: preset fields to change, e.g. ``{"gradient_steps": 500}`` (the trainer's among them).
    :param n_trials: trials this call runs (None: until ``timeout``).
    :param n_jobs: trials run in parallel threads of this process (for processes, share a storage).
    :param storage: a journal file ``*.log``, a database URL or an Optuna storage (default: OUTPUT/study.log).
    :param seed: seeds the TPE sampler (with the number of trials already in the study: :func:`sampler_seed`).
    :param pruner_warmup_steps: steps before a trial may be pruned (None: three evaluations' worth, the gradient
        steps of three validations for mae, 3 for return whose step is the evaluation's number).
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
    study = optuna.create_study(storage=opened, study_name=study_name, direction=direction, load_if_exists=True)
    settings = {
        "env": env_id, "objective": objective, "preset": preset, "preset_fields": preset_settings(settings_preset),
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
        function: MAEObjective | ReturnObjective = MAEObjective(
            env_label(env_id), settings_preset, space, base_kwargs, device
        )  # its data is made here, once, before any trial thread could race to make it
    else:
        function = ReturnObjective(env_id, settings_preset, space, base_kwargs, hyperparameters, device)
    stale = fail_stale_trials(study, opened)
    if stale:
        print(f"Failed {len(stale)} stale running trial(s) of killed workers: {stale}")
    seed_now = sampler_seed(seed, len(study.get_trials(deepcopy=False)))
    study.sampler = make_sampler(seed_now, sampler_startup_trials)  # set once the study's trials are known
    if pruner_warmup_steps is None:
        pruner_warmup_steps = PRUNER_WARMUP_EVALUATIONS * function.steps_per_evaluation
    study.pruner = make_pruner(pruner_startup_trials, pruner_warmup_steps)
    output.mkdir(parents=True, exist_ok=True)
    show_bar = progress and n_jobs == 1 and (n_trials is not None or timeout is not None)
    earlier = {trial.number for trial in study.get_trials(deepcopy=False)}
    try:
        study.optimize(
            _record_failures(function, seed_now), n_trials=n_trials, timeout=timeout, n_jobs=n_jobs,
            catch=(Exception,), gc_after_trial=True, show_progress_bar=show_bar,
        )  # fmt: skip
    except KeyboardInterrupt:  # the trial in progress is recorded as failed; report what there is
        print("Interrupted; reporting the trials finished so far.")
    result = finish(study, env_id, space, entry, output, OBJECTIVES[objective], settings, storage_label(opened))
    worker = worker_name()
    result.trials = [
        trial for trial in study.get_trials(deepcopy=False)
        if trial.number not in earlier and trial.user_attrs.get("worker") == worker
    ]  # fmt: skip
    return result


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

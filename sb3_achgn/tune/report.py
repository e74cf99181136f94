"""What a study leaves behind: the best trial as a table, the best thresholds as YAML, Optuna's plots, a CSV."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import optuna
import pandas as pd
import yaml
from optuna.trial import FrozenTrial, TrialState
from rich.table import Table

from sb3_achgn.envs.systems import find_system
from sb3_achgn.tune.search_space import SearchSpace, params_to_kwargs, world_model_entry
from sb3_achgn.tune.zoo import zoo_entry

YAML_DIGITS = 4
"""Significant digits of the thresholds in the YAML snippet (far finer than any study can resolve)."""


def best_trial(study: optuna.Study) -> FrozenTrial | None:
    """The best completed trial, or None while there is none."""
    if not study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        return None
    return study.best_trial


def state_counts(study: optuna.Study) -> dict[str, int]:
    counts: dict[str, int] = {}
    for trial in study.get_trials(deepcopy=False):
        counts[trial.state.name.lower()] = counts.get(trial.state.name.lower(), 0) + 1
    return counts


def best_table(study: optuna.Study, trial: FrozenTrial, space: SearchSpace, value_name: str) -> Table:
    """The best trial: its value, the world model and each parameter (a switched-off constraint has no threshold)."""
    counts = ", ".join(f"{count} {state}" for state, count in sorted(state_counts(study).items()))
    table = Table(title=f"Best trial ({counts})", title_justify="left")
    table.add_column("parameter")
    table.add_column("value", justify="right")
    table.add_row("study", study.study_name)
    table.add_row("trial", str(trial.number))
    table.add_row(value_name, f"{trial.value:.6g}")
    kwargs = params_to_kwargs(trial.params, space)
    table.add_row("world_model", world_model_entry(kwargs)[0])
    for key, value in trial.params.items():
        shown = str(value) if isinstance(value, bool) else f"{value:.4g}"
        table.add_row(key, shown)
    return table


def best_yaml(env_id: str, trial: FrozenTrial, space: SearchSpace, entry: dict[str, Any], header: str) -> str:
    """The best thresholds as the rl-zoo entry ``<env id>: {..., world_model: ..., world_model_kwargs: {...}}``.

    ``entry`` is the environment's zoo entry the study started from ({} if none): the snippet is that entry
    with the tuned world model, so it replaces it in ``zoo_configs/achgn_dyna.yml`` as it is, and
    ``python -m sb3_achgn.benchmarks.supervised --world-model-kwargs FILE`` reads it as it is.
    """
    name, kwargs = world_model_entry(params_to_kwargs(trial.params, space), digits=YAML_DIGITS)
    body = yaml.safe_dump({env_id: zoo_entry(entry, name, kwargs)}, sort_keys=False, default_flow_style=None)
    comments = "".join(f"# {line}\n" for line in header.splitlines())
    return comments + body


def write_trials_csv(study: optuna.Study, path: Path) -> Path:
    """One row per trial: number, state, value, world model, parameters (JSON), the trial it repeats, fail reason."""
    rows = [
        {
            "number": trial.number, "state": trial.state.name, "value": trial.value,
            "world_model": trial.user_attrs.get("world_model", ""), "params": json.dumps(trial.params),
            "same_as": trial.user_attrs.get("same_as"), "fail_reason": trial.user_attrs.get("fail_reason", ""),
        }
        for trial in study.get_trials(deepcopy=False)
    ]  # fmt: skip
    columns = ["number", "state", "value", "world_model", "params", "same_as", "fail_reason"]
    pd.DataFrame(rows, columns=columns).astype({"same_as": "Int64"}).to_csv(path, index=False)
    return path


def save_plots(study: optuna.Study, output: Path, value_name: str) -> dict[str, Path | str]:
    """Optuna's optimization history, parameter importances and intermediate values, as PNGs in ``output``.

    A plot that cannot be made yet (too few completed trials) is skipped; the returned mapping then holds the
    reason instead of a path. Importances use PED-ANOVA explicitly: Optuna 5's default, and unlike Optuna 4's
    default (fANOVA) it needs no scikit-learn.
    """
    from optuna.visualization import matplotlib as optuna_plots

    plots = {
        "optimization_history": lambda: optuna_plots.plot_optimization_history(study, target_name=value_name),
        "param_importances": lambda: optuna_plots.plot_param_importances(
            study, evaluator=optuna.importance.PedAnovaImportanceEvaluator(), target_name=value_name
        ),
        "intermediate_values": lambda: optuna_plots.plot_intermediate_values(study),
    }
    results: dict[str, Path | str] = {}
    for name, plot in plots.items():
        with warnings.catch_warnings(record=True) as caught:
            # Optuna marks its matplotlib backend experimental; the figures are what we want all the same.
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            warnings.simplefilter("always", UserWarning)
            try:
                axes = plot()
            except (ValueError, RuntimeError, ZeroDivisionError) as error:
                results[name] = f"skipped: {error}"
                continue
        for warning in caught:  # such as PED-ANOVA's "too few trials: importances will be equal"
            print(f"{name}: {warning.message}")
        figure = axes.figure if hasattr(axes, "figure") else plt.gcf()
        figure.set_size_inches(7, 4.5)
        figure.tight_layout()
        path = output / f"{name}.png"
        figure.savefig(path, dpi=100, bbox_inches="tight")
        plt.close(figure)
        results[name] = path
    return results


def env_label(env_id: str) -> str:
    spec = find_system(env_id)
    return spec.name if spec is not None else env_id

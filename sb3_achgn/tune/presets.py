"""What one trial trains, by ``--preset``: the supervised protocol's data and trainer, or ACHGNDyna's budget.

``--objective mae`` takes the supervised protocol (:mod:`sb3_achgn.benchmarks.protocol`) with one more preset,
``fast``; ``--objective return`` takes :class:`ReturnPreset`. Every field of either is a flag of
``python -m sb3_achgn.tune`` (``gradient_steps`` -> ``--gradient-steps``, as in the supervised benchmark), with the
help of :data:`FIELD_HELP`.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, replace
from typing import Any

from sb3_achgn.benchmarks.protocol import CPU, PAPER, RUNTIME_FIELDS, SMOKE, SupervisedProtocol

FAST = replace(
    CPU, train_trajectories=100, test_trajectories=10, test_windows=200, val_windows=250,
    trainer=replace(CPU.trainer, gradient_steps=1000, eval_every=100, patience=0),
)  # fmt: skip
"""The tuner's default: a third of the cpu preset's data, 1000 gradient steps, validation every 100.

Tuning never looks at the test windows (the supervised benchmark's job), so few are made. No early stopping: the
pruner stops the hopeless trials.
"""

MAE_PRESETS: dict[str, SupervisedProtocol] = {"smoke": SMOKE, "fast": FAST, "cpu": CPU, "paper": PAPER}
"""``--preset`` for ``--objective mae``: the supervised benchmark's presets and the faster tuning one."""


@dataclass
class ReturnPreset:
    """``--objective return``: ACHGNDyna trained for 15k steps (as ``make run`` does), evaluated 5 times.

    The algorithm's fields left None take the zoo entry's value (``zoo_configs/achgn_dyna.yml``), else ACHGNDyna's
    default.
    """

    n_timesteps: int = 15_000
    """Environment steps of training per trial."""
    n_evaluations: int = 5
    """Evaluations per trial (each reported to the pruner), evenly spaced."""
    eval_episodes: int = 3
    """Deterministic episodes per evaluation."""
    max_episode_steps: int | None = None
    """Shorter episodes than the environment's (None: the environment's)."""
    learning_starts: int | None = None
    """SAC's learning_starts."""
    model_learning_starts: int | None = None
    """Environment steps before the first world-model refit."""
    model_train_freq: int | None = None
    """Environment steps between world-model refits."""
    model_gradient_steps: int | None = None
    """The most world-model gradient steps per refit."""
    branches_per_step: int | None = None
    """Imagined branches per environment step."""
    gradient_steps: int | None = None
    """SAC's updates per environment step."""
    ensemble_size: int | None = None
    """World-model ensemble members (``n_elites`` follows, up to 5)."""
    batch_size: int | None = None
    """SAC's batch size."""
    seed: int = 0
    """Seeds the agent and the environments of every trial alike."""


RETURN_PRESETS: dict[str, ReturnPreset] = {
    "smoke": ReturnPreset(
        n_timesteps=300, n_evaluations=3, eval_episodes=1, max_episode_steps=50, learning_starts=50,
        model_learning_starts=100, model_train_freq=100, model_gradient_steps=5, branches_per_step=4,
        gradient_steps=1, ensemble_size=2, batch_size=32,
    ),  # seconds: for tests
    "fast": ReturnPreset(),
}  # fmt: skip
"""``--preset`` for ``--objective return``."""

FIELD_HELP: dict[str, dict[str, str]] = {
    "mae": {
        "train_trajectories": "training trajectories of the system, validation ones included",
        "length": "steps per training trajectory",
        "test_trajectories": "held-out test trajectories (made, never looked at: the benchmark's)",
        "test_length": "steps per test trajectory",
        "initial_states": "where trajectories start: paper (each env's reset) or whole_range",
        "test_windows": "32-step test windows (made, never looked at)",
        "val_fraction": "fraction of the training trajectories held out for validation (the trial's score)",
        "val_windows": "32-step validation windows: the trial's score is their best open-loop MAE",
        "window_steps": "steps T of the training windows (the unroll backpropagated through)",
        "window_stride": "steps between the starts of consecutive training windows",
        "gradient_steps": "world-model optimizer steps per trial",
        "batch_size": "training windows per gradient step",
        "learning_rate": "AdamW learning rate (None: the model's recommended one)",
        "weight_decay": "AdamW decoupled weight decay",
        "max_grad_norm": "gradient-norm clipping threshold",
        "eval_every": "gradient steps between validations (each reported to the pruner)",
        "patience": "validations without improvement before stopping early (0: never)",
        "snapshot_every": "good steps between snapshots of the state restored after a non-finite step",
        "max_consecutive_failures": "non-finite steps in a row before the trial fails",
        "fit_normalization": "set the model's normalization statistics from the training windows",
        "seed": "seeds the data, model initialisation and batches of every trial alike",
    },
    "return": {
        "n_timesteps": "environment steps of training per trial",
        "n_evaluations": "evaluations per trial (each reported to the pruner), evenly spaced",
        "eval_episodes": "deterministic episodes per evaluation",
        "max_episode_steps": "shorter episodes than the environment's (None: the environment's)",
        "learning_starts": "SAC's learning_starts (None: the zoo entry's, else ACHGNDyna's)",
        "model_learning_starts": "environment steps before the first world-model refit",
        "model_train_freq": "environment steps between world-model refits",
        "model_gradient_steps": "the most world-model gradient steps per refit",
        "branches_per_step": "imagined branches per environment step",
        "gradient_steps": "SAC's updates per environment step",
        "ensemble_size": "world-model ensemble members (n_elites follows, up to 5)",
        "batch_size": "SAC's batch size",
        "seed": "seeds the agent and the environments of every trial alike",
    },
}
"""The help of each preset field's flag, by objective (the fields' docstrings are for readers of the code)."""

PRESETS = {"mae": MAE_PRESETS, "return": RETURN_PRESETS}


ZERO_ALLOWED = frozenset({"patience", "learning_starts", "model_learning_starts", "weight_decay"})
"""Numeric preset fields for which 0 means something (never stop early, no random steps, no decay)."""
UNBOUNDED = frozenset({"seed"})
"""Numeric preset fields that take any value."""
FRACTIONS = frozenset({"val_fraction"})
"""Preset fields that are a share, in (0, 1)."""


def field_problem(name: str, value: Any) -> str | None:
    """What is wrong with ``value`` for the numeric preset field ``name`` (its type already checked), else None.

    Counts, sizes and rates must be above 0 (``gradient_steps=0`` trains nothing, and every trial would fail on
    the missing validation), except :data:`ZERO_ALLOWED`, which may be 0; None stands for the default where a
    field takes it.
    """
    if value is None or isinstance(value, bool | str) or name in UNBOUNDED:
        return None
    if isinstance(value, float) and not math.isfinite(value):
        return "must be a finite number"
    if name in FRACTIONS:
        return None if 0.0 < value < 1.0 else "must be in (0, 1)"
    if name in ZERO_ALLOWED:
        return None if value >= 0 else "must be at least 0"
    return None if value > 0 else "must be above 0"


def preset_fields(preset: Any) -> dict[str, tuple[Any, Any]]:
    """``name -> (type, value)`` of the fields of a preset, those of the nested trainer flattened beside the others.

    The trainer's runtime fields (device, progress bar, TensorBoard folder) are the tuner's to set, not a preset's.
    """
    found: dict[str, tuple[Any, Any]] = {}
    hints = typing.get_type_hints(type(preset))
    for spec in dataclasses.fields(preset):
        value = getattr(preset, spec.name)
        if dataclasses.is_dataclass(value):
            nested = preset_fields(value)
            found |= {name: entry for name, entry in nested.items() if name not in RUNTIME_FIELDS}
        else:
            found[spec.name] = (hints[spec.name], value)
    return found


def with_fields(preset: Any, overrides: dict[str, Any]) -> Any:
    """``preset`` with the flat field values ``overrides`` (a nested trainer's fields included) replaced."""
    own = {spec.name for spec in dataclasses.fields(preset)}
    changes = {key: value for key, value in overrides.items() if key in own}
    for spec in dataclasses.fields(preset):
        value = getattr(preset, spec.name)
        if dataclasses.is_dataclass(value):
            nested = {key: item for key, item in overrides.items() if key not in own}
            changes[spec.name] = with_fields(value, nested)
    return replace(preset, **changes)


def preset_settings(preset: Any) -> dict[str, Any]:
    """The preset's fields as stored with a study (flat; a study resumes only with the same)."""
    return {name: value for name, (_, value) in preset_fields(preset).items()}

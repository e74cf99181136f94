"""The supervised protocol as a library: its settings, presets, data and one train-and-test run.

The protocol (docs/achgn.md, "Supervised protocol"; docs/benchmarks.md): every model of a system trains on the
same windows of random-control trajectories, from the same seed, for the same number of gradient steps, with
early stopping on validation windows split from the training trajectories, and is tested by the open-loop MAE of
32-step windows of held-out test trajectories. ``python -m sb3_achgn.benchmarks.supervised`` runs it over systems
and models; ``python -m sb3_achgn.tune`` scores its trials by its validation MAE.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch as th
from tqdm.auto import tqdm

from sb3_achgn.benchmarks.supervised_results import paper_mae, run_status
from sb3_achgn.data import TEST_WINDOW_STEPS, Windows, generate_trajectories
from sb3_achgn.utils.cli import parse_keyword_call, split_top_level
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

RUNTIME_FIELDS = ("device", "progress_bar", "tensorboard_log")
"""Trainer fields that say how a run is executed, not what it measures: left out of :meth:`settings`."""


@dataclass
class SupervisedProtocol:
    """The data of the supervised protocol and the trainer every model of a system is trained with.

    The defaults are the ``cpu`` preset's (:data:`PRESETS`). ``trainer.seed`` seeds everything: the data, the
    validation split, the window subsets, model initialisation and batch sampling.
    """

    train_trajectories: int = 300
    """Training trajectories per system, validation ones included (uniform random actions, env resets)."""
    length: int = 1000
    """Steps per training trajectory."""
    test_trajectories: int = 100
    """Held-out test trajectories per system (generated with seed + 1000)."""
    test_length: int = 1000
    """Steps per test trajectory; they are cut into non-overlapping 32-step windows."""
    initial_states: Literal["paper", "whole_range"] = "paper"
    """Where trajectories start: 'paper' (each env's reset, hanging at rest) or 'whole_range' (angles uniform on
    the circle, velocities over each system's typical range: data that swing, as an agent's do)."""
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
    trainer: TrainerConfig = field(
        default_factory=lambda: TrainerConfig(gradient_steps=4000, batch_size=64, eval_every=500, patience=4)
    )
    """The world-model trainer's settings, the same for every model (``learning_rate`` None: each model's
    recommended one, HGN family 3e-3, DNN 1e-3, LNN 3e-4)."""

    @property
    def seed(self) -> int:
        return self.trainer.seed

    def settings(self) -> dict[str, Any]:
        """Every field that changes the numbers, flat (the trainer's beside the data's), for reports and resume."""
        data = {key: value for key, value in asdict(self).items() if key != "trainer"}
        trainer = {key: value for key, value in asdict(self.trainer).items() if key not in RUNTIME_FIELDS}
        return data | trainer


CPU = SupervisedProtocol()
"""The default: the whole 7 systems x 6 models table in about 35 minutes on 2 CPU cores with ``--jobs 2``."""

SMOKE = replace(
    CPU, train_trajectories=16, length=200, test_trajectories=48, test_length=200, test_windows=256,
    val_fraction=0.25, val_windows=64, window_stride=8,
    trainer=replace(CPU.trainer, gradient_steps=40, batch_size=32, eval_every=20, patience=0),
)  # fmt: skip
"""Seconds on a laptop: for tests, and to see that everything runs."""

PAPER = replace(
    CPU, train_trajectories=7200, test_trajectories=330, test_windows=10000, val_fraction=0.05, val_windows=2000,
    window_stride=8, trainer=replace(CPU.trainer, gradient_steps=100_000, batch_size=128, eval_every=1000, patience=10),
)  # fmt: skip
"""The paper's data sizes (7200 x 1000 train, 10000 test windows of 32 steps), trained to convergence.

The paper tests on 10000 separate 32-step trajectories; ours starting from the env's reset distribution (rest plus
0.01 noise) would test only the neighbourhood of rest, so, as in the cpu preset, the windows are cut from long
held-out trajectories (``--test-trajectories 10000 --test-length 32`` follows the paper to the letter).
"""

PRESETS: dict[str, SupervisedProtocol] = {"smoke": SMOKE, "cpu": CPU, "paper": PAPER}
"""``--preset`` of the supervised benchmark."""


class SystemData(NamedTuple):
    """The windows every model of one system is trained, validated and tested on."""

    train: Windows
    val: Windows
    test: Windows


def parse_models(text: str) -> list[str]:
    """``"all"`` (Table 2's six), ``"regularized"`` (achgn and Table 3's variants) or a comma-separated list."""
    groups = {"all": list(PAPER_MODELS), "regularized": ["achgn", *REGULARIZED_MODELS]}
    names = groups.get(text.strip().lower()) or [name.strip() for name in text.split(",") if name.strip()]
    for name in (name for name in names if name not in WORLD_MODELS):
        valid = ", ".join(WORLD_MODELS)
        raise UnknownWorldModelError(f"Unknown world model {name!r}. Valid: 'all', 'regularized' or among {valid}.")
    return list(dict.fromkeys(names))


class ModelSpec(NamedTuple):
    """One entry of a ``--models`` list with keywords (:func:`parse_model_specs`)."""

    label: str
    """The entry as written, the tables' name for it."""
    name: str
    """The registry name."""
    kwargs: dict[str, Any]
    """The model's keywords (empty without brackets)."""


def parse_model_specs(text: str) -> list[ModelSpec]:
    """:func:`parse_models`' names and groups, each name optionally with the model's keywords in brackets, as the RL
    benchmark's algorithms take them: ``"lnn,achgn_coords[action_embedding='configuration',shared_trunk=False]"``."""
    specs: dict[str, ModelSpec] = {}
    for part in split_top_level(text):
        name, kwargs = parse_keyword_call(part, "model")
        if kwargs is None:
            specs |= {each: ModelSpec(each, each, {}) for each in parse_models(name) if each not in specs}
        else:
            parse_models(name)  # an unknown name fails here
            specs.setdefault(part, ModelSpec(part, name, kwargs))
    return list(specs.values())


def make_data(system: str, protocol: SupervisedProtocol) -> SystemData:
    """Generate one system's training, validation and test windows (once, for every model)."""
    seed = protocol.seed
    dataset = generate_trajectories(
        system, protocol.train_trajectories, protocol.length, seed, initial_states=protocol.initial_states
    )
    train, val = dataset.split(protocol.val_fraction, seed)
    held_out = generate_trajectories(
        system, protocol.test_trajectories, protocol.test_length, seed + TEST_SEED_OFFSET,
        initial_states=protocol.initial_states,
    )  # fmt: skip
    return SystemData(
        train.windows(protocol.window_steps, protocol.window_stride),
        val.test_windows(protocol.val_windows, TEST_WINDOW_STEPS, seed=seed),
        held_out.test_windows(protocol.test_windows, TEST_WINDOW_STEPS, seed=seed),
    )


def diagnostic_states(system: str, protocol: SupervisedProtocol, n: int = 4000) -> np.ndarray:
    """``(n, obs_dim)`` observations of held-out trajectories of the test distribution, for the force diagnostic."""
    trajectories = max(1, min(protocol.test_trajectories, -(-n // protocol.test_length)))
    data = generate_trajectories(
        system, trajectories, protocol.test_length, protocol.seed + TEST_SEED_OFFSET,
        initial_states=protocol.initial_states,
    )  # fmt: skip
    observations = data.observations.reshape(-1, data.observations.shape[-1])  # (N, T + 1, obs) -> (N (T + 1), obs)
    chosen = np.random.default_rng(protocol.seed).choice(len(observations), min(n, len(observations)), replace=False)
    return observations[np.sort(chosen)]


def train_and_evaluate(
    system: str,
    name: str,
    data: SystemData,
    protocol: SupervisedProtocol,
    output: Path | None = None,
    model_kwargs: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], np.ndarray]:
    """Train one model on one system's data, test it (and save it); returns the results row and the per-step MAE.

    :param output: the model is saved as ``output/models/<system>_<name>.pt`` (None: not saved).
    :param model_kwargs: the model's keywords on top of the registry's preset (e.g. tuned GECO thresholds).
    """
    th.manual_seed(protocol.seed)  # the same initialisation seed for every model
    model = make_world_model(name, system=system, **(model_kwargs or {}))
    trainer = WorldModelTrainer(model, protocol.trainer)
    start = time.perf_counter()
    try:
        result = trainer.fit(data.train, data.val)
        steps, best_step, best_val, stopped = result.steps, result.best_step, result.best_val_mae, result.stopped_early
    except TrainingDivergedError as error:  # the model holds its last good state; test that one
        tqdm.write(f"{system}/{name} diverged: {error}")
        steps, best_step, best_val, stopped = None, None, None, False
    seconds = time.perf_counter() - start
    test = evaluate(model, data.test)
    row = dict(system=system, model=name, mae=test.mae, ci95=test.ci95, n_windows=test.n_windows)
    row |= dict(train_seconds=seconds, steps=steps, best_step=best_step, nonfinite_steps=trainer.nonfinite_steps)
    row |= dict(paper_mae=paper_mae(system, name), best_val_mae=best_val)
    row["status"] = run_status(diverged=steps is None, nonfinite_steps=trainer.nonfinite_steps, stopped=stopped)
    if output is not None:
        metadata = {"benchmark": "supervised", "settings": protocol.settings(), "test_mae": test.mae}
        save_world_model(model, output / "models" / f"{system}_{name}.pt", metadata=metadata)
    return row, test.per_step

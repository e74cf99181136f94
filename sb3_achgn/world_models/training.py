"""One trainer for every world model: random windows, BPTT through the unroll, AdamW, clipping, early stopping.

The data side is arrays of windows (:class:`sb3_achgn.data.Windows`), so the same trainer serves datasets of the
seven systems and, later, windows cut from an SB3 replay buffer.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch as th
from tqdm.auto import tqdm

from sb3_achgn.data.dataset import Windows
from sb3_achgn.world_models.base import WorldModel
from sb3_achgn.world_models.evaluation import evaluate


class TrainingDivergedError(RuntimeError):
    """Training kept producing non-finite losses or gradients; the model holds its last good state."""


@dataclass
class TrainerConfig:
    """Hyperparameters of :class:`WorldModelTrainer`; the paper gives none of them, these are our choices."""

    gradient_steps: int = 2000
    """Optimizer steps (each on one batch of windows)."""
    batch_size: int = 64
    """Windows per batch."""
    learning_rate: float | None = None
    """AdamW learning rate; None: the model's ``default_learning_rate``."""
    weight_decay: float = 0.0
    """AdamW decoupled weight decay (GECO's multipliers are buffers and are never decayed)."""
    max_grad_norm: float = 10.0
    """Gradient-norm clipping threshold."""
    eval_every: int = 250
    """Steps between validation evaluations (open-loop MAE on the validation windows)."""
    patience: int = 8
    """Evaluations without improvement before early stopping (0: never stop early)."""
    snapshot_every: int = 50
    """Steps between snapshots of the last good state, restored after a non-finite step."""
    max_consecutive_failures: int = 20
    """Non-finite steps in a row before training gives up with TrainingDivergedError."""
    fit_normalization: bool = True
    """Set the model's normalization statistics from the training windows at the start of fit."""
    seed: int = 0
    """Seeds batch sampling and the encoder noise."""
    device: str = "cpu"
    """Torch device for the model and batches."""
    progress_bar: bool = True
    """Show a tqdm progress bar."""
    tensorboard_log: str | None = None
    """Folder for TensorBoard event files (``world_model/<metric>``), or None."""


@dataclass
class TrainResult:
    """What a fit did: the best validation MAE and when, steps done, non-finite events, wall-clock, history."""

    best_val_mae: float | None
    best_step: int | None
    steps: int
    nonfinite_steps: int
    wall_clock_s: float
    stopped_early: bool
    history: list[dict[str, Any]] = field(default_factory=list)


class WorldModelTrainer:
    """Train any :class:`WorldModel` on windows ``observations (W, T + 1, obs_dim)``, ``actions (W, T, act_dim)``.

    A step whose loss or gradient is not finite is skipped: the last good snapshot of the model (weights,
    normalization and GECO state) and the optimizer is restored, and the event is counted (``nonfinite_steps``).
    With validation windows, the best model by validation MAE is kept and restored at the end.
    """

    def __init__(self, model: WorldModel, config: TrainerConfig | None = None, **overrides: Any) -> None:
        self.config = TrainerConfig(**{**asdict(config or TrainerConfig()), **overrides})
        self.model = model.to(self.config.device)
        learning_rate = self.config.learning_rate or model.default_learning_rate
        self.optimizer = th.optim.AdamW(model.parameters(), lr=learning_rate, weight_decay=self.config.weight_decay)
        self.nonfinite_steps = 0
        self._consecutive_failures = 0
        self._snapshot = self._state()
        self._writer = None
        if self.config.tensorboard_log:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(self.config.tensorboard_log)

    def _state(self) -> dict[str, Any]:
        return copy.deepcopy({"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict()})

    def _restore(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])

    def train_step(self, observations: th.Tensor, actions: th.Tensor) -> dict[str, float] | None:
        """One optimizer step on a batch; None if it was skipped as non-finite (the last good state is restored)."""
        self.model.train()
        loss, metrics = self.model.loss(observations, actions)
        self.optimizer.zero_grad(set_to_none=True)
        finite = bool(th.isfinite(loss))
        if finite:
            loss.backward()
            grad_norm = th.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.max_grad_norm)
            finite = bool(th.isfinite(grad_norm))
            metrics["grad_norm"] = float(grad_norm)
        if not finite:
            self.nonfinite_steps += 1
            self._consecutive_failures += 1
            self._restore(self._snapshot)
            if self._consecutive_failures >= self.config.max_consecutive_failures:
                raise TrainingDivergedError(
                    f"{self._consecutive_failures} non-finite steps in a row ({self.nonfinite_steps} in all); "
                    "the model holds its last good state. Lower the learning rate or max_grad_norm."
                )
            return None
        self.optimizer.step()
        self._consecutive_failures = 0
        return metrics

    def fit(
        self, train: Windows, val: Windows | None = None, callback: Callable[[dict[str, Any]], None] | None = None
    ) -> TrainResult:
        """Train for ``gradient_steps`` on random batches of ``train``; validate on ``val`` every ``eval_every``.

        :param callback: called after each validation with its history entry (``step``, ``val_mae`` and the step's
            metrics); an exception it raises (such as ``optuna.TrialPruned``) ends training and propagates.
        """
        cfg = self.config
        if len(train) == 0:
            raise ValueError("no training windows")
        th.manual_seed(cfg.seed)
        rng = np.random.default_rng(cfg.seed)
        dtype = next(self.model.parameters()).dtype
        observations = th.as_tensor(train.observations, dtype=dtype, device=cfg.device)
        actions = th.as_tensor(train.actions, dtype=dtype, device=cfg.device)
        if not (th.isfinite(observations).all() and th.isfinite(actions).all()):
            raise ValueError("the training windows contain NaN or inf")
        if cfg.fit_normalization:
            # (W, T + 1, obs_dim) -> (W * (T + 1), obs_dim); likewise the actions
            self.model.set_normalization(
                observations.reshape(-1, observations.shape[-1]), actions.reshape(-1, actions.shape[-1])
            )
        self._snapshot = self._state()
        best_mae, best_step, best_state, bad_evals, stopped_early = None, None, None, 0, False
        history: list[dict[str, Any]] = []
        start = time.perf_counter()
        bar = tqdm(range(1, cfg.gradient_steps + 1), desc=f"{self.model.name}", disable=not cfg.progress_bar)
        step = 0
        for step in bar:
            index = th.as_tensor(rng.integers(len(train), size=cfg.batch_size), device=cfg.device)
            metrics = self.train_step(observations[index], actions[index])
            if metrics is not None and step % cfg.snapshot_every == 0:
                self._snapshot = self._state()
            if metrics is not None and self._writer is not None:
                for key, value in metrics.items():
                    self._writer.add_scalar(f"world_model/{key}", value, step)
            if val is not None and (step % cfg.eval_every == 0 or step == cfg.gradient_steps):
                mae = evaluate(self.model, val).mae
                history.append({"step": step, "val_mae": mae, **(metrics or {})})
                if self._writer is not None:
                    self._writer.add_scalar("world_model/val_mae", mae, step)
                if best_mae is None or mae < best_mae:
                    best_mae, best_step, best_state, bad_evals = mae, step, self._state(), 0
                else:
                    bad_evals += 1
                bar.set_postfix(val_mae=f"{mae:.4f}", best=f"{best_mae:.4f}")
                if callback is not None:
                    callback(history[-1])
                if cfg.patience and bad_evals >= cfg.patience:
                    stopped_early = True
                    break
        if best_state is not None:
            self._restore(best_state)
        if self._writer is not None:
            self._writer.flush()
        return TrainResult(
            best_mae, best_step, step, self.nonfinite_steps, time.perf_counter() - start, stopped_early, history
        )

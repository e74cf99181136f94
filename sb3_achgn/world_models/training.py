"""One trainer for every world model: random windows, BPTT through the unroll, AdamW, clipping, early stopping.

The data side is arrays of windows (:class:`sb3_achgn.data.Windows`), so the same trainer serves datasets of the
seven systems and windows cut from an SB3 replay buffer. ``fit`` trains once; ``refit`` is what a Dyna calls as its
replay buffer grows: warm-started and early-stopped on held-out windows, as MBPO trains its model (Janner et al.,
2019, App. C; mbrl-lib's ``ModelTrainer.train`` with ``patience``). An ensemble trains like any model: the trainer
gives each member its own bootstrapped batch and clips each member's gradient on its own.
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
from sb3_achgn.utils.progress import show_progress
from sb3_achgn.world_models.base import WorldModel
from sb3_achgn.world_models.ensemble import WorldModelEnsemble
from sb3_achgn.world_models.evaluation import evaluate


class TrainingDivergedError(RuntimeError):
    """Training kept producing non-finite losses or gradients; the model holds its last good state."""


@dataclass
class TrainerConfig:
    """Hyperparameters of :class:`WorldModelTrainer`; the paper gives none of them, these are our choices."""

    gradient_steps: int = 2000
    """Optimizer steps (each on one batch of windows); also ``refit``'s default step cap."""
    batch_size: int = 64
    """Windows per batch (per member, for an ensemble)."""
    learning_rate: float | None = None
    """AdamW learning rate; None: the model's ``default_learning_rate``."""
    weight_decay: float = 0.0
    """AdamW decoupled weight decay (GECO's multipliers are buffers and are never decayed)."""
    max_grad_norm: float = 10.0
    """Gradient-norm clipping threshold (per member, for an ensemble)."""
    eval_every: int = 250
    """Steps between validation evaluations (open-loop MAE on the validation windows)."""
    patience: int = 8
    """Evaluations without improvement before early stopping (0: never stop early)."""
    snapshot_every: int = 50
    """Successful ``train_step`` calls between snapshots of the last good state, restored after a non-finite step."""
    max_consecutive_failures: int = 20
    """Non-finite steps in a row before training gives up with TrainingDivergedError."""
    fit_normalization: bool = True
    """Set the model's normalization statistics from the training windows (in ``fit``; in the first ``refit``)."""
    seed: int = 0
    """Seeds batch sampling and the encoder noise (the supervised protocol seeds its data, split and model
    initialisation with it too)."""
    device: str = "cpu"
    """Torch device for the model and batches."""
    progress_bar: bool | None = None
    """Show a tqdm progress bar; None: where someone watches, on a terminal (:func:`sb3_achgn.utils.show_progress`)."""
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


@dataclass
class RefitResult(TrainResult):
    """What a refit did; ``best_val_mae`` is the held-out MAE (``best_step`` 0: the starting weights were kept),
    ``nonfinite_steps`` this refit's, ``initial_val_mae`` the held-out MAE before it."""

    initial_val_mae: float | None = None
    n_train: int = 0
    n_holdout: int = 0
    normalization_fitted: bool = False


class WorldModelTrainer:
    """Train any :class:`WorldModel` on windows ``observations (W, T + 1, obs_dim)``, ``actions (W, T, act_dim)``.

    A step whose loss or gradient is not finite is skipped: the last good snapshot of the model (weights,
    normalization and GECO state) and the optimizer is restored, and the event is counted (``nonfinite_steps``).
    ``train_step`` keeps that snapshot current itself, so a loop that calls it directly (a Dyna) is covered too.
    With validation windows, the best model by validation MAE is kept and restored at the end. For a
    :class:`WorldModelEnsemble`, each validation first chooses the elites on the validation windows.
    """

    def __init__(self, model: WorldModel, config: TrainerConfig | None = None, **overrides: Any) -> None:
        self.config = TrainerConfig(**{**asdict(config or TrainerConfig()), **overrides})
        self.model = model.to(self.config.device)
        learning_rate = self.config.learning_rate or model.default_learning_rate
        self.optimizer = th.optim.AdamW(model.parameters(), lr=learning_rate, weight_decay=self.config.weight_decay)
        self.nonfinite_steps = 0
        self.total_steps = 0
        """``train_step`` calls over the trainer's life: the TensorBoard step."""
        self._good_steps = 0
        self._consecutive_failures = 0
        self._normalization_fitted = False
        self._rng = np.random.default_rng(self.config.seed)  # refit's splits and batches, advancing across refits
        self._snapshot = self._state()
        self._writer = None
        if self.config.tensorboard_log:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(self.config.tensorboard_log)

    @property
    def shows_progress(self) -> bool:
        """Whether ``fit`` and ``refit`` draw a progress bar: ``progress_bar``, or where it is None, a terminal's."""
        return show_progress() if self.config.progress_bar is None else self.config.progress_bar

    def state_dict(self) -> dict[str, Any]:
        """What makes the trainer's next ``refit`` the one it would have made, beside the model's own state: the
        optimizer, whether the normalization is set (a ``refit`` sets it only the first time), the random generator
        of splits, bootstraps and batches, and the counters (the snapshot schedule among them)."""
        return {
            "optimizer": self.optimizer.state_dict(), "normalization_fitted": self._normalization_fitted,
            "rng": self._rng.bit_generator.state, "nonfinite_steps": self.nonfinite_steps,
            "total_steps": self.total_steps, "good_steps": self._good_steps,
            "consecutive_failures": self._consecutive_failures,
        }  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """The inverse of :meth:`state_dict`, on a trainer of the model whose state was saved with it (load the
        model's state first); entries ``state`` lacks keep their values. The last good snapshot becomes the current
        state, which it is between refits."""
        if "optimizer" in state:
            self.optimizer.load_state_dict(state["optimizer"])
        if "rng" in state:
            self._rng.bit_generator.state = state["rng"]
        self._normalization_fitted = bool(state.get("normalization_fitted", self._normalization_fitted))
        self.nonfinite_steps = int(state.get("nonfinite_steps", self.nonfinite_steps))
        self.total_steps = int(state.get("total_steps", self.total_steps))
        self._good_steps = int(state.get("good_steps", self._good_steps))
        self._consecutive_failures = int(state.get("consecutive_failures", self._consecutive_failures))
        self._snapshot = self._state()

    def _state(self) -> dict[str, Any]:
        return copy.deepcopy({"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict()})

    def _restore(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        # A copy: the optimizer adopts the tensors it is given, and its next steps update them in place.
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))

    def _clip_gradients(self) -> th.Tensor:
        if isinstance(self.model, WorldModelEnsemble):
            return self.model.clip_grad_norm_(self.config.max_grad_norm)  # (E,): each member as if alone
        return th.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.max_grad_norm)

    def train_step(self, observations: th.Tensor, actions: th.Tensor) -> dict[str, float] | None:
        """One optimizer step on a batch; None if it was skipped as non-finite (the last good state is restored).

        Every ``snapshot_every`` successful steps, the state that has just given a finite loss and gradient (taken
        before its update) becomes the last good one. An ensemble takes ``(B, ...)`` windows (every member the same)
        or ``(E, B, ...)`` (each member its own, e.g. from :meth:`WorldModelEnsemble.batch_indices`).
        """
        self.model.train()
        self.total_steps += 1
        loss, metrics = self.model.loss(observations, actions)
        self.optimizer.zero_grad(set_to_none=True)
        finite = bool(th.isfinite(loss))
        if finite:
            loss.backward()
            grad_norm = self._clip_gradients()
            finite = bool(th.isfinite(grad_norm).all())
            metrics["grad_norm"] = float(grad_norm.max())
        if not finite:
            self.nonfinite_steps += 1
            self._consecutive_failures += 1
            self._restore(self._snapshot)
            if self._consecutive_failures >= self.config.max_consecutive_failures:
                failures, self._consecutive_failures = self._consecutive_failures, 0  # the next call starts afresh
                raise TrainingDivergedError(
                    f"{failures} non-finite steps in a row ({self.nonfinite_steps} in all); "
                    "the model holds its last good state. Lower the learning rate or max_grad_norm."
                )
            return None
        self._consecutive_failures = 0
        if self._good_steps % self.config.snapshot_every == 0:
            self._snapshot = self._state()
        self._good_steps += 1
        self.optimizer.step()
        return metrics

    # -- fit and refit -------------------------------------------------------------------------------------------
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
        observations, actions = self._tensors(train)
        if cfg.fit_normalization:
            self._set_normalization(observations, actions)
        self._snapshot = self._state()
        if isinstance(self.model, WorldModelEnsemble):
            self.model.bootstrap(len(train), rng)
        start = time.perf_counter()
        best_mae, best_step, steps, stopped_early, history = self._loop(
            observations, actions, val, cfg.gradient_steps, cfg.eval_every, cfg.patience, rng, callback, None
        )
        return TrainResult(
            best_mae, best_step, steps, self.nonfinite_steps, time.perf_counter() - start, stopped_early, history
        )

    def refit(
        self,
        windows: Windows,
        max_steps: int | None = None,
        holdout: Windows | None = None,
        holdout_fraction: float = 0.1,
        max_holdout: int = 1000,
        patience: int | None = None,
        eval_every: int | None = None,
        refit_normalization: bool = False,
    ) -> RefitResult:
        """Continue training on ``windows``, as a Dyna does each time its replay buffer has grown.

        Warm-started: the current weights and the optimizer's state (AdamW's moments) carry over from the last fit
        or refit. The held-out MAE is measured before training and every ``eval_every`` steps; training stops after
        ``patience`` measures without improvement or ``max_steps`` steps, and the best state, possibly the starting
        one, is restored. An ensemble draws a new bootstrap over the training windows and chooses its elites on the
        held-out ones. Windows cut from one replay buffer overlap, so randomly held-out ones share transitions with
        training ones and their error is optimistic; pass ``holdout`` (e.g. the latest episode's) where it matters.

        :param windows: the windows to train on (and to hold some out of, without ``holdout``).
        :param max_steps: step cap (None: ``gradient_steps``).
        :param holdout: held-out windows; None: a random ``holdout_fraction`` of ``windows``.
        :param holdout_fraction: the share of ``windows`` held out (at least 2 windows, at most ``max_holdout``).
        :param max_holdout: the most windows held out (MBPO holds out 20%, at most 5000 transitions).
        :param patience: held-out measures without improvement before stopping (None: ``patience``; 0: never).
        :param eval_every: steps between held-out measures (None: ``eval_every``).
        :param refit_normalization: set the normalization again from these training windows. By default it is set
            on the first fit or refit only (with ``fit_normalization``) and then frozen, since moving it shifts
            every input the trained weights see.
        """
        cfg = self.config
        max_steps = cfg.gradient_steps if max_steps is None else max_steps
        patience = cfg.patience if patience is None else patience
        eval_every = cfg.eval_every if eval_every is None else eval_every
        if holdout is None:
            windows, holdout = self._split(windows, holdout_fraction, max_holdout)
        if len(windows) == 0 or len(holdout) < 2:
            raise ValueError(f"refit needs training windows and 2 held-out ones, got {len(windows)} and {len(holdout)}")
        observations, actions = self._tensors(windows)
        fit_normalization = cfg.fit_normalization and (refit_normalization or not self._normalization_fitted)
        if fit_normalization:
            self._set_normalization(observations, actions)
        if isinstance(self.model, WorldModelEnsemble):
            self.model.bootstrap(len(windows), self._rng)
        start, failures = time.perf_counter(), self.nonfinite_steps
        initial_mae = self._validate(holdout)
        best_mae, best_step, steps, stopped_early, history = self._loop(
            observations, actions, holdout, max_steps, eval_every, patience, self._rng, None, initial_mae
        )
        return RefitResult(
            best_mae, best_step, steps, self.nonfinite_steps - failures, time.perf_counter() - start, stopped_early,
            [{"step": 0, "val_mae": initial_mae}, *history], initial_mae, len(windows), len(holdout), fit_normalization,
        )  # fmt: skip

    # -- helpers -------------------------------------------------------------------------------------------------
    def _tensors(self, windows: Windows) -> tuple[th.Tensor, th.Tensor]:
        dtype = next(self.model.parameters()).dtype
        observations = th.as_tensor(windows.observations, dtype=dtype, device=self.config.device)
        actions = th.as_tensor(windows.actions, dtype=dtype, device=self.config.device)
        if not (th.isfinite(observations).all() and th.isfinite(actions).all()):
            raise ValueError("the training windows contain NaN or inf")
        return observations, actions

    def _set_normalization(self, observations: th.Tensor, actions: th.Tensor) -> None:
        # (W, T + 1, obs_dim) -> (W * (T + 1), obs_dim); likewise the actions
        self.model.set_normalization(
            observations.reshape(-1, observations.shape[-1]), actions.reshape(-1, actions.shape[-1])
        )
        self._normalization_fitted = True

    def _split(self, windows: Windows, fraction: float, most: int) -> tuple[Windows, Windows]:
        """(train, held-out) windows at random: ``fraction`` of them held out, at least 2 and at most ``most``."""
        if not 0.0 < fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {fraction}")
        n_holdout = min(most, max(2, round(fraction * len(windows))))
        order = self._rng.permutation(len(windows))
        held, kept = np.sort(order[:n_holdout]), np.sort(order[n_holdout:])
        return windows.take(kept), windows.take(held)

    def _batch(self, observations: th.Tensor, actions: th.Tensor, rng: np.random.Generator) -> tuple[th.Tensor, ...]:
        if isinstance(self.model, WorldModelEnsemble):
            index = self.model.batch_indices(self.config.batch_size, rng)  # (E, B): each member its own bootstrap
        else:
            index = rng.integers(len(observations), size=self.config.batch_size)
        index = th.as_tensor(index, device=self.config.device)
        return observations[index], actions[index]

    def _validate(self, windows: Windows) -> float:
        if isinstance(self.model, WorldModelEnsemble):
            self.model.select_elites(windows)  # then the elites' mean is measured
        return evaluate(self.model, windows).mae

    def _loop(
        self,
        observations: th.Tensor,
        actions: th.Tensor,
        val: Windows | None,
        steps: int,
        eval_every: int,
        patience: int,
        rng: np.random.Generator,
        callback: Callable[[dict[str, Any]], None] | None,
        initial_mae: float | None,
    ) -> tuple[float | None, int | None, int, bool, list[dict[str, Any]]]:
        """Up to ``steps`` steps; the best state by MAE on ``val`` (and the starting one, given its MAE) restored."""
        best_mae, best_step, best_state = initial_mae, None, None
        if initial_mae is not None:
            best_step, best_state = 0, self._state()
        bad_evals, stopped_early, step = 0, False, 0
        history: list[dict[str, Any]] = []
        bar = tqdm(range(1, steps + 1), desc=f"{self.model.name}", disable=not self.shows_progress)
        for step in bar:
            try:
                metrics = self.train_step(*self._batch(observations, actions, rng))
            except TrainingDivergedError:
                if best_state is not None:  # the best state so far, not the last snapshot, is what the caller keeps
                    self._restore(best_state)
                    self._snapshot = best_state
                raise
            if metrics is not None and self._writer is not None:
                for key, value in metrics.items():
                    self._writer.add_scalar(f"world_model/{key}", value, self.total_steps)
            if val is not None and (step % eval_every == 0 or step == steps):
                mae = self._validate(val)
                history.append({"step": step, "val_mae": mae, **(metrics or {})})
                if self._writer is not None:
                    self._writer.add_scalar("world_model/val_mae", mae, self.total_steps)
                if best_mae is None or mae < best_mae:
                    best_mae, best_step, best_state, bad_evals = mae, step, self._state(), 0
                else:
                    bad_evals += 1
                bar.set_postfix(val_mae=f"{mae:.4f}", best=f"{best_mae:.4f}")
                if callback is not None:
                    callback(history[-1])
                if patience and bad_evals >= patience:
                    stopped_early = True
                    break
        if best_state is not None:
            self._restore(best_state)
            self._snapshot = best_state  # a later snapshot may hold a worse state than the one restored
        if self._writer is not None:
            self._writer.flush()
        return best_mae, best_step, step, stopped_early, history

"""The world model's refits on the agent's replay buffer: when they are due, their windows, and what is logged,
warned about and raised when one cannot happen.

:class:`RefitMixin` is one part of :class:`~sb3_achgn.dyna.model_based.WorldModelMixin`, which sets up the world model,
its trainer and the attributes below; the Dyna's and the Dreamer's ``train`` call :meth:`_refit` when
:meth:`_refit_due`.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_achgn.data.dataset import Windows
from sb3_achgn.dyna.windows import NoWindowsError, cut_refit_windows, longest_episode
from sb3_achgn.world_models import RefitResult, TrainingDivergedError, WorldModelTrainer
from sb3_achgn.world_models.pixels import stack_windows

MODEL_MAX_HOLDOUT = 1000
"""The most held-out windows of a refit (MBPO holds out at most 5000 transitions)."""
MAX_SKIPPED_REFIT_FREQS = 10
"""A refit that cannot cut its windows is tried again at every training step; this many ``model_train_freq`` of
environment steps after the first attempt that found none, ``learn`` raises :class:`NoRefitError`."""


class NoRefitError(RuntimeError):
    """The world model could not be refit for ``MAX_SKIPPED_REFIT_FREQS * model_train_freq`` environment steps: the
    replay buffer never held the windows a refit needs, and the agent was training without its world model."""


class RefitMixin:
    """Refits of a model-based agent's world model (see :class:`~sb3_achgn.dyna.model_based.WorldModelMixin`)."""

    num_timesteps: int
    model_window: int
    model_min_window: int | None
    model_train_freq: int
    model_learning_starts: int
    model_max_windows: int
    model_holdout_fraction: float
    model_refit_patience: int | None
    world_model: Any
    world_model_trainer: WorldModelTrainer
    replay_buffer: ReplayBuffer
    pixel_model: bool
    last_refit: RefitResult | None
    refit_window: int | None
    refits_skipped: int
    world_model_failures: int
    _model_rng: np.random.Generator
    _last_model_train: int | None
    _skipping_since: int | None
    _warned_skipped_refit: bool
    _warned_short_window: bool
    _warned_diverged_refit: bool

    def _refit_due(self) -> bool:
        """Whether a refit is due now: past ``model_learning_starts`` and ``model_train_freq`` after the last."""
        last = self._last_model_train
        return self.num_timesteps >= self.model_learning_starts and (
            last is None or self.num_timesteps - last >= self.model_train_freq
        )

    def _refit(self, max_steps: int | None = None) -> bool:
        """Refit the world model (and the heads) on replay windows, early-stopped on the newest, held out.

        False where the buffer holds too few windows yet (tried again at the next step; skipped, counted and warned
        about once: :meth:`_skip_refit`); True once a refit ran, even one that diverged (the next waits
        ``model_train_freq`` steps rather than failing at every step).
        ``max_steps``: this refit's step cap (None: ``model_gradient_steps``). Its patience: ``model_patience`` until
        a refit has succeeded, then ``model_refit_patience`` (None: ``model_patience`` still).
        """
        try:
            train, holdout = self.refit_windows(self._model_rng)
        except NoWindowsError as error:
            self._skip_refit(error)
            return False
        self._skipping_since = None
        if self.refit_window < self.model_window and not self._warned_short_window:
            self._warned_short_window = True
            warnings.warn(
                f"{type(self).__name__}: no refit windows of model_window={self.model_window} steps for "
                f"{self.model_train_freq} steps (the longest episode in the replay buffer: "
                f"{longest_episode(self.replay_buffer)} steps); refitting on {self.refit_window}-step windows until "
                "it holds longer ones (world_model/window)",
                stacklevel=2,
            )
        try:
            result = self.world_model_trainer.refit(
                train, max_steps=max_steps, holdout=holdout, patience=self._refit_patience()
            )
        except TrainingDivergedError as error:
            # The trainer restored this refit's best state (its starting one, if nothing was better).
            self.world_model_failures += 1
            self.logger.record("world_model/diverged", self.world_model_failures)
            if self.verbose:
                print(f"{type(self).__name__}: world-model refit diverged, keeping the state it started from ({error})")
            if not getattr(self, "_warned_diverged_refit", False):  # archives from before this warning lack the flag
                self._warned_diverged_refit = True
                unused = " no refit has succeeded yet, so the agent trains without imagination;"
                unused = unused if self.last_refit is None else ""
                warnings.warn(
                    f"{type(self).__name__}: a world-model refit diverged at step {self.num_timesteps} and kept the "
                    f"state it started from;{unused} world_model/diverged counts the refits that diverge ({error})",
                    stacklevel=2,
                )
            return True
        self.last_refit = result  # from now on the model is used
        self._train_heads(result.steps)
        history = [entry for entry in result.history if len(entry) > 2]  # the entries with training metrics
        for key in sorted({key for entry in history for key in entry} - {"step", "val_mae"}):
            values = [entry[key] for entry in history if key in entry]
            self.logger.record(f"world_model/{key}", float(np.mean(values)))  # the mean over the refit
        self.logger.record("world_model/holdout_mae", result.best_val_mae)
        self.logger.record("world_model/holdout_mae_before", result.initial_val_mae)
        self.logger.record("world_model/refit_steps", result.steps)
        self.logger.record("world_model/refit_seconds", result.wall_clock_s)
        self.logger.record("world_model/nonfinite_steps", self.world_model_trainer.nonfinite_steps)
        self.logger.record("world_model/window", self.refit_window)
        return True

    def _refit_patience(self) -> int | None:
        """This refit's patience (None: the trainer's, ``model_patience``): the first refit's until one succeeded."""
        return None if self.last_refit is None else self.model_refit_patience

    def _skip_refit(self, error: NoWindowsError) -> None:
        """A due refit that found no windows: counted (``world_model/refits_skipped``), warned about once, and after
        ``MAX_SKIPPED_REFIT_FREQS * model_train_freq`` steps without a refit an error: the agent would go on as its
        base agent alone while looking like a model-based one."""
        self.refits_skipped += 1
        self.logger.record("world_model/refits_skipped", self.refits_skipped)
        if self._skipping_since is None:
            self._skipping_since = self.num_timesteps
        waited = self.num_timesteps - self._skipping_since
        too_long = waited >= MAX_SKIPPED_REFIT_FREQS * self.model_train_freq
        if self._warned_skipped_refit and not too_long:
            return
        advice = (
            f"the longest episode in the replay buffer has {longest_episode(self.replay_buffer)} steps; pass a "
            "shorter model_window (or model_min_window, the shortest a refit may fall back to)"
        )
        if not self._warned_skipped_refit:
            self._warned_skipped_refit = True
            warnings.warn(
                f"{type(self).__name__}: no world-model refit at step {self.num_timesteps} ({error}); it is tried "
                f"again at every training step and counted (world_model/refits_skipped); after "
                f"{MAX_SKIPPED_REFIT_FREQS * self.model_train_freq} steps without a refit learn raises; {advice}",
                stacklevel=2,
            )
        if too_long:
            raise NoRefitError(
                f"{type(self).__name__}: no world-model refit for {waited} environment steps (since step "
                f"{self._skipping_since}, {self.refits_skipped} attempts skipped): {error}. The agent has been "
                f"training without its world model; {advice}."
            )

    def refit_windows(self, rng: np.random.Generator) -> tuple[Windows, Windows]:
        """A refit's ``(train, holdout)`` windows cut from the replay buffer (:func:`cut_refit_windows`): of
        ``model_window`` steps; once none could be cut for ``model_train_freq`` steps (or the last refit's were
        shorter already), of the longest length it gives down to ``model_min_window`` (where set). The window used
        is :attr:`refit_window`. Raises :class:`~sb3_achgn.dyna.windows.NoWindowsError` where there are none."""
        waited = 0 if self._skipping_since is None else self.num_timesteps - self._skipping_since
        shortened = self.refit_window is not None and self.refit_window < self.model_window
        shortest = self.model_min_window if waited >= self.model_train_freq or shortened else None
        train, holdout, self.refit_window = cut_refit_windows(
            self.replay_buffer, self.model_window, shortest, self.model_max_windows, self.model_holdout_fraction,
            max_holdout=MODEL_MAX_HOLDOUT, rng=rng,
        )  # fmt: skip
        return self.model_windows(train), self.model_windows(holdout)

    def model_windows(self, windows: Windows) -> Windows:
        """Windows cut from the replay buffer as the world model reads them: unchanged for a state model; for a
        pixel model, frame stacks to its frame windows (:func:`~sb3_achgn.world_models.pixels.stack_windows`)."""
        if self.pixel_model:
            return stack_windows(windows, self.world_model.n_encoder_frames)
        return windows

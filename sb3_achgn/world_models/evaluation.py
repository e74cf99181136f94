"""The paper's metric: open-loop mean absolute error over 32-step test windows, in raw observation units."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch as th

from sb3_achgn.data.dataset import Windows
from sb3_achgn.world_models.base import WorldModel


@dataclass
class EvalResult:
    """MAE over windows with its 95% confidence interval, and the error at each predicted step.

    :param mae: mean over windows, predicted steps 1..T and observation dimensions.
    :param ci95: half-width of the normal 95% confidence interval of ``mae`` over windows (1.96 * sem).
    :param per_step: ``(T,)`` MAE at each predicted step, averaged over windows and dimensions.
    :param n_windows: how many windows were predicted.
    """

    mae: float
    ci95: float
    per_step: np.ndarray
    n_windows: int


@th.no_grad()
def predict(model: WorldModel, windows: Windows, batch_size: int = 1024) -> np.ndarray:
    """Open-loop predictions ``(W, T + 1, obs_dim)`` from each window's first observation(s) and its actions."""
    parameter = next(model.parameters())
    was_training = model.training
    model.eval()
    outputs = []
    try:
        for start in range(0, len(windows), batch_size):
            obs = th.tensor(windows.observations[start : start + batch_size], dtype=parameter.dtype)
            act = th.tensor(windows.actions[start : start + batch_size], dtype=parameter.dtype)
            frames = obs[:, : model.n_encoder_frames].to(parameter.device)
            outputs.append(model.rollout(frames, act.to(parameter.device)).cpu().double().numpy())
    finally:
        model.train(was_training)
    return np.concatenate(outputs)


def mean_ci95(values: np.ndarray) -> tuple[float, float]:
    """The mean of ``values`` (N,) and the half-width of its normal 95% confidence interval, 1.96 standard errors
    (both inf where a value is not finite)."""
    if not np.all(np.isfinite(values)):
        return float("inf"), float("inf")
    return float(values.mean()), float(1.96 * values.std(ddof=1) / np.sqrt(len(values)))


def step_errors(predictions: np.ndarray, windows: Windows) -> np.ndarray:
    """Absolute errors ``(W, T, obs_dim)`` of the predicted steps 1..T; inf where a prediction is not finite."""
    errors = np.abs(predictions[:, 1:] - windows.observations[:, 1:])
    # A model that diverges within a window has an unbounded error there.
    return np.where(np.isfinite(errors), errors, np.inf)


def score(predictions: np.ndarray, windows: Windows) -> EvalResult:
    """The open-loop MAE of ``predictions`` (W, T + 1, obs_dim) against ``windows``; step 0 excluded."""
    if len(windows) < 2:
        raise ValueError("evaluate needs at least two windows for a confidence interval")
    errors = step_errors(predictions, windows)  # (W, T, obs_dim)
    mae, ci95 = mean_ci95(errors.mean(axis=(1, 2)))
    return EvalResult(mae, ci95, errors.mean(axis=(0, 2)), len(windows))


def evaluate(model: WorldModel, windows: Windows, batch_size: int = 1024) -> EvalResult:
    """Open-loop MAE of ``model`` on ``windows`` (the paper's Table 2 metric); step 0 (the encoded start) excluded."""
    if len(windows) < 2:
        raise ValueError("evaluate needs at least two windows for a confidence interval")
    return score(predict(model, windows, batch_size), windows)

"""The pixel benchmark's data and its linear probe of the true state, with the probe's ceiling.

The pixel benchmark (:mod:`sb3_achgn.benchmarks.pixels`) asks how well a ridge regression reads the true state from
a model's latent. Some of that state a latent of positions and their rates cannot show linearly: a pendulum's angular
velocity, where the latent embeds the angle on a circle. :func:`true_state_probe` fits the same probe to the true
positions and their rates of change and so gives each target's ceiling for such a latent; the column
``probe_r2_velocities_from_rates`` reads the velocities through the probed positions and rates instead
(docs/world_models.md, "From pixels").
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_achgn.data import TrajectoryDataset, generate_trajectories, sample_initial_states
from sb3_achgn.envs import get_physics_spec

PROBE_STRIDE = 4
"""Steps between the test windows the probe reads."""
VALIDATION_SHARE = 0.1
"""The share of the training trajectories held out for validation (the probe fits on the rest)."""
PROBE_COLUMNS = (
    "probe_r2_positions",
    "probe_r2_velocities",
    "probe_r2_position_rates",
    "probe_r2_velocities_from_rates",
)
"""The probe's scores (:func:`probe_scores`), columns of the pixel benchmark's tables."""
TEST_SEED_OFFSET = 1000
"""The test trajectories' seed is the run's seed plus this (the training trajectories use the seed itself)."""


def benchmark_trajectories(
    system: str,
    n: int,
    length: int,
    seed: int,
    cart_range: float,
    render: int | None = None,
    render_extent: float | None = None,
) -> TrajectoryDataset:
    """``n`` trajectories of the pixel benchmark from whole-range initial states (cart positions within
    ``cart_range``), rendered to ``render`` x ``render`` frames where given; the states do not depend on it."""
    initial = sample_initial_states(system, n, seed, cart_range=cart_range)
    return generate_trajectories(
        system, n, length, seed=seed, initial_states=initial, render=render, render_extent=render_extent
    )


def probe_targets(dataset: TrajectoryDataset, steps: int, stride: int, k: int) -> np.ndarray:
    """What the probe predicts at the k-th frame of each window: ``(W, obs_dim + n_positions)``.

    The observation vector (positions: x, cos and sin of each angle; then the velocities), and the rate of change of
    the positions over the last seed step (``(x_k - x_{k-1}) / dt``). The velocities proper are no linear function
    of a latent that embeds an angle on a circle: q' = d/dt (cos q, sin q) = q_dot (-sin q, cos q) is bilinear in
    the angle and q_dot, while the rates are what a latent state (q, p) with p linear in the motion shows.
    """
    observations = dataset.windows(steps, stride).observations
    n_positions = get_physics_spec(dataset.system).n_positions
    rates = (observations[:, k - 1, :n_positions] - observations[:, k - 2, :n_positions]) / dataset.dt
    return np.concatenate([observations[:, k - 1], rates], -1)


def probe_target_sets(
    train: TrajectoryDataset, test: TrajectoryDataset, window_steps: int, window_stride: int, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """The probe's targets (:func:`probe_targets`) on the training windows, and on the short test windows it
    reads every :data:`PROBE_STRIDE` steps."""
    return probe_targets(train, window_steps, window_stride, k), probe_targets(test, k, PROBE_STRIDE, k)


def ridge_fit(train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray) -> np.ndarray:
    """The test set's predictions ``(W, targets)`` of a ridge regression (alpha 1e-3, standardized inputs)."""
    mean, std = train_x.mean(0), train_x.std(0) + 1e-8
    design = np.c_[(train_x - mean) / std, np.ones(len(train_x))]
    penalty = 1e-3 * len(train_x) * np.eye(design.shape[1])
    penalty[-1, -1] = 0.0  # the intercept is not shrunk
    weights = np.linalg.solve(design.T @ design + penalty, design.T @ train_y)
    return np.c_[(test_x - mean) / std, np.ones(len(test_x))] @ weights


def r_squared(truth: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """R^2 per column."""
    residual = ((truth - predicted) ** 2).sum(0)
    total = ((truth - truth.mean(0)) ** 2).sum(0)
    return 1.0 - residual / np.maximum(total, 1e-12)


def ridge_probe(train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray) -> np.ndarray:
    """R^2 per target ``(obs_dim,)`` on the test set of a ridge regression (:func:`ridge_fit`)."""
    return r_squared(test_y, ridge_fit(train_x, train_y, test_x))


def velocities_from_rates(system: str, predicted: np.ndarray) -> np.ndarray:
    """The generalized velocities ``(W, n)`` that :func:`probe_targets`' rows (true or probed) imply: a cart's is
    its position's rate; an angle's is ``cos q * d(sin q)/dt - sin q * d(cos q)/dt``, exact where cos and sin and
    their rates are (up to the one-step difference of the rates)."""
    spec = get_physics_spec(system)
    obs_dim = spec.obs_dim
    velocities = []
    for i, kind in enumerate(spec.coordinates):
        if kind == "slide":
            velocities.append(predicted[:, obs_dim + spec.obs_index("position", i)])
            continue
        cos, sin = (predicted[:, spec.obs_index(entry, i)] for entry in ("cos", "sin"))
        rate_cos, rate_sin = (predicted[:, obs_dim + spec.obs_index(entry, i)] for entry in ("cos", "sin"))
        velocities.append(cos * rate_sin - sin * rate_cos)
    return np.stack(velocities, -1)


def probe_scores(system: str, predicted: np.ndarray, targets: np.ndarray) -> dict[str, float]:
    """The probe's predictions and the true targets (:func:`probe_targets`' columns) -> the benchmark's
    ``probe_r2_*`` columns: R^2 averaged over the positions, the velocities and the positions' rates, and of the
    velocities that the probed positions and rates imply (:func:`velocities_from_rates`): the linear reading of
    the motion mapped to the generalized velocities by the exact identity, not by the probe."""
    spec = get_physics_spec(system)
    r2 = r_squared(targets, predicted)
    implied = r_squared(targets[:, spec.n_positions : spec.obs_dim], velocities_from_rates(system, predicted))
    scores = (r2[: spec.n_positions], r2[spec.n_positions : spec.obs_dim], r2[spec.obs_dim :], implied)
    return {column: float(score.mean()) for column, score in zip(PROBE_COLUMNS, scores, strict=True)}


def state_features(system: str, targets: np.ndarray) -> np.ndarray:
    """The best latent a model of frames could learn, from :func:`probe_targets`' rows: the positions and their
    rates, all a short sequence of frames shows (the velocities themselves are left out)."""
    spec = get_physics_spec(system)
    return np.concatenate([targets[:, : spec.n_positions], targets[:, spec.obs_dim :]], -1)


def true_state_probe(system: str, protocol: dict[str, Any]) -> dict[str, float]:
    """The probe fitted to :func:`state_features` instead of a latent, on the states a pixel benchmark run with
    ``protocol`` (its fields as saved in the run's report) trains and tests on: each target's ceiling.

    Positions and rates score 1 by construction; the velocities score what a linear map of positions and rates can
    reach, which on the pendulum is close to 0 (see :func:`probe_targets`).
    """
    k, seed = int(protocol["n_encoder_frames"]), int(protocol["seed"])
    length, cart_range = int(protocol["length"]), float(protocol["cart_range"])
    train = benchmark_trajectories(system, int(protocol["n_train"]), length, seed, cart_range)
    test = benchmark_trajectories(system, int(protocol["n_test"]), length, seed + TEST_SEED_OFFSET, cart_range)
    train, _ = train.split(VALIDATION_SHARE, seed)
    train_y, test_y = probe_target_sets(train, test, int(protocol["window_steps"]), int(protocol["window_stride"]), k)
    predicted = ridge_fit(state_features(system, train_y), train_y, state_features(system, test_y))
    return probe_scores(system, predicted, test_y)

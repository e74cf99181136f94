"""Trajectory datasets of the seven systems: arrays, .npz files with metadata, and windows.

Shapes: N trajectories of L steps have observations ``(N, L + 1, obs_dim)`` (the first is the reset
observation), actions ``(N, L, act_dim)`` and rewards ``(N, L)``, and optionally rendered frames
``(N, L + 1, H, W, 3)`` uint8, one per observation. A window of T steps is a slice of one trajectory with T + 1
observations (and frames) and the T actions and rewards between them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

GENERATOR_VERSION = 1
"""Bumped whenever the same seed would produce different arrays."""

TEST_WINDOW_STEPS = 32
"""The paper's test windows: predict 32 steps open loop from the first observation (docs/achgn.md)."""


class Windows(NamedTuple):
    """A batch of windows of T steps, cut from trajectories; ``frames`` where the dataset has rendered frames."""

    observations: np.ndarray  # (W, T + 1, obs_dim)
    actions: np.ndarray  # (W, T, act_dim)
    rewards: np.ndarray  # (W, T)
    frames: np.ndarray | None = None  # (W, T + 1, H, W, 3) uint8, frames[:, t] the rendering of observations[:, t]

    def __len__(self) -> int:
        return self.observations.shape[0]

    def take(self, indices: np.ndarray | slice) -> Windows:
        """The windows at ``indices`` (an index array, a boolean mask or a slice), every field alike."""
        return Windows(*(None if array is None else array[indices] for array in self))

    def copy(self) -> Windows:
        """Windows with arrays of their own (windows cut with overlap are read-only views of the trajectories)."""
        return Windows(*(None if array is None else np.array(array) for array in self))


class DatasetFileError(ValueError):
    """A file that is not a trajectory dataset of this generator, or is damaged."""


@dataclass
class TrajectoryDataset:
    """Trajectories of one system with the metadata needed to reproduce them.

    :param observations: ``(N, L + 1, obs_dim)``, float64.
    :param actions: ``(N, L, act_dim)`` in [-1, 1], float32 like the environments' action space.
    :param rewards: ``(N, L)``, the reward of each transition.
    :param system: short name of the system.
    :param dt: time step between observations in seconds.
    :param seed: seed the trajectories were generated with, or None if unknown.
    :param actions_source: ``"uniform"`` (i.i.d. uniform in [-1, 1], held for one step) or ``"given"``.
    :param generator_version: :data:`GENERATOR_VERSION` of the code that generated them.
    :param frames: ``(N, L + 1, H, W, 3)`` uint8 rendered frames, one per observation
        (``generate_trajectories(..., render=size)``), or None.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    system: str
    dt: float
    seed: int | None = None
    actions_source: str = "uniform"
    generator_version: int = field(default=GENERATOR_VERSION)
    frames: np.ndarray | None = None

    def __post_init__(self) -> None:
        n, steps_plus_one, _ = self.observations.shape
        if self.actions.ndim != 3 or self.actions.shape[:2] != (n, steps_plus_one - 1):
            raise ValueError(
                f"actions of shape {self.actions.shape} do not fit observations of shape {self.observations.shape}: "
                "expected (N, L, act_dim) with observations (N, L + 1, obs_dim)"
            )
        if self.rewards.shape != (n, steps_plus_one - 1):
            raise ValueError(f"rewards of shape {self.rewards.shape}, expected {(n, steps_plus_one - 1)}")
        if self.frames is not None:
            frames = self.frames
            if not isinstance(frames, np.ndarray) or frames.dtype != np.uint8:
                raise ValueError(
                    f"frames must be a uint8 array (RGB in 0..255), got {getattr(frames, 'dtype', type(frames))}"
                )
            if frames.ndim != 5 or frames.shape[:2] != (n, steps_plus_one) or frames.shape[-1] != 3:
                raise ValueError(
                    f"frames of shape {frames.shape} do not fit observations of shape {self.observations.shape}: "
                    f"expected (N, L + 1, H, W, 3) = ({n}, {steps_plus_one}, H, W, 3), one RGB frame per observation"
                )

    @property
    def n_trajectories(self) -> int:
        return self.observations.shape[0]

    @property
    def length(self) -> int:
        """Steps per trajectory (L)."""
        return self.actions.shape[1]

    @property
    def metadata(self) -> dict[str, Any]:
        return {
            "system": self.system,
            "dt": self.dt,
            "seed": self.seed,
            "actions_source": self.actions_source,
            "generator_version": self.generator_version,
        }

    def save(self, path: str | Path) -> Path:
        """Write an uncompressed .npz (fast to load) with the arrays (``frames`` too, if any) and a JSON metadata
        entry."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        frames = {} if self.frames is None else {"frames": self.frames}
        with path.open("wb") as file:
            np.savez(
                file,
                observations=self.observations,
                actions=self.actions,
                rewards=self.rewards,
                metadata=np.array(json.dumps(self.metadata)),
                **frames,
            )
        return path

    @classmethod
    def load(cls, path: str | Path) -> TrajectoryDataset:
        """Read a file written by :meth:`save`; files of other generator versions are refused."""
        try:
            with np.load(path, allow_pickle=False) as archive:
                arrays = {key: archive[key] for key in ("observations", "actions", "rewards", "metadata")}
                if "frames" in archive:  # optional: datasets generated without rendering have none
                    arrays["frames"] = archive["frames"]
        except KeyError as error:
            raise DatasetFileError(f"{path} is not a sb3_achgn trajectory dataset: missing {error}") from error
        metadata = json.loads(str(arrays.pop("metadata")))
        if metadata.get("generator_version") != GENERATOR_VERSION:
            raise DatasetFileError(
                f"{path} was made by generator version {metadata.get('generator_version')}, this is version "
                f"{GENERATOR_VERSION}; regenerate it with sb3_achgn.data.generate_trajectories."
            )
        return cls(**arrays, **metadata)

    def split(self, test_fraction: float, seed: int = 0) -> tuple[TrajectoryDataset, TrajectoryDataset]:
        """Split by whole trajectories into (train, test), so test windows come from held-out trajectories."""
        if not 0.0 < test_fraction < 1.0:
            raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")
        order = np.random.default_rng(seed).permutation(self.n_trajectories)
        n_test = max(1, round(test_fraction * self.n_trajectories))
        if n_test >= self.n_trajectories:
            raise ValueError(f"{self.n_trajectories} trajectories are too few to hold out {test_fraction:.0%}")
        return self.subset(np.sort(order[n_test:])), self.subset(np.sort(order[:n_test]))

    def subset(self, indices: np.ndarray) -> TrajectoryDataset:
        """The trajectories at ``indices``, with the same metadata (and their frames, if any)."""
        frames = None if self.frames is None else self.frames[indices]
        return TrajectoryDataset(
            self.observations[indices], self.actions[indices], self.rewards[indices], **self.metadata, frames=frames
        )

    def windows(self, steps: int, stride: int | None = None) -> Windows:
        """All windows of ``steps`` steps that start every ``stride`` steps (default: non-overlapping)."""
        stride = steps if stride is None else stride
        if not 1 <= steps <= self.length:
            raise ValueError(f"windows of {steps} steps do not fit trajectories of {self.length} steps")
        if stride < 1:
            raise ValueError(f"stride must be positive, got {stride}")

        def cut(array: np.ndarray, size: int) -> np.ndarray:
            # (N, L', ...) -> (N, n_windows, ..., size) -> (N * n_windows, size, ...)
            view = sliding_window_view(array, size, axis=1)[:, : self.length - steps + 1 : stride]
            view = np.moveaxis(view, -1, 2)
            return view.reshape(-1, *view.shape[2:])

        frames = None if self.frames is None else cut(self.frames, steps + 1)
        return Windows(cut(self.observations, steps + 1), cut(self.actions, steps), cut(self.rewards, steps), frames)

    def sample_windows(self, n: int, steps: int, rng: np.random.Generator) -> Windows:
        """``n`` windows of ``steps`` steps at uniformly random trajectories and start times."""
        if not 1 <= steps <= self.length:
            raise ValueError(f"windows of {steps} steps do not fit trajectories of {self.length} steps")
        trajectory = rng.integers(self.n_trajectories, size=n)
        start = rng.integers(self.length - steps + 1, size=n)
        # (n, 1) + (steps + 1,) -> (n, steps + 1) time indices into each chosen trajectory
        time = start[:, None] + np.arange(steps + 1)
        rows = trajectory[:, None]
        frames = None if self.frames is None else self.frames[rows, time]
        return Windows(
            self.observations[rows, time], self.actions[rows, time[:, :-1]], self.rewards[rows, time[:, :-1]], frames
        )

    def test_windows(self, n: int | None = None, steps: int = TEST_WINDOW_STEPS, seed: int = 0) -> Windows:
        """Non-overlapping windows of ``steps`` steps (32, the paper's), ``n`` of them chosen at random if given."""
        windows = self.windows(steps)
        if n is None or n >= len(windows):
            return windows
        chosen = np.sort(np.random.default_rng(seed).choice(len(windows), size=n, replace=False))
        return windows.take(chosen)

"""The seven systems observed through rendered frames: a Gymnasium wrapper for SB3's ``CnnPolicy``.

``make_pixel_env("pendulum", frame_size=64)`` is the environment with observations of the last k frames
(:class:`~sb3_achgn.data.FrameRenderer`'s side view), stacked along the channels: uint8 ``(3k, S, S)``, channels
first, which SB3 takes as an image without transposing it. One frame shows where the links are, not how fast they
move, so k = 3 by default; after a reset, the stack holds k copies of the first frame, as Atari frame stacks do.
SB3's ``NatureCNN`` needs frames of at least 36 pixels: use 64 with ``CnnPolicy``, or pass your own
``features_extractor_class`` for 32.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_achgn.data.render import FRAME_SIZE, FrameRenderer
from sb3_achgn.envs import make


class PixelObservations(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Replace the state observation of one of the seven systems by its last ``n_frames`` rendered frames.

    :param env: an environment of the seven systems (its unwrapped env has a ``physics_spec``).
    :param frame_size: S, the side of the square frames in pixels.
    :param n_frames: k, the frames stacked (1 shows no velocity).
    :param extent: half-height of the view in metres (default: the renderer's).
    """

    def __init__(
        self, env: gym.Env, frame_size: int = FRAME_SIZE, n_frames: int = 3, extent: float | None = None
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, frame_size=frame_size, n_frames=n_frames, extent=extent)
        gym.ObservationWrapper.__init__(self, env)
        spec = getattr(env.unwrapped, "physics_spec", None)
        if spec is None:
            raise TypeError(
                f"PixelObservations renders the seven sb3_achgn systems; {env.unwrapped} is not one of them "
                "(make it with sb3_achgn.make or make_pixel_env)"
            )
        if n_frames < 1:
            raise ValueError(f"n_frames must be at least 1, got {n_frames}")
        self.renderer = FrameRenderer(spec.name, frame_size, extent)
        self.n_frames = n_frames
        size = self.renderer.size
        self.observation_space = spaces.Box(0, 255, shape=(3 * n_frames, size, size), dtype=np.uint8)
        self._stack = np.zeros(self.observation_space.shape, dtype=np.uint8)

    def _frame(self) -> np.ndarray:
        """The current pose drawn, channels first: ``(3, S, S)``."""
        qpos = self.env.unwrapped.data.qpos[None]  # (1, nq)
        return self.renderer.render(qpos)[0].transpose(2, 0, 1)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        _, info = self.env.reset(**kwargs)
        self._stack[:] = np.tile(self._frame(), (self.n_frames, 1, 1))
        return self._stack.copy(), info

    def observation(self, observation: np.ndarray) -> np.ndarray:
        # Oldest frame first: (3k, S, S) -> drop the first 3 channels, append the newest frame
        self._stack = np.concatenate([self._stack[3:], self._frame()])
        return self._stack.copy()

    def close(self) -> None:
        self.renderer.close()
        super().close()


def make_pixel_env(
    name: str, frame_size: int = FRAME_SIZE, n_frames: int = 3, extent: float | None = None, **kwargs: Any
) -> PixelObservations:
    """``sb3_achgn.make(name, **kwargs)`` observed through :class:`PixelObservations`."""
    return PixelObservations(make(name, **kwargs), frame_size, n_frames, extent)

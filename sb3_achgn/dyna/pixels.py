"""The Dyna on rendered frames: imagined frame stacks, rewards learned on the world model's latent, a small CNN.

An agent on :func:`sb3_achgn.data.make_pixel_env` sees stacks of the last k frames, uint8 ``(3k, S, S)``. With a
pixel world model (``world_model="pixel_achgn"``, ``"pixel_hgn"``, ``"pixel_dnn"``:
:mod:`sb3_achgn.world_models.pixels`) the Dyna works on those stacks as SAC stores them:

- the world model is refit on windows of the replay buffer's stacks, turned into its frame windows
  (:func:`~sb3_achgn.world_models.pixels.stack_windows`);
- :class:`PixelModelEnv` steps a stack: its k frames are encoded to the latent state, the state is stepped with the
  action, the next frame is decoded and replaces the oldest one. Imagined transitions are stacks like real ones, so
  SAC's ``CnnPolicy`` (with :class:`PixelFeatures` for 32-pixel frames) trains on both unchanged;
- the seven systems' reward is a function of the state, which a frame stack does not give, so imagined rewards
  (and terminations, where an episode can end) come from the learned heads
  (:class:`~sb3_achgn.dyna.imagination.RewardHead`, :class:`~sb3_achgn.dyna.imagination.TerminationHead`) on the
  world model's latent states (:func:`stack_latents`).

Why SAC's own CNN on stacks, and not an actor on the world model's latent: the latent moves at every refit, which
would change the actor's and critics' inputs under them; and the agent stays the SAC that the model-free baseline
runs on the same pixels, so a comparison of the two measures the imagined data, nothing else.
"""

from __future__ import annotations

import gymnasium as gym
import torch as th
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_achgn.dyna.imagination import ModelEnv
from sb3_achgn.world_models.convolutions import CHANNELS, conv_widths
from sb3_achgn.world_models.pixels import PixelWorldModel, frames_to_stack_channels, stacks_to_frames


class PixelFeatures(BaseFeaturesExtractor):
    """SB3 features extractor for frame stacks of 32 or 64 pixels (``policy_kwargs={"features_extractor_class":
    PixelFeatures}``): stride-2 4x4 convolutions down to 4 x 4, as the pixel world models' encoder, then one linear
    layer. SB3's ``NatureCNN`` needs frames of at least 36 pixels (its 8x8 stride-4 first layer).

    :param observation_space: uint8 ``(3k, S, S)``, channels first (SB3 divides by 255 before this).
    :param features_dim: the features' size.
    :param width: channels of the first convolution (doubled once, as the frames shrink). 16 by default: a SAC
        update on batches of 64 stacks of 32-pixel frames measured 100 ms per step on one CPU thread, against 152
        ms at 32 channels.
    """

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 64, width: int = 16) -> None:
        super().__init__(observation_space, features_dim)
        channels, size = observation_space.shape[0], observation_space.shape[1]
        layers: list[nn.Module] = []
        for out_channels in conv_widths(size, width):
            layers += [nn.Conv2d(channels, out_channels, 4, stride=2, padding=1), nn.ReLU()]
            channels = out_channels
        self.cnn = nn.Sequential(*layers, nn.Flatten())
        self.linear = nn.Sequential(nn.Linear(channels * 16, features_dim), nn.ReLU())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.linear(self.cnn(observations))


class PixelModelEnv(ModelEnv):
    """:class:`ModelEnv` on frame stacks ``(B, 3k, S, S)`` in 0..255 (as the replay buffer stores them).

    A step encodes the stack's k frames, steps the latent state with the action, decodes the next frame (in [0, 1],
    rounded to the environment's 256 levels) and shifts it into the stack. A prediction is kept when it is finite;
    decoded frames are clipped to [0, 1] by the model, so ``clip_sigma`` has nothing to bound here.
    """

    world_model: PixelWorldModel

    @th.no_grad()
    def predict(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, None]:
        model = self.world_model
        stacks = observations.to(model.act_mean)
        latent = stack_latents(model, stacks)  # (B, 3k, S, S) -> (B, 2n)
        frame = model.decode(model.step(latent, actions.to(latent)))  # (B, S * S * 3)
        newest = frames_to_stack_channels(frame, model.frame_size)  # (B, 3, S, S)
        return th.cat([stacks[:, CHANNELS:], newest], 1), None

    def _in_bounds(self, next_observations: th.Tensor) -> th.Tensor:
        return th.isfinite(next_observations).flatten(1).all(-1)


@th.no_grad()
def stack_latents(model: PixelWorldModel, stacks: th.Tensor) -> th.Tensor:
    """The latent states ``(B, 2n)`` of frame stacks ``(B, 3k, S, S)`` in 0..255: what the latent heads read."""
    return model.encode(stacks_to_frames(stacks.to(model.act_mean)))

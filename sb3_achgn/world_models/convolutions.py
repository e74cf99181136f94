"""The convolutional encoder and decoder of the pixel world models (:mod:`sb3_achgn.world_models.pixels`).

Frames are flattened RGB images, ``(B, S * S * 3)`` row-major (height, width, channel); stride-2 4x4 convolutions
take ``S x S`` down to 4 x 4 maps, and the decoder mirrors them with transposed convolutions.
"""

from __future__ import annotations

import math

import torch as th
from torch import nn

from sb3_achgn.world_models.networks import mlp

CHANNELS = 3
"""RGB frames."""


def conv_widths(frame_size: int, width: int) -> list[int]:
    """Channels of the stride-2 convolutions that take ``frame_size`` down to 4 x 4 pixels."""
    if frame_size < 8 or frame_size & (frame_size - 1):
        raise ValueError(f"frame_size must be a power of two and at least 8 (32 or 64), got {frame_size}")
    layers = int(math.log2(frame_size // 4))
    return [min(width * 2**i, 2 * width) for i in range(layers)]


class ConvEncoder(nn.Module):
    """k stacked frames ``(B, k, S * S * 3)`` -> ``(B, out_dim)``: stride-2 4x4 convolutions to 4 x 4, then an MLP."""

    def __init__(self, frame_size: int, n_frames: int, out_dim: int, width: int, hidden_size: int) -> None:
        super().__init__()
        self.frame_size, self.n_frames = frame_size, n_frames
        layers: list[nn.Module] = []
        channels = n_frames * CHANNELS
        for out_channels in conv_widths(frame_size, width):
            layers += [nn.Conv2d(channels, out_channels, 4, stride=2, padding=1), nn.SiLU()]
            channels = out_channels
        self.convolutions = nn.Sequential(*layers)
        self.head = mlp(channels * 16, out_dim, (hidden_size,), "silu")

    def forward(self, frames: th.Tensor) -> th.Tensor:
        size = self.frame_size
        # (B, k, S * S * 3) -> (B, k, S, S, 3) -> (B, k, 3, S, S) -> (B, 3k, S, S)
        images = frames.reshape(-1, self.n_frames, size, size, CHANNELS).permute(0, 1, 4, 2, 3).flatten(1, 2)
        return self.head(self.convolutions(images).flatten(1))


class ConvDecoder(nn.Module):
    """``(B, in_dim)`` -> one frame ``(B, S * S * 3)``: an MLP to 4 x 4 maps, then transposed convolutions.

    The output is linear, not squashed: the links cover a few percent of a frame, and a sigmoid decoder learns the
    black background first and saturates there, where its gradient vanishes (measured: every pixel model then
    predicted black frames throughout 1500 steps on the pendulum). :meth:`PixelWorldModel.decode` clips to [0, 1].
    """

    def __init__(self, frame_size: int, in_dim: int, width: int, hidden_size: int) -> None:
        super().__init__()
        self.frame_size = frame_size
        widths = conv_widths(frame_size, width)[::-1]  # (.., 2w, w): mirrors the encoder
        self.start_channels = widths[0]
        self.head = nn.Sequential(mlp(in_dim, widths[0] * 16, (hidden_size,), "silu"), nn.SiLU())
        layers: list[nn.Module] = []
        for channels, out_channels in zip(widths, [*widths[1:], CHANNELS], strict=True):
            layers += [nn.ConvTranspose2d(channels, out_channels, 4, stride=2, padding=1), nn.SiLU()]
        self.deconvolutions = nn.Sequential(*layers[:-1])  # no activation on the output

    def forward(self, latent: th.Tensor) -> th.Tensor:
        # (B, in_dim) -> (B, C, 4, 4) -> (B, 3, S, S) -> (B, S, S, 3) -> (B, S * S * 3)
        maps = self.head(latent).unflatten(-1, (self.start_channels, 4, 4))
        return self.deconvolutions(maps).permute(0, 2, 3, 1).flatten(1)

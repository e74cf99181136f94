"""Model-based RL with SB3: ACHGNDyna, world-model windows from replay buffers, imagined transitions."""

from sb3_achgn.dyna.dyna import ACHGNDyna, WorldModelMismatchError
from sb3_achgn.dyna.imagination import MixedSampler
from sb3_achgn.dyna.windows import sample_buffer_windows, valid_window_starts

__all__ = ["ACHGNDyna", "MixedSampler", "WorldModelMismatchError", "sample_buffer_windows", "valid_window_starts"]

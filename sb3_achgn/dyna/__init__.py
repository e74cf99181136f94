"""Model-based RL with SB3: the Dyna agents, imagination through a world model, windows from replay buffers."""

from sb3_achgn.dyna.archive import DamagedArchiveError, WorldModelMismatchError
from sb3_achgn.dyna.dyna import ACHGNDyna, ACHGNDynaCrossQ, ACHGNDynaTQC
from sb3_achgn.dyna.imagination import ImaginedRollout, MixedSampler, ModelEnv
from sb3_achgn.dyna.keywords import horizon_at
from sb3_achgn.dyna.mixin import DynaMixin
from sb3_achgn.dyna.oracle import TrueDynamicsModelEnv, true_dynamics
from sb3_achgn.dyna.pixels import PixelFeatures, PixelModelEnv
from sb3_achgn.dyna.refits import NoRefitError
from sb3_achgn.dyna.windows import sample_buffer_windows, sample_refit_windows, valid_window_starts

__all__ = [
    "ACHGNDyna",
    "ACHGNDynaCrossQ",
    "ACHGNDynaTQC",
    "DamagedArchiveError",
    "DynaMixin",
    "ImaginedRollout",
    "MixedSampler",
    "ModelEnv",
    "NoRefitError",
    "PixelFeatures",
    "PixelModelEnv",
    "TrueDynamicsModelEnv",
    "WorldModelMismatchError",
    "horizon_at",
    "sample_buffer_windows",
    "sample_refit_windows",
    "true_dynamics",
    "valid_window_starts",
]

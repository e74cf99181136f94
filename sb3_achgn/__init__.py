"""sb3-achgn: Action-Conditioned Hamiltonian Generative Networks for model-based RL with Stable-Baselines3."""

from pathlib import Path

from sb3_achgn import envs  # registers the seven systems with Gymnasium
from sb3_achgn.envs import SYSTEMS, get_physics_spec, make

__version__ = (Path(__file__).parent / "version.txt").read_text().strip()

__all__ = [
    "SYSTEMS", "ACHGNDreamer", "ACHGNDyna", "ACHGNDynaCrossQ", "ACHGNDynaTQC", "__version__", "envs",
    "get_physics_spec", "make",
]  # fmt: skip
DYNA_AGENTS = ("ACHGNDyna", "ACHGNDynaCrossQ", "ACHGNDynaTQC")


def __getattr__(name: str):  # the agents import torch and SB3: load them on first use, not with the envs
    if name in DYNA_AGENTS:
        from sb3_achgn import dyna

        return getattr(dyna, name)
    if name == "ACHGNDreamer":
        from sb3_achgn.dreamer import ACHGNDreamer

        return ACHGNDreamer
    raise AttributeError(f"module 'sb3_achgn' has no attribute {name!r}")

"""sb3-achgn: Action-Conditioned Hamiltonian Generative Networks for model-based RL with Stable-Baselines3."""

from pathlib import Path

from sb3_achgn import envs  # registers the seven systems with Gymnasium
from sb3_achgn.envs import SYSTEMS, get_physics_spec, make

__version__ = (Path(__file__).parent / "version.txt").read_text().strip()

__all__ = ["SYSTEMS", "__version__", "envs", "get_physics_spec", "make"]

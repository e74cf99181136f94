"""The AC-HGN paper's RL learner: an actor trained by backpropagation through the world model (ACHGNDreamer)."""

from sb3_achgn.dreamer.dreamer import ACHGNDreamer, DreamerLearner
from sb3_achgn.dreamer.imagination import Trajectory, imagine, lambda_returns
from sb3_achgn.dreamer.policy import DreamerPolicy, ValueCritic

__all__ = ["ACHGNDreamer", "DreamerLearner", "DreamerPolicy", "Trajectory", "ValueCritic", "imagine", "lambda_returns"]

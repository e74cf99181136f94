"""The Dyna agents: SB3's SAC, sb3-contrib's CrossQ and TQC, each with a world model (:class:`DynaMixin`).

    ACHGNDyna("MlpPolicy", "Pendulum-v1").learn(5000)                     # SAC, 10 updates per step
    ACHGNDynaCrossQ("MlpPolicy", "Pendulum-v1", world_model="dnn_residual").learn(5000)
    ACHGNDynaTQC("MlpPolicy", "pendulum", gradient_steps=4).learn(20_000)

Each class is the mixin in front of the agent and nothing else, so every agent keyword and every Dyna keyword
(:class:`DynaMixin`) works on each. ACHGNDyna keeps the 10 updates per environment step it always had; CrossQ and
TQC keep their own defaults (1 update per step; CrossQ's learning rate 1e-3 and policy delay 3), the settings their
authors and rl_zoo3 use.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from sb3_contrib import TQC, CrossQ
from stable_baselines3 import SAC

from sb3_achgn.dyna.mixin import DynaMixin

__all__ = ["ACHGNDyna", "ACHGNDynaCrossQ", "ACHGNDynaTQC"]


class ACHGNDyna(DynaMixin, SAC):
    """Soft Actor-Critic (SB3's :class:`~stable_baselines3.SAC`) with a world model: Dyna / MBPO.

    Every SAC keyword and every :class:`DynaMixin` keyword; ``gradient_steps`` defaults to 10 here (SAC's own is 1),
    the updates per step at which the Dyna's defaults were chosen (docs/dyna.md, "Defaults").
    """

    def __init__(self, policy: str | type, env: gym.Env | Any | str, *, gradient_steps: int = 10, **kwargs: Any):
        super().__init__(policy, env, gradient_steps=gradient_steps, **kwargs)


class ACHGNDynaCrossQ(DynaMixin, CrossQ):
    """CrossQ (Bhatt et al., ICLR 2024; sb3-contrib's :class:`~sb3_contrib.CrossQ`) with a world model.

    CrossQ has no target networks: its critic sees s and s' in one pass through batch renormalization. The mixed
    batch is one batch (real rows, then imagined), so that pass computes its statistics over real and imagined
    transitions alike; imagination runs the actor in evaluation mode, so it does not move the running statistics.
    Every CrossQ keyword (1 update per step by default) and every :class:`DynaMixin` keyword.
    """


class ACHGNDynaTQC(DynaMixin, TQC):
    """TQC (Kuznetsov et al. 2020, truncated quantile critics; sb3-contrib's :class:`~sb3_contrib.TQC`) with a
    world model. Every TQC keyword (1 update per step by default) and every :class:`DynaMixin` keyword."""

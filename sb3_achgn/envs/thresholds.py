"""Return thresholds that count as solving a task: what "steps to threshold" and ``make run`` measure against.

The seven systems' returns lie in [0, 1000] (docs/environments.md); 700 means upright for most of an episode.
Gymnasium's tasks: their usual "solved" levels (Pendulum-v1: -200, as in rl-baselines3-zoo's benchmarks).
"""

from __future__ import annotations

from sb3_achgn.envs.systems import SYSTEMS

RETURN_THRESHOLDS: dict[str, float] = {
    **{system: 700.0 for system in SYSTEMS},
    **{spec.env_id: 700.0 for spec in SYSTEMS.values()},
    "Pendulum-v1": -200.0,
    "InvertedPendulum-v5": 950.0,
    "InvertedDoublePendulum-v5": 9000.0,
    "Reacher-v5": -5.0,
}
"""Keyed by the seven systems' short names and ids, and by Gymnasium ids."""

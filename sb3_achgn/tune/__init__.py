"""Optuna studies of AC-HGN's GECO thresholds: ``python -m sb3_achgn.tune`` or :func:`tune`."""

from sb3_achgn.tune.objectives import MAEObjective, ReturnObjective, TrialEvalCallback
from sb3_achgn.tune.report import save_plots
from sb3_achgn.tune.search_space import CONSTRAINTS, SearchSpace, world_model_entry
from sb3_achgn.tune.storage import StorageError, open_storage
from sb3_achgn.tune.tuner import TuneError, TuneResult, main, make_pruner, make_sampler, tune

__all__ = [
    "CONSTRAINTS",
    "MAEObjective",
    "ReturnObjective",
    "SearchSpace",
    "StorageError",
    "TrialEvalCallback",
    "TuneError",
    "TuneResult",
    "main",
    "make_pruner",
    "make_sampler",
    "open_storage",
    "save_plots",
    "tune",
    "world_model_entry",
]

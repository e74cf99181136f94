"""Optuna studies of AC-HGN's GECO thresholds: ``python -m sb3_achgn.tune`` or :func:`tune`."""

from sb3_achgn.tune.cli import main
from sb3_achgn.tune.objectives import MAEObjective, ReturnObjective
from sb3_achgn.tune.presets import MAE_PRESETS, RETURN_PRESETS, ReturnPreset
from sb3_achgn.tune.report import save_plots
from sb3_achgn.tune.search_space import CONSTRAINTS, SearchSpace, world_model_entry
from sb3_achgn.tune.storage import StorageError, fail_stale_trials, open_storage
from sb3_achgn.tune.tuner import TuneError, TuneResult, make_pruner, make_sampler, sampler_seed, tune

__all__ = [
    "CONSTRAINTS",
    "MAE_PRESETS",
    "RETURN_PRESETS",
    "MAEObjective",
    "ReturnObjective",
    "ReturnPreset",
    "SearchSpace",
    "StorageError",
    "TuneError",
    "TuneResult",
    "fail_stale_trials",
    "main",
    "make_pruner",
    "make_sampler",
    "open_storage",
    "sampler_seed",
    "save_plots",
    "tune",
    "world_model_entry",
]

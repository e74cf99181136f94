"""World models behind one contract (:class:`WorldModel`): AC-HGN, AC-HGN*, HGN, INP-HGN, DNN, LNN.

``make_world_model(name, system=...)`` builds one by name; :class:`WorldModelTrainer` trains any of them on
windows (``fit`` once, ``refit`` as a replay buffer grows); :class:`WorldModelEnsemble` runs E members of any of them
as one vectorised model (MBPO's bootstrapped ensemble with elites); :func:`evaluate` is the paper's open-loop MAE;
:func:`save_world_model` / :func:`load_world_model`.
"""

from sb3_achgn.world_models import dnn, hgn, lnn  # noqa: F401  (register the models; achgn_coords below)
from sb3_achgn.world_models.base import WorldModel
from sb3_achgn.world_models.coordinate_hgn import CoordinateHamiltonianNetwork
from sb3_achgn.world_models.ensemble import WorldModelEnsemble
from sb3_achgn.world_models.evaluation import EvalResult, evaluate, predict
from sb3_achgn.world_models.geco import GECO
from sb3_achgn.world_models.hamiltonian import (
    ACTIVATIONS,
    HamiltonianMLP,
    MechanicalHamiltonian,
    autograd_input_gradient,
)
from sb3_achgn.world_models.hgn import HamiltonianGenerativeNetwork
from sb3_achgn.world_models.integrators import (
    INTEGRATORS,
    euler_step,
    leapfrog_step,
    midpoint_step,
    stormer_verlet_step,
)
from sb3_achgn.world_models.persistence import CheckpointMismatchError, load_world_model, save_world_model
from sb3_achgn.world_models.registry import (
    WORLD_MODELS,
    UnknownWorldModelError,
    WorldModelUnavailableError,
    make_world_model,
)
from sb3_achgn.world_models.spaces import UnsupportedSpaceError, check_pixel_spaces, check_spaces
from sb3_achgn.world_models.training import (
    RefitResult,
    TrainerConfig,
    TrainingDivergedError,
    TrainResult,
    WorldModelTrainer,
)

PAPER_MODELS = ("dnn", "hgn", "inp_hgn", "lnn", "achgn", "achgn_star")
"""The six models of the paper's Table 2, in its column order."""
REGULARIZED_MODELS = ("achgn_poiss", "achgn_act", "achgn_contr", "achgn_all")
"""The regularized variants of the paper's Table 3."""

__all__ = [
    "ACTIVATIONS",
    "GECO",
    "INTEGRATORS",
    "PAPER_MODELS",
    "REGULARIZED_MODELS",
    "WORLD_MODELS",
    "CheckpointMismatchError",
    "CoordinateHamiltonianNetwork",
    "EvalResult",
    "HamiltonianGenerativeNetwork",
    "HamiltonianMLP",
    "MechanicalHamiltonian",
    "RefitResult",
    "TrainResult",
    "TrainerConfig",
    "TrainingDivergedError",
    "UnknownWorldModelError",
    "UnsupportedSpaceError",
    "WorldModel",
    "WorldModelEnsemble",
    "WorldModelTrainer",
    "WorldModelUnavailableError",
    "autograd_input_gradient",
    "check_pixel_spaces",
    "check_spaces",
    "euler_step",
    "evaluate",
    "leapfrog_step",
    "load_world_model",
    "make_world_model",
    "midpoint_step",
    "predict",
    "save_world_model",
    "stormer_verlet_step",
]

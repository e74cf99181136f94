"""World models. So far: the Hamiltonian network with its hand-written input gradient, and the integrators.

The model contract, AC-HGN and its baselines, GECO and the trainer arrive with the world-model issue.
"""

from sb3_achgn.world_models.hamiltonian import ACTIVATIONS, HamiltonianMLP, autograd_input_gradient
from sb3_achgn.world_models.integrators import INTEGRATORS, euler_step, leapfrog_step

__all__ = ["ACTIVATIONS", "INTEGRATORS", "HamiltonianMLP", "autograd_input_gradient", "euler_step", "leapfrog_step"]

"""Diagnostics of the Hamiltonian world models: is the learned H an energy, and where do the conservative forces live?

- :func:`energy_rank_correlation`: on unforced held-out trajectories of many energies, the Spearman rank correlation
  between the learned H (averaged along each trajectory) and the true energy E, which is conserved on each. A model
  whose latent flow is the system's Hamiltonian flow has an H that is a monotone function of E there (|rho| = 1).
- :func:`force_gradient_ratio`: the momentum change per step that the action embedding adds at zero action,
  ||A(x, 0)||, against the one H makes, dt ||dH/dq||. In the paper's form (eq. 3) nothing stops A from learning
  gravity; then the first is large, the second small, and H is no energy.

Both take any model with ``encode`` and ``hamiltonian`` (the Hamiltonian family of :mod:`.hgn`);
:func:`force_gradient_ratio` also ``force``, ``decoder``, ``latent_dim`` and ``time_step``.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from numpy.lib.stride_tricks import sliding_window_view
from scipy.stats import spearmanr

from sb3_achgn.data.generate import generate_trajectories, sample_initial_states, system_energy
from sb3_achgn.envs.systems import PhysicsSpec, get_physics_spec

CANDIDATES_PER_TRAJECTORY = 32
"""Whole-range states drawn per trajectory kept; the kept ones sit at evenly spaced quantiles of their energies."""

HELD_OUT_SEED = 10_000
"""Default seed of the diagnostic's trajectories, far from the small seeds datasets are generated with."""


@dataclass(frozen=True)
class EnergyRankCorrelation:
    """What :func:`energy_rank_correlation` measured, per trajectory and overall.

    :param system: short name of the system.
    :param model: the model's registry name.
    :param rho: the signed Spearman rank correlation between ``mean_hamiltonian`` and ``true_energy``.
    :param p_value: scipy's two-sided p-value of ``rho`` (null: no monotone relation).
    :param true_energy: ``(N,)`` E = T + V of each trajectory's initial state (conserved along it), in J.
    :param mean_hamiltonian: ``(N,)`` the learned H at the encoded observations, averaged along each trajectory.
    :param std_hamiltonian: ``(N,)`` H's standard deviation along each trajectory (0 if H is conserved on it).
    :param energy_drift: ``(N,)`` max_t |E_t - E_0| along each trajectory: RK4's error at the env dt, which grows
        with the energy (up to a few J at the 3-link chains' highest whole-range energies).
    """

    system: str
    model: str
    rho: float
    p_value: float
    true_energy: np.ndarray
    mean_hamiltonian: np.ndarray
    std_hamiltonian: np.ndarray
    energy_drift: np.ndarray

    @property
    def abs_rho(self) -> float:
        """|rho|: whether H orders the trajectories by energy, whatever the orientation of the latent coordinates."""
        return abs(self.rho)

    @property
    def spread_ratio(self) -> float:
        """Mean within-trajectory std of H over the std of its trajectory means: << 1 when H is nearly conserved."""
        between = float(np.std(self.mean_hamiltonian))
        return float(np.mean(self.std_hamiltonian)) / between if between > 0 else float("inf")


@dataclass(frozen=True)
class ForceGradientRatio:
    """What :func:`force_gradient_ratio` measured: two momentum changes per step, averaged over the states.

    :param mean_force_norm: mean ||A(x, 0)||, the action embedding's force on the momenta at zero action
        (exactly 0 for the ``"zero_force"`` and ``"affine"`` forms, and for models without an action embedding).
    :param mean_gradient_impulse: mean dt ||dH/dq||, the step's momentum change due to H.
    :param n_states: number of states averaged over.
    """

    mean_force_norm: float
    mean_gradient_impulse: float
    n_states: int

    @property
    def ratio(self) -> float:
        """mean_force_norm / mean_gradient_impulse: >> 1 means the conservative forces live in the action embedding."""
        if self.mean_gradient_impulse > 0:
            return self.mean_force_norm / self.mean_gradient_impulse
        return 0.0 if self.mean_force_norm == 0 else float("inf")


def _require(model: Any, attributes: tuple[str, ...], diagnostic: str) -> None:
    missing = [name for name in attributes if not hasattr(model, name)]
    if not missing:
        return
    from sb3_achgn.world_models.registry import WORLD_MODELS

    with_h = ", ".join(name for name, (cls, _) in WORLD_MODELS.items() if hasattr(cls, "hamiltonian"))
    without_h = ", ".join(name for name, (cls, _) in WORLD_MODELS.items() if not hasattr(cls, "hamiltonian"))
    name = getattr(model, "name", type(model).__name__)
    raise TypeError(
        f"{diagnostic} needs a model with {', '.join(missing)}; {name} has none. The models with a learned "
        f"Hamiltonian are {with_h}; {without_h} learn none (the DNN a free vector field, the LNN a Lagrangian)."
    )


def _tensor_options(model: Any) -> dict[str, Any]:
    """dtype and device of the model's parameters (float64 on the CPU for a model without any)."""
    parameters = getattr(model, "parameters", None)
    first = next(iter(parameters()), None) if callable(parameters) else None
    return {"dtype": th.float64, "device": "cpu"} if first is None else {"dtype": first.dtype, "device": first.device}


@contextmanager
def _evaluating(model: Any) -> Iterator[None]:
    """The model in eval mode (the encoder's mean, no sampling), its mode restored after."""
    training = getattr(model, "training", None)
    if training is not None:
        model.eval()
    try:
        yield
    finally:
        if training is not None:
            model.train(training)


def _resolve_system(model: Any, system: str | PhysicsSpec | None) -> PhysicsSpec:
    if system is None:
        spec = getattr(model, "physics_spec", None)
        if spec is None:
            raise ValueError("the model knows no system (no physics_spec): pass system=, e.g. system='pendulum'")
    else:
        spec = system if isinstance(system, PhysicsSpec) else get_physics_spec(system)
    obs_dim = getattr(model, "obs_dim", spec.obs_dim)
    if obs_dim != spec.obs_dim:
        raise ValueError(f"the model takes observations of size {obs_dim}; {spec.name}'s have {spec.obs_dim}")
    return spec


def _energy_spread_states(spec: PhysicsSpec, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` whole-range states at evenly spaced quantiles of the energies of ``n * 32`` drawn ones."""
    qpos, qvel = sample_initial_states(spec.name, n * CANDIDATES_PER_TRAJECTORY, seed)
    order = np.argsort(system_energy(spec.name, qpos, qvel))
    chosen = order[np.round(np.linspace(0, len(order) - 1, n)).astype(int)]
    return qpos[chosen], qvel[chosen]


@th.no_grad()
def energy_rank_correlation(
    model: Any,
    system: str | PhysicsSpec | None = None,
    n_trajectories: int = 12,
    length: int = 200,
    seed: int = HELD_OUT_SEED,
) -> EnergyRankCorrelation:
    """Does the learned H order unforced trajectories by their true energy? Spearman's rho between the two.

    ``n_trajectories`` zero-action trajectories of ``length`` steps start from whole-range states
    (:func:`sb3_achgn.data.sample_initial_states`) chosen at evenly spaced quantiles of their energy, from the
    lowest to the highest drawn. Every observation of a trajectory is encoded (``model.encode``, k frames at a
    time) and H is evaluated there (``model.hamiltonian``); its mean along the trajectory is ranked against the
    trajectory's true energy E (:func:`sb3_achgn.data.system_energy` of the initial state; conserved).

    The sign of rho: with the step q' = q + dt dH/dp, p' = p - dt dH/dq, both H = E and H = -E generate the true
    flow, the second in latent coordinates of the opposite orientation (q = the system's momentum P, p = its
    position Q: then dq/dt = -dE/dQ = d(-E)/dp and dp/dt = dE/dP = -d(-E)/dq). So rho ~ +1 means H increases with
    the energy, rho ~ -1 that it decreases with it; either way (|rho| ~ 1, :attr:`EnergyRankCorrelation.abs_rho`)
    H is a monotone function of the energy on these states. |rho| ~ 0 means H is not the energy: e.g. gravity was
    learned by the action embedding (see :func:`force_gradient_ratio`).

    :param model: a Hamiltonian-family world model (``encode`` and ``hamiltonian``), trained on ``system``.
    :param system: the system, by default the model's own (``model.physics_spec``).
    :param n_trajectories: N, at least 3 (a rank correlation of fewer says nothing).
    :param length: steps per trajectory (simulated with MuJoCo at the environment's dt).
    :param seed: seeds the initial states; pick one none of the model's training data was generated with.
    """
    _require(model, ("encode", "hamiltonian"), "energy_rank_correlation")
    spec = _resolve_system(model, system)
    if n_trajectories < 3 or length < 1:
        raise ValueError(f"need n_trajectories >= 3 and length >= 1, got {n_trajectories} and {length}")
    qpos, qvel = _energy_spread_states(spec, n_trajectories, seed)
    zeros = np.zeros((n_trajectories, length, spec.act_dim))
    observations = generate_trajectories(
        spec.name, n_trajectories, length, seed, zeros, n_threads=1, initial_states=(qpos, qvel)
    ).observations
    k = getattr(model, "n_encoder_frames", 1)
    # (N, L + 1, obs_dim) -> (N, L + 2 - k, obs_dim, k) -> (N, L + 2 - k, k, obs_dim): k frames ending at each t
    frames = np.moveaxis(sliding_window_view(observations, k, axis=1), -1, 2).copy()  # writable, for torch
    options = _tensor_options(model)
    means, stds = np.empty(n_trajectories), np.empty(n_trajectories)
    with _evaluating(model):
        for i, trajectory in enumerate(frames):
            hamiltonian = model.hamiltonian(model.encode(th.as_tensor(trajectory, **options)))  # (L + 2 - k,)
            values = hamiltonian.double().cpu().numpy()
            means[i], stds[i] = values.mean(), values.std()
    if not np.all(np.isfinite(means)):
        raise ValueError(f"the learned H is not finite on {spec.name}'s held-out trajectories")
    # (N, L + 1) true energies along each trajectory; the initial one is what H is ranked against
    energies = system_energy(spec.name, *spec.obs_to_generalized(observations))
    energy, drift = energies[:, 0], np.abs(energies - energies[:, :1]).max(1)
    rho, p_value = spearmanr(means, energy)
    name = getattr(model, "name", type(model).__name__)
    return EnergyRankCorrelation(spec.name, name, float(rho), float(p_value), energy, means, stds, drift)


def force_gradient_ratio(
    model: Any, observations: np.ndarray | th.Tensor, batch_size: int = 8192
) -> ForceGradientRatio:
    """Where do the forces that act without the agent live: mean ||A(x, 0)|| against mean dt ||dH/dq||.

    At each observation's encoded latent state s = (q, p), both are the momentum change of one latent step (eq. 3:
    p' = p - dt dH/dq + A(x, a), the force without a dt): A(x, 0) with x the model's decoded observation (its
    ``decode_normalized(s)``, else ``decoder(s)``, in normalized units, as in the step) and the zero action, and
    dt dH/dq with dt the latent time step. dH/dq is taken by autograd through ``model.hamiltonian``, the H at
    zero action.

    :param model: a Hamiltonian-family world model; without an action embedding (HGN, INP-HGN) the force is 0.
    :param observations: raw observations ``(..., obs_dim)``, e.g. a dataset's, for a model that encodes one frame;
        ``(B, >= k, obs_dim)`` for one that encodes k > 1 (the first k of each row are encoded).
    :param batch_size: states per forward pass.
    """
    _require(model, ("encode", "hamiltonian", "force", "decoder", "latent_dim", "time_step"), "force_gradient_ratio")
    options = _tensor_options(model)
    observations = th.as_tensor(observations, **options)
    obs_dim = getattr(model, "obs_dim", observations.shape[-1])
    k = getattr(model, "n_encoder_frames", 1)
    if observations.shape[-1] != obs_dim or (k > 1 and (observations.dim() != 3 or observations.shape[1] < k)):
        expected = f"(..., {obs_dim})" if k == 1 else f"(B, >= {k}, {obs_dim})"
        raise ValueError(f"observations must have shape {expected} for this model, got {tuple(observations.shape)}")
    if not th.isfinite(observations).all():
        raise ValueError("observations contain NaN or inf")
    # (..., obs_dim) -> (N, 1, obs_dim) for one frame; (B, >= k, obs_dim) -> (B, k, obs_dim)
    frames = observations.reshape(-1, 1, obs_dim) if k == 1 else observations[:, :k]
    if len(frames) == 0:
        raise ValueError("no observations")
    n = model.latent_dim
    dt = float(model.time_step)
    act_dim = getattr(model, "act_dim", 0)
    force_sum, impulse_sum = 0.0, 0.0
    with _evaluating(model):
        for batch in frames.split(batch_size):
            with th.no_grad():
                latent = model.encode(batch)
                decoded = (
                    model.decode_normalized(latent) if hasattr(model, "decode_normalized") else model.decoder(latent)
                )
                force = model.force(decoded, latent.new_zeros(len(latent), act_dim))
            if force is not None:
                force_sum += float(force.norm(dim=-1).sum())
            with th.enable_grad():
                latent = latent.detach().requires_grad_(True)
                (gradient,) = th.autograd.grad(model.hamiltonian(latent).sum(), latent)
            # (B, 2n) -> dH/dq (B, n) -> (B,)
            impulse_sum += dt * float(gradient[:, :n].norm(dim=-1).sum())
    return ForceGradientRatio(force_sum / len(frames), impulse_sum / len(frames), len(frames))

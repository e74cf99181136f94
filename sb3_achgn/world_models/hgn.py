"""The Hamiltonian family: AC-HGN (and AC-HGN*, its regularized variants), HGN and INP-HGN (achgn.md).

One class, ``HamiltonianGenerativeNetwork``, with switches; the registry names its configurations:

==============  ==================================================================================
``achgn``       action embedding A_zeta(x_t, a_t) added to the momenta (the paper's model)
``achgn_star``  the same with a learned time step dt = softplus(free parameter) > 0
``hgn``         no action input at all (cannot account for external forces)
``inp_hgn``     no A_zeta; the Hamiltonian sees the action, H(q, p, a)
``achgn_poiss`` / ``achgn_act`` / ``achgn_contr`` / ``achgn_all``: AC-HGN with the Poisson, action-norm,
                contrastive, or all three constraints switched on
==============  ==================================================================================
"""

from __future__ import annotations

import inspect
import math
from typing import Any

import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_achgn.envs.systems import PhysicsSpec
from sb3_achgn.world_models.base import WorldModel
from sb3_achgn.world_models.geco import GECO
from sb3_achgn.world_models.hamiltonian import HamiltonianMLP, autograd_input_gradient
from sb3_achgn.world_models.integrators import INTEGRATORS
from sb3_achgn.world_models.networks import mlp
from sb3_achgn.world_models.registry import register_world_model


def _inverse_softplus(value: float) -> float:
    return value + math.log(-math.expm1(-value))


class HamiltonianGenerativeNetwork(WorldModel):
    """Action-Conditioned Hamiltonian Generative Network (AC-HGN, L4DC 2025) and its relatives.

    Encoder q_phi(z | x) (a variational MLP on the first k observations), transformer f_psi(z) -> s = (q, p) in
    R^{2n}, Hamiltonian H_gamma(q, p), action embedding A_zeta(x_t, a_t) in R^n, decoder d_theta(s) -> x.
    Latent step (eq. 3, explicit Euler by default):  q' = q + dt dH/dp,  p' = p - dt dH/dq + A_zeta(x_t, a_t),
    with x_t the model's own decoded observation and no dt on A_zeta, as in the paper. dH/dq and dH/dp come from
    :meth:`HamiltonianMLP.value_and_gradient` (a hand-written backward pass), so training builds no second graph.

    Objective (eq. 4-5) with :class:`GECO`: KL[q_phi(z) || N(0, I)] + sum_i lambda_i C_hat_i, divided by
    1 + sum_i lambda_i (a deviation: GECO's gradient direction at a bounded scale). Constraints, each a batch
    mean of per-sample L2 norms minus its threshold:

    - reconstruction (always): ||d(s_t) - x_t||_2 / sqrt(obs_dim) in normalized units, over all T + 1 steps, - k_R.
      The per-dimension RMS makes k_R independent of obs_dim; the paper gives no k_R: 0.02 is our choice.
    - Poisson: ||p_t - (q_t - q_{t+1})||_2 - k_P, the paper's formula as written: it asks p_t to equal minus
      the step's change of q, without dt (Table 1's k_P = 0.01 was found with it).
    - action embedding: ||zeta||_2 - k_A, the L2 norm of all of A_zeta's parameters (k_A = 5.0).
    - contrastive: ||f(mu(x_t)) - s_t||_2 - k_C for t >= 1, the encoded true observation against the rolled-out
      state (k_C = 1e-5; needs ``n_encoder_frames=1``).

    Where the paper is silent, our choices (all keywords): n = 8, MLP widths 128-128 with SiLU, a softplus
    Hamiltonian 128-128, k = 1 encoder frame, k_R = 0.02.

    :param latent_dim: n, the size of q (and of p); s has 2n entries.
    :param hidden_sizes: widths of the encoder, transformer, decoder and action-embedding MLPs.
    :param hamiltonian_sizes: widths of the Hamiltonian MLP.
    :param activation: activation of the encoder, transformer, decoder and action embedding.
    :param hamiltonian_activation: a smooth activation of the Hamiltonian (see ``hamiltonian.ACTIVATIONS``).
    :param action_mode: ``"embedding"`` (AC-HGN: A_zeta on the momenta), ``"hamiltonian"`` (INP-HGN: H(q, p, a))
        or ``"none"`` (HGN).
    :param learn_dt: learn dt as softplus of a free parameter (AC-HGN*), starting from ``dt_init``.
    :param dt_init: initial learned dt; it needs no knowledge of the environment's dt.
    :param time_scale: the latent clock runs ``time_scale`` times faster than the environment's (dt_latent =
        time_scale * dt). Equivalent to scaling H by ``time_scale``: a reparametrization that lets an
        initialised H move the latent state at the pace of the observations.
    :param action_init_scale: multiplies the initial weights and bias of A_zeta's output layer (0: A_zeta starts at
        zero and the first impulses are learned from there, as zero-initialised residual branches are).
    :param integrator: ``"euler"`` (the paper's) or ``"leapfrog"``.
    :param hamiltonian_gradient: ``"analytic"`` (the hand-written backward pass) or ``"autograd"``
        (``torch.autograd.grad(create_graph=True)``, the reference for tests and the speed benchmark).
    :param k_reconstruction: k_R.
    :param poisson: switch the Poisson constraint on.
    :param k_poisson: k_P (paper's Table 1).
    :param action_norm: switch the action-embedding norm constraint on.
    :param k_action: k_A (paper's Table 1).
    :param contrastive: switch the contrastive constraint on.
    :param k_contrastive: k_C (paper's Table 1).
    :param geco_kwargs: keyword arguments of :class:`GECO` (alpha, nu, lambda_init, lambda_min, lambda_max).
    :param n_encoder_frames: observations the encoder sees.
    """

    name = "achgn"
    default_learning_rate = 3e-3  # the encoder-decoder learns faster than at 1e-3 (cart2pole, 1000 steps)

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        dt: float,
        physics_spec: PhysicsSpec | None = None,
        latent_dim: int = 8,
        hidden_sizes: tuple[int, ...] = (128, 128),
        hamiltonian_sizes: tuple[int, ...] = (128, 128),
        activation: str = "silu",
        hamiltonian_activation: str = "softplus",
        action_mode: str = "embedding",
        learn_dt: bool = False,
        dt_init: float = 0.05,
        time_scale: float = 1.0,
        action_init_scale: float = 1.0,
        integrator: str = "euler",
        hamiltonian_gradient: str = "analytic",
        k_reconstruction: float = 0.02,
        poisson: bool = False,
        k_poisson: float = 0.01,
        action_norm: bool = False,
        k_action: float = 5.0,
        contrastive: bool = False,
        k_contrastive: float = 1e-5,
        geco_kwargs: dict[str, float] | None = None,
        n_encoder_frames: int = 1,
    ) -> None:
        super().__init__(obs_dim, act_dim, dt, physics_spec, n_encoder_frames)
        if action_mode not in ("embedding", "hamiltonian", "none"):
            raise ValueError(f"action_mode must be 'embedding', 'hamiltonian' or 'none', got {action_mode!r}")
        if hamiltonian_gradient not in ("analytic", "autograd"):
            raise ValueError(f"hamiltonian_gradient must be 'analytic' or 'autograd', got {hamiltonian_gradient!r}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"Unknown integrator {integrator!r}; valid: {', '.join(INTEGRATORS)}")
        if (action_norm and action_mode != "embedding") or (contrastive and n_encoder_frames != 1):
            raise ValueError("the action-norm constraint needs action_mode='embedding'; contrastive needs 1 frame")
        # Every keyword from latent_dim on, as passed: what `config` needs to rebuild the model.
        arguments = locals()
        self._config: dict[str, Any] = {key: arguments[key] for key in _KEYWORDS}
        self.latent_dim, self.action_mode, self.integrator = latent_dim, action_mode, integrator
        self.time_scale = time_scale
        self.hamiltonian_gradient = hamiltonian_gradient
        self.thresholds = {"reconstruction": k_reconstruction}
        if poisson:
            self.thresholds["poisson"] = k_poisson
        if action_norm:
            self.thresholds["action_norm"] = k_action
        if contrastive:
            self.thresholds["contrastive"] = k_contrastive
        n, hidden = latent_dim, tuple(hidden_sizes)
        self.encoder = mlp(obs_dim * n_encoder_frames, 2 * (2 * n), hidden, activation)  # mean and log-variance
        self.transformer = mlp(2 * n, 2 * n, hidden, activation)
        self.decoder = mlp(2 * n, obs_dim, hidden, activation)
        extra = act_dim if action_mode == "hamiltonian" else 0
        self.hamiltonian = HamiltonianMLP(2 * n + extra, tuple(hamiltonian_sizes), hamiltonian_activation)
        self.action_embedding = mlp(obs_dim + act_dim, n, hidden, activation) if action_mode == "embedding" else None
        if self.action_embedding is not None:
            with th.no_grad():
                self.action_embedding[-1].weight.mul_(action_init_scale)
                self.action_embedding[-1].bias.mul_(action_init_scale)
        if learn_dt:
            self.raw_dt = nn.Parameter(th.tensor(_inverse_softplus(dt_init)))
        else:
            self.raw_dt = None
        self.geco = GECO(tuple(self.thresholds), **(geco_kwargs or {}))

    # -- pieces --------------------------------------------------------------------------------------------------
    @property
    def time_step(self) -> th.Tensor | float:
        """dt of the latent dynamics: the environment's, or the learned one (always > 0)."""
        return F.softplus(self.raw_dt) if self.raw_dt is not None else self.dt * self.time_scale

    def _encoder_stats(self, frames_normalized: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        # (B, k, obs_dim) -> (B, k * obs_dim) -> mean and log-variance, each (B, 2n)
        stats = self.encoder(frames_normalized.flatten(1))
        mean, log_var = stats.chunk(2, -1)
        return mean, log_var.clamp(-10.0, 5.0)

    def _step_normalized(self, s: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """One latent step from s (B, 2n); also returns the decoded normalized observation x_t (B, obs_dim)."""
        x_t = self.decoder(s)
        a = self.normalize_act(action)
        q, p = s.split(self.latent_dim, -1)

        def gradient(q: th.Tensor, p: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
            inputs = [q, p, a] if self.action_mode == "hamiltonian" else [q, p]
            # (B, 2n [+ act_dim]) -> dH/d(inputs); the action's derivative is not used
            if self.hamiltonian_gradient == "analytic":
                grad = self.hamiltonian.gradient(th.cat(inputs, -1))
            else:
                grad = autograd_input_gradient(self.hamiltonian, th.cat(inputs, -1))
            return grad[..., : self.latent_dim], grad[..., self.latent_dim : 2 * self.latent_dim]

        force = self.action_embedding(th.cat([x_t, a], -1)) if self.action_embedding is not None else None
        q_next, p_next = INTEGRATORS[self.integrator](gradient, q, p, self.time_step, force)
        return th.cat([q_next, p_next], -1), x_t

    def _unroll(self, s0: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Latent states (B, T + 1, 2n) and decoded normalized observations (B, T + 1, obs_dim)."""
        states, decoded = [s0], []
        s = s0
        for t in range(actions.shape[1]):
            s, x_t = self._step_normalized(s, actions[:, t])
            states.append(s)
            decoded.append(x_t)
        decoded.append(self.decoder(s))
        return th.stack(states, 1), th.stack(decoded, 1)

    # -- the contract --------------------------------------------------------------------------------------------
    def encode(self, observations: th.Tensor) -> th.Tensor:
        """The mean of q_phi(z | x) through the transformer: deterministic, as used for prediction."""
        mean, _ = self._encoder_stats(self.normalize_obs(self._frames(observations)))
        return self.transformer(mean)

    def step(self, latent: th.Tensor, action: th.Tensor) -> th.Tensor:
        return self._step_normalized(latent, action)[0]

    def decode(self, latent: th.Tensor) -> th.Tensor:
        return self.denormalize_obs(self.decoder(latent))

    def rollout(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        # One decoder pass per state: the step needs the decoded observation anyway.
        return self.denormalize_obs(self._unroll(self.encode(observations), actions)[1])

    def loss(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, dict[str, float]]:
        self._check_window(observations, actions)
        k = self.n_encoder_frames
        target = self.normalize_obs(observations[:, k - 1 :])  # (B, T + 2 - k, obs_dim)
        mean, log_var = self._encoder_stats(self.normalize_obs(observations[:, :k]))
        z = mean + th.randn_like(mean) * (0.5 * log_var).exp() if self.training else mean
        states, decoded = self._unroll(self.transformer(z), actions[:, k - 1 :])
        kl = 0.5 * (mean**2 + log_var.exp() - 1.0 - log_var).sum(-1).mean()
        error = decoded - target
        constraints = {
            "reconstruction": error.norm(dim=-1).mean() / math.sqrt(self.obs_dim) - self.thresholds["reconstruction"]
        }
        q, p = states.split(self.latent_dim, -1)
        if "poisson" in self.thresholds:
            # (B, T, n): p_t - (q_t - q_{t+1}), as written in the paper
            residual = p[:, :-1] - (q[:, :-1] - q[:, 1:])
            constraints["poisson"] = residual.norm(dim=-1).mean() - self.thresholds["poisson"]
        if "action_norm" in self.thresholds:
            norm = th.sqrt(sum((w**2).sum() for w in self.action_embedding.parameters()))
            constraints["action_norm"] = norm - self.thresholds["action_norm"]
        if "contrastive" in self.thresholds:
            # Encode every true observation of the window: (B, T, obs_dim) -> (B * T, 2n) -> (B, T, 2n)
            batch, steps = observations.shape[0], observations.shape[1] - 1
            encoded_mean, _ = self._encoder_stats(self.normalize_obs(observations[:, 1:]).reshape(-1, 1, self.obs_dim))
            encoded = self.transformer(encoded_mean).reshape(batch, steps, -1)
            gap = (encoded - states[:, 1:]).norm(dim=-1).mean()
            constraints["contrastive"] = gap - self.thresholds["contrastive"]
        loss, metrics = self.geco(kl, constraints)
        metrics.update({"loss": loss.item(), "kl": kl.item(), "mae_normalized": error.abs().mean().item()})
        if self.raw_dt is not None:
            metrics["dt"] = float(self.time_step.item())
        return loss, metrics


# The hyperparameters: every keyword after (self, obs_dim, act_dim, dt, physics_spec).
_KEYWORDS = tuple(inspect.signature(HamiltonianGenerativeNetwork.__init__).parameters)[5:]


def _register() -> None:
    register_world_model("achgn", HamiltonianGenerativeNetwork)
    register_world_model("achgn_star", HamiltonianGenerativeNetwork, learn_dt=True)
    register_world_model("hgn", HamiltonianGenerativeNetwork, action_mode="none")
    register_world_model("inp_hgn", HamiltonianGenerativeNetwork, action_mode="hamiltonian")
    register_world_model("achgn_poiss", HamiltonianGenerativeNetwork, poisson=True)
    register_world_model("achgn_act", HamiltonianGenerativeNetwork, action_norm=True)
    register_world_model("achgn_contr", HamiltonianGenerativeNetwork, contrastive=True)
    register_world_model("achgn_all", HamiltonianGenerativeNetwork, poisson=True, action_norm=True, contrastive=True)


_register()

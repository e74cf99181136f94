"""The Hamiltonian family: AC-HGN (and AC-HGN*, its regularized variants), HGN and INP-HGN (docs/achgn.md).

One class, ``HamiltonianGenerativeNetwork``, with switches; the registry names its configurations:

==============  ==================================================================================
``achgn``       an action force on the momenta (the paper's model; see ``action_embedding``)
``achgn_star``  the same with a learned time step dt = softplus(free parameter) > 0
``hgn``         no action input at all (cannot account for external forces)
``inp_hgn``     no A_zeta; the Hamiltonian sees the action, H(q, p, a)
``achgn_paper`` / ``achgn_star_paper``: AC-HGN and AC-HGN* in the paper's own form, A_zeta(x_t, a_t) as in eq. 3
                and absolute decoding (the Table 2 fidelity rows)
``achgn_mech`` / ``achgn_star_mech``: AC-HGN and AC-HGN* with a mechanical Hamiltonian (kinetic plus potential
                energy) and the time-reversal symmetry built in (``hamiltonian_form``, ``time_reversal``)
``achgn_poiss`` / ``achgn_act`` / ``achgn_contr`` / ``achgn_all``: AC-HGN with the Poisson, action-norm,
                contrastive, or all three constraints switched on
==============  ==================================================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_achgn.envs.systems import PhysicsSpec
from sb3_achgn.world_models.base import WorldModel
from sb3_achgn.world_models.geco import GECO
from sb3_achgn.world_models.hamiltonian import HamiltonianMLP, MechanicalHamiltonian, autograd_input_gradient
from sb3_achgn.world_models.integrators import INTEGRATORS
from sb3_achgn.world_models.networks import affine_force, mlp, zero_force
from sb3_achgn.world_models.registry import register_world_model

ACTION_EMBEDDINGS = ("zero_force", "paper", "affine", "configuration")
"""The forms of AC-HGN's action force (see :class:`HamiltonianGenerativeNetwork`)."""


def _inverse_softplus(value: float) -> float:
    return value + math.log(-math.expm1(-value))


class HamiltonianGenerativeNetwork(WorldModel):
    """Action-Conditioned Hamiltonian Generative Network (AC-HGN, L4DC 2025) and its relatives.

    Encoder q_phi(z | x) (a variational MLP on the first k observations), transformer f_psi(z) -> s = (q, p) in
    R^{2n}, Hamiltonian H_gamma(q, p), action embedding A_zeta(x_t, a_t) in R^n, decoder d_theta(s) -> x.
    Latent step (eq. 3, explicit Euler by default):  q' = q + dt dH/dp,  p' = p - dt dH/dq + F(x_t, a_t),
    with x_t the model's own decoded observation and no dt on the force F, as in the paper. dH/dq and dH/dp come
    from :meth:`HamiltonianMLP.gradient` (a hand-written backward pass), so training builds no second graph.

    The action force F (``action_embedding``):

    - ``"paper"``: F = A_zeta(x_t, a_t), eq. 3 as written. Nothing stops A_zeta from learning the conservative
      forces too: on the pendulum it learns gravity (||A_zeta(x, 0)|| ~ 1 per step against dt ||dH/dq|| ~ 0.005),
      and H is then no energy (rank correlation with the true energy -0.25 on unforced swings).
    - ``"zero_force"`` (default): F = A_zeta(x_t, a_t) - A_zeta(x_t, 0), which vanishes at zero action, so every
      force that acts without the agent must come from H.
    - ``"affine"``: F = G_zeta(x_t) a_t with G_zeta(x) an (n, act_dim) matrix, the control-affine form of the
      paper's eq. 2 (the action unnormalised but divided by its spread, so that a = 0 gives F = 0 exactly).
    - ``"configuration"``: F = G_zeta(c_t) a_t, the affine form on the configuration entries c_t of x_t alone (every
      entry but the velocities: positions, cos and sin of angles, a target): the input map g(q) u of a mechanical
      system, whose actuators push with a force that does not depend on the velocities. It is even under time
      reversal by construction, so ``time_reversal`` needs no mirrored pass of it. Needs the observation layout.

    Decoding (``decoding``): ``"delta"`` (default) predicts x_hat_t = x_0 + d(s_t) - d(s_0) from a branch at x_0,
    ``"absolute"`` (the paper's) x_hat_t = d(s_t). Training is the same for both; see :class:`WorldModel`.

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
    :param hamiltonian_form: ``"mlp"`` (the paper's: any scalar network H(q, p)) or ``"mechanical"``
        (:class:`~sb3_achgn.world_models.hamiltonian.MechanicalHamiltonian`: H = |A(q) p|^2 / 2 + V(q), a kinetic
        energy quadratic in the momenta plus a potential; its gradient is written out by hand too). A conserved H
        need only be some function of the energy, F(E), on each region of the phase space (oscillations,
        rotations one way, the other way); a kinetic energy that grows with |p| makes F increase on all of them
        (docs/world_models.md, "Mechanical structure").
    :param action_mode: ``"embedding"`` (AC-HGN: a force on the momenta), ``"hamiltonian"`` (INP-HGN: H(q, p, a))
        or ``"none"`` (HGN).
    :param action_embedding: the form of AC-HGN's action force: ``"zero_force"``, ``"paper"``, ``"affine"`` or
        ``"configuration"`` (see above).
    :param decoding: ``"delta"`` or ``"absolute"`` prediction from a branch (see above).
    :param learn_dt: learn dt as softplus of a free parameter (AC-HGN*), starting from ``dt_init``.
    :param dt_init: initial learned dt; it needs no knowledge of the environment's dt.
    :param time_scale: the latent clock runs ``time_scale`` times faster than the environment's (dt_latent =
        time_scale * dt). Equivalent to scaling H by ``time_scale``: a reparametrization that lets an
        initialised H move the latent state at the pace of the observations.
    :param action_init_scale: multiplies the initial weights and bias of A_zeta's output layer (0: A_zeta starts at
        zero and the first impulses are learned from there, as zero-initialised residual branches are).
    :param integrator: one of :data:`~sb3_achgn.world_models.integrators.INTEGRATORS`: ``"euler"`` (the paper's),
        ``"leapfrog"`` (symplectic for a separable H only), ``"stormer_verlet"`` or ``"midpoint"`` (symplectic and
        time-reversible for any H, the mechanical one included).
    :param hamiltonian_gradient: ``"analytic"`` (the hand-written backward pass, for either form of H) or
        ``"autograd"`` (``torch.autograd.grad(create_graph=True)``, the reference for tests and the speed benchmark).
    :param metric_bound: the mechanical H's bound b on its factor A(q) = b tanh(MLP(q) / b) (None: unbounded).
    :param metric_floor: epsilon added to the mechanical H's inverse mass matrix A^T A (positive definite if > 0).
    :param shared_trunk: the mechanical H's A(q) and V(q) read one hidden network (half the cost of its gradient).
    :param k_reconstruction: k_R.
    :param poisson: switch the Poisson constraint on.
    :param k_poisson: k_P (paper's Table 1).
    :param action_norm: switch the action-embedding norm constraint on.
    :param k_action: k_A (paper's Table 1).
    :param contrastive: switch the contrastive constraint on.
    :param k_contrastive: k_C (paper's Table 1).
    :param geco_kwargs: keyword arguments of :class:`GECO` (alpha, nu, lambda_init, lambda_min, lambda_max).
    :param n_encoder_frames: observations the encoder sees.
    :param time_reversal: build in the time-reversal symmetry of mechanical motion (a motion played backwards with
        its velocities negated is a motion): H(q, -p) = H(q, p), the encoder maps R x (the observation with its
        velocities negated) to (q, -p) and the decoder maps back, and the action force is even, F(R x, a) = F(x, a).
        Each network f is averaged with its mirror image, (f(s) + R f(R s)) / 2, so every pass costs two. It ties
        the learned H of a motion to that of its mirror image (a clockwise rotation to the counter-clockwise one
        of the same energy). Needs the observation layout (``physics_spec``) and one encoder frame.
    """

    name = "achgn"
    default_learning_rate = 3e-3  # the encoder-decoder learns faster than at 1e-3 (cart2pole, 1000 steps)

    @classmethod
    def needs_spec(cls, params: Mapping[str, Any]) -> bool:
        """``time_reversal`` and the configuration force read the observation's layout (which entries are velocities)
        off the spec."""
        needs_layout = bool(params.get("time_reversal", False)) or params.get("action_embedding") == "configuration"
        return needs_layout or super().needs_spec(params)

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
        hamiltonian_form: str = "mlp",
        action_mode: str = "embedding",
        action_embedding: str = "zero_force",
        decoding: str = "delta",
        learn_dt: bool = False,
        dt_init: float = 0.05,
        time_scale: float = 1.0,
        action_init_scale: float = 1.0,
        integrator: str = "euler",
        hamiltonian_gradient: str = "analytic",
        metric_bound: float | None = None,
        metric_floor: float = 0.0,
        shared_trunk: bool = False,
        k_reconstruction: float = 0.02,
        poisson: bool = False,
        k_poisson: float = 0.01,
        action_norm: bool = False,
        k_action: float = 5.0,
        contrastive: bool = False,
        k_contrastive: float = 1e-5,
        geco_kwargs: dict[str, float] | None = None,
        n_encoder_frames: int = 1,
        time_reversal: bool = False,
    ) -> None:
        super().__init__(obs_dim, act_dim, dt, physics_spec, n_encoder_frames)
        if action_mode not in ("embedding", "hamiltonian", "none"):
            raise ValueError(f"action_mode must be 'embedding', 'hamiltonian' or 'none', got {action_mode!r}")
        if action_embedding not in ACTION_EMBEDDINGS:
            valid = ", ".join(ACTION_EMBEDDINGS)
            raise ValueError(f"action_embedding must be one of {valid}, got {action_embedding!r}")
        if decoding not in ("absolute", "delta"):
            raise ValueError(f"decoding must be 'absolute' or 'delta', got {decoding!r}")
        if hamiltonian_form not in ("mlp", "mechanical"):
            raise ValueError(f"hamiltonian_form must be 'mlp' or 'mechanical', got {hamiltonian_form!r}")
        if hamiltonian_gradient not in ("analytic", "autograd"):
            raise ValueError(f"hamiltonian_gradient must be 'analytic' or 'autograd', got {hamiltonian_gradient!r}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"Unknown integrator {integrator!r}; valid: {', '.join(INTEGRATORS)}")
        if (action_norm and action_mode != "embedding") or (contrastive and n_encoder_frames != 1):
            raise ValueError("the action-norm constraint needs action_mode='embedding'; contrastive needs 1 frame")
        if time_reversal and (physics_spec is None or n_encoder_frames != 1):
            raise ValueError(
                "time_reversal=True needs the system's observation layout and one encoder frame: build the model "
                "with system= (one of the seven systems) or physics_spec=, and n_encoder_frames=1"
            )
        if action_embedding == "configuration" and (physics_spec is None or action_mode != "embedding"):
            raise ValueError(
                "action_embedding='configuration' reads the configuration entries off the observation layout and is "
                "an action force: build the model with system= or physics_spec=, and action_mode='embedding'"
            )
        self._record_config(
            latent_dim=latent_dim, hidden_sizes=hidden_sizes, hamiltonian_sizes=hamiltonian_sizes,
            activation=activation, hamiltonian_activation=hamiltonian_activation, hamiltonian_form=hamiltonian_form,
            action_mode=action_mode,
            action_embedding=action_embedding, decoding=decoding, learn_dt=learn_dt, dt_init=dt_init,
            time_scale=time_scale, action_init_scale=action_init_scale, integrator=integrator,
            hamiltonian_gradient=hamiltonian_gradient, metric_bound=metric_bound, metric_floor=metric_floor,
            shared_trunk=shared_trunk, k_reconstruction=k_reconstruction, poisson=poisson,
            k_poisson=k_poisson, action_norm=action_norm, k_action=k_action, contrastive=contrastive,
            k_contrastive=k_contrastive, geco_kwargs=geco_kwargs, n_encoder_frames=n_encoder_frames,
            time_reversal=time_reversal,
        )  # fmt: skip
        self.latent_dim, self.action_mode, self.integrator = latent_dim, action_mode, integrator
        self.time_scale = time_scale
        self.action_embedding_form, self.decoding = action_embedding, decoding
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
        if hamiltonian_form == "mechanical":
            self.hamiltonian_net = MechanicalHamiltonian(
                n, extra, tuple(hamiltonian_sizes), hamiltonian_activation, metric_bound, metric_floor, shared_trunk
            )
        else:
            self.hamiltonian_net = HamiltonianMLP(2 * n + extra, tuple(hamiltonian_sizes), hamiltonian_activation)
        self.action_net: nn.Sequential | None = None
        if action_mode == "embedding":
            # A_zeta(x, a) in R^n, or G_zeta(x) (G_zeta(c)) in R^{n x act_dim} for the affine (configuration) form
            affine = action_embedding in ("affine", "configuration")
            in_dim = obs_dim + (0 if affine else act_dim)
            if action_embedding == "configuration":  # the entries that time reversal keeps: all but the velocities
                even = [i for i, entry in enumerate(physics_spec.observation_layout) if entry.kind != "velocity"]
                # not persistent: rebuilt from the layout, so the weights of every earlier form load unchanged
                self.register_buffer("configuration_entries", th.tensor(even, dtype=th.long), persistent=False)
                in_dim = len(even)
            out_dim = n * (act_dim if affine else 1)
            self.action_net = mlp(in_dim, out_dim, hidden, activation)
            with th.no_grad():
                self.action_net[-1].weight.mul_(action_init_scale)
                self.action_net[-1].bias.mul_(action_init_scale)
        if learn_dt:
            self.raw_dt = nn.Parameter(th.tensor(_inverse_softplus(dt_init)))
        else:
            self.raw_dt = None
        self.geco = GECO(tuple(self.thresholds), **(geco_kwargs or {}))
        self.time_reversal, self.hamiltonian_form = time_reversal, hamiltonian_form
        # The mechanical form is even in p already; the MLP's H is made so by averaging with H(q, -p).
        self._mirror_hamiltonian = time_reversal and hamiltonian_form == "mlp"
        if time_reversal:  # +1 on positions, -1 on velocities: R x in raw units (obs_dim,)
            signs = th.tensor([-1.0 if entry.kind == "velocity" else 1.0 for entry in physics_spec.observation_layout])
            self.register_buffer("reversal_signs", signs)

    # -- pieces --------------------------------------------------------------------------------------------------
    @property
    def time_step(self) -> th.Tensor | float:
        """dt of the latent dynamics: the environment's, or the learned one (always > 0)."""
        return F.softplus(self.raw_dt) if self.raw_dt is not None else self.dt * self.time_scale

    def reverse_latent(self, latent: th.Tensor) -> th.Tensor:
        """(q, p) -> (q, -p) ``(..., 2n)``: time reversal in the latent phase space (extra trailing entries, such as
        INP-HGN's action, are kept)."""
        n = self.latent_dim
        return th.cat([latent[..., :n], -latent[..., n : 2 * n], latent[..., 2 * n :]], -1)

    def reverse_observation(self, x_normalized: th.Tensor) -> th.Tensor:
        """R x ``(..., obs_dim)``, the velocities negated, for normalized observations (in raw units R is a sign)."""
        return self.normalize_obs(self.denormalize_obs(x_normalized) * self.reversal_signs)

    @staticmethod
    def _mirror_average(
        function: Callable[[th.Tensor], th.Tensor],
        x: th.Tensor,
        reverse_input: Callable[[th.Tensor], th.Tensor],
        reverse_output: Callable[[th.Tensor], th.Tensor] | None = None,
    ) -> th.Tensor:
        """(f(x) + R_out f(R_in x)) / 2: ``function`` made equivariant (or, without ``reverse_output``, invariant)
        under time reversal.

        Both readings go through ``function`` as one batch of twice the rows: on a CPU the small layers cost about
        as much per call as per row, so this halves the symmetry's price (the two readings may differ from
        separate calls in the last bit, as a matrix kernel sums a row by its position in the batch)."""
        # (B, d) and (B, d) -> (2B, d) -> f -> two (B, d_out)
        direct, mirrored = function(th.cat([x, reverse_input(x)], 0)).chunk(2, 0)
        return 0.5 * (direct + (mirrored if reverse_output is None else reverse_output(mirrored)))

    def _encoder_stats(self, frames_normalized: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        # (B, k, obs_dim) -> (B, k * obs_dim) -> mean and log-variance, each (B, 2n)
        if not self.time_reversal:
            mean, log_var = self.encoder(frames_normalized.flatten(1)).chunk(2, -1)
            return mean, log_var.clamp(-10.0, 5.0)
        # mean(R x) = (m_q, -m_p), var(R x) = var(x): average the two readings, one batch of 2B rows
        both = th.cat([frames_normalized, self.reverse_observation(frames_normalized)], 0).flatten(1)
        direct, mirrored = self.encoder(both).chunk(2, 0)
        (mean, log_var), (reversed_mean, reversed_log_var) = direct.chunk(2, -1), mirrored.chunk(2, -1)
        mean = 0.5 * (mean + self.reverse_latent(reversed_mean))
        log_var = 0.5 * (log_var + reversed_log_var)
        return mean, log_var.clamp(-10.0, 5.0)

    def _transform(self, z: th.Tensor) -> th.Tensor:
        """f_psi(z) -> s ``(B, 2n)``; with time reversal f(R z) = R f(z) by construction."""
        if self.time_reversal:
            return self._mirror_average(self.transformer, z, self.reverse_latent, self.reverse_latent)
        return self.transformer(z)

    def decode_normalized(self, latent: th.Tensor) -> th.Tensor:
        """d_theta(s) ``(..., obs_dim)`` in normalized units; with time reversal d(R s) = R d(s) by construction."""
        if self.time_reversal:
            return self._mirror_average(self.decoder, latent, self.reverse_latent, self.reverse_observation)
        return self.decoder(latent)

    def _hamiltonian_gradient(self, inputs: th.Tensor) -> th.Tensor:
        """dH/d(inputs) ``(B, 2n [+ act_dim])``; with time reversal, of H(q, p) + H(q, -p) halved."""

        def gradient(x: th.Tensor) -> th.Tensor:
            if self.hamiltonian_gradient == "analytic":
                return self.hamiltonian_net.gradient(x)
            return autograd_input_gradient(self.hamiltonian_net, x)

        if self._mirror_hamiltonian:  # d/dp of H(q, -p) is -(dH/dp)(q, -p)
            return self._mirror_average(gradient, inputs, self.reverse_latent, self.reverse_latent)
        return gradient(inputs)

    def force(self, x_normalized: th.Tensor, action: th.Tensor) -> th.Tensor | None:
        """The action's force on the momenta ``(B, n)`` at the normalized observation x_t ``(B, obs_dim)`` and the
        raw action ``(B, act_dim)``; None without an action embedding (HGN, INP-HGN)."""
        if self.action_net is None:
            return None
        if self.action_embedding_form == "configuration":  # even under time reversal as it stands
            configuration = x_normalized.index_select(-1, self.configuration_entries)
            return affine_force(self.action_net, configuration, action / self.act_std, self.latent_dim)
        if self.time_reversal:  # a force is even under time reversal: F(R x, a) = F(x, a)
            # one batch of 2B rows, as in _mirror_average: (B, obs_dim) x 2 -> (2B, obs_dim) -> (2B, n) -> (B, n) x 2
            both = th.cat([x_normalized, self.reverse_observation(x_normalized)], 0)
            direct, mirrored = self._force(both, th.cat([action, action], 0)).chunk(2, 0)
            return 0.5 * (direct + mirrored)
        return self._force(x_normalized, action)

    def _force(self, x_normalized: th.Tensor, action: th.Tensor) -> th.Tensor:
        if self.action_embedding_form == "affine":
            return affine_force(self.action_net, x_normalized, action / self.act_std, self.latent_dim)
        inputs = th.cat([x_normalized, self.normalize_act(action)], -1)
        if self.action_embedding_form == "paper":
            return self.action_net(inputs)
        at_zero = th.cat([x_normalized, self.normalize_act(th.zeros_like(action))], -1)
        return zero_force(self.action_net, inputs, at_zero)

    def hamiltonian(self, latent: th.Tensor) -> th.Tensor:
        """The learned H ``(B,)`` at the latent states ``(B, 2n)``; INP-HGN's H(q, p, a) at zero action."""
        if self.action_mode == "hamiltonian":
            zero = self.normalize_act(latent.new_zeros(*latent.shape[:-1], self.act_dim))
            latent = th.cat([latent, zero], -1)
        if self._mirror_hamiltonian:
            return self._mirror_average(self.hamiltonian_net, latent, self.reverse_latent)
        return self.hamiltonian_net(latent)

    def _step_normalized(self, s: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """One latent step from s (B, 2n); also returns the decoded normalized observation x_t (B, obs_dim)."""
        x_t = self.decode_normalized(s)
        a = self.normalize_act(action)
        q, p = s.split(self.latent_dim, -1)

        def gradient(q: th.Tensor, p: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
            inputs = [q, p, a] if self.action_mode == "hamiltonian" else [q, p]
            # (B, 2n [+ act_dim]) -> dH/d(inputs); the action's derivative is not used
            grad = self._hamiltonian_gradient(th.cat(inputs, -1))
            return grad[..., : self.latent_dim], grad[..., self.latent_dim : 2 * self.latent_dim]

        force = self.force(x_t, action)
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
        decoded.append(self.decode_normalized(s))
        return th.stack(states, 1), th.stack(decoded, 1)

    # -- the contract --------------------------------------------------------------------------------------------
    def encode(self, observations: th.Tensor) -> th.Tensor:
        """The mean of q_phi(z | x) through the transformer: deterministic, as used for prediction."""
        mean, _ = self._encoder_stats(self.normalize_obs(self._frames(observations)))
        return self._transform(mean)

    def step(self, latent: th.Tensor, action: th.Tensor) -> th.Tensor:
        return self._step_normalized(latent, action)[0]

    def decode(self, latent: th.Tensor) -> th.Tensor:
        return self.denormalize_obs(self.decode_normalized(latent))

    def rollout(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        # One decoder pass per state: the step needs the decoded observation anyway.
        frames = self._frames(observations)
        decoded = self.denormalize_obs(self._unroll(self.encode(frames), actions)[1])
        if self.decoding == "delta":
            # x_hat_t = x_0 + d(s_t) - d(s_0): (B, obs_dim) -> (B, 1, obs_dim) against (B, T + 1, obs_dim)
            decoded = decoded + (frames[:, -1].to(decoded.dtype) - decoded[:, 0])[:, None]
        return decoded

    def loss_tensors(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        k = self.n_encoder_frames
        target = self.normalize_obs(observations[:, k - 1 :])  # (B, T + 2 - k, obs_dim)
        mean, log_var = self._encoder_stats(self.normalize_obs(observations[:, :k]))
        z = mean + th.randn_like(mean) * (0.5 * log_var).exp() if self.training else mean
        states, decoded = self._unroll(self._transform(z), actions[:, k - 1 :])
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
            norm = th.sqrt(sum((w**2).sum() for w in self.action_net.parameters()))
            constraints["action_norm"] = norm - self.thresholds["action_norm"]
        if "contrastive" in self.thresholds:
            # Encode every true observation of the window: (B, T, obs_dim) -> (B * T, 2n) -> (B, T, 2n)
            batch, steps = observations.shape[0], observations.shape[1] - 1
            encoded_mean, _ = self._encoder_stats(self.normalize_obs(observations[:, 1:]).reshape(-1, 1, self.obs_dim))
            encoded = self._transform(encoded_mean).reshape(batch, steps, -1)
            gap = (encoded - states[:, 1:]).norm(dim=-1).mean()
            constraints["contrastive"] = gap - self.thresholds["contrastive"]
        loss, metrics = self.geco(kl, constraints)
        metrics.update({"loss": loss.detach(), "kl": kl.detach(), "mae_normalized": error.detach().abs().mean()})
        if self.raw_dt is not None:
            metrics["dt"] = self.time_step.detach()
        return loss, metrics


register_world_model("achgn", HamiltonianGenerativeNetwork)
register_world_model("achgn_star", HamiltonianGenerativeNetwork, learn_dt=True)
register_world_model("hgn", HamiltonianGenerativeNetwork, action_mode="none")
register_world_model("inp_hgn", HamiltonianGenerativeNetwork, action_mode="hamiltonian")
# The paper's eq. 3 as written, decoded absolutely: the rows that reproduce its Table 2.
register_world_model("achgn_paper", HamiltonianGenerativeNetwork, action_embedding="paper", decoding="absolute")
register_world_model(
    "achgn_star_paper", HamiltonianGenerativeNetwork, learn_dt=True, action_embedding="paper", decoding="absolute"
)
# Mechanical structure built in: H = |A(q) p|^2 / 2 + V(q) and the time-reversal symmetry (docs/world_models.md),
# stepped by the implicit midpoint rule, symplectic for this non-separable H (explicit Euler's open-loop rollouts blew
# up on the acrobot and the chains), with A and V on one trunk (half the gradient's cost). A = 5 tanh(MLP(q) / 5):
# the trained factors' entries reach about 4 on the data, and an unbounded A grew with q on a rollout that left
# them until the midpoint step diverged (acro3bot); M(q)^-1 = A^T A + 0.01 I is positive definite. The action pushes
# as a mechanical system's actuators do, F = G(c) a on the configuration entries c alone (even under time reversal, so
# no mirrored pass of the force), and H is 96-96 wide instead of 128-128: the H's two gradient evaluations per midpoint
# step are the cost, and the two choices together bring a gradient step under 2x the paper form's
# (docs/benchmarks.md, "What the mechanical AC-HGN costs") at the same supervised error.
MECHANICAL = {
    "hamiltonian_form": "mechanical", "time_reversal": True, "integrator": "midpoint", "shared_trunk": True,
    "metric_bound": 5.0, "metric_floor": 0.01, "action_embedding": "configuration", "hamiltonian_sizes": (96, 96),
}  # fmt: skip
register_world_model("achgn_mech", HamiltonianGenerativeNetwork, **MECHANICAL)
register_world_model("achgn_star_mech", HamiltonianGenerativeNetwork, learn_dt=True, **MECHANICAL)
register_world_model("achgn_poiss", HamiltonianGenerativeNetwork, poisson=True)
register_world_model("achgn_act", HamiltonianGenerativeNetwork, action_norm=True)
register_world_model("achgn_contr", HamiltonianGenerativeNetwork, contrastive=True)
register_world_model("achgn_all", HamiltonianGenerativeNetwork, poisson=True, action_norm=True, contrastive=True)

"""AC-HGN in the task's generalized coordinates (``achgn_coords``): the mechanical AC-HGN without an autoencoder.

Where a task has coordinates (a :class:`PhysicsSpec`: the seven systems, Pendulum-v1), the phase space need not be
learned: q is read off the observation (``atan2`` for angles) and the momenta are those of the learned kinetic energy.
What is learned is what AC-HGN learns besides its autoencoder: the Hamiltonian and the action's force on the momenta.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch as th

from sb3_achgn.envs.systems import PhysicsSpec
from sb3_achgn.world_models.base import WorldModel
from sb3_achgn.world_models.coordinates import ConfigurationFeatures, ExogenousEntries, check_coordinate_model
from sb3_achgn.world_models.hamiltonian import MechanicalHamiltonian
from sb3_achgn.world_models.integrators import INTEGRATORS
from sb3_achgn.world_models.networks import affine_force, mlp, zero_force
from sb3_achgn.world_models.registry import register_world_model

ACTION_EMBEDDINGS = ("state", "configuration", "none")
"""The learned force's forms (``action_embedding``): on the state and the action, affine on the configuration, none."""


class CoordinateHamiltonianNetwork(WorldModel):
    """AC-HGN (L4DC 2025) with its phase space fixed to the system's generalized coordinates and momenta.

    The latent state is s = (q, p): q the generalized coordinates read off the observation
    (:meth:`PhysicsSpec.obs_to_generalized`), p = M(q) q_dot the canonical momenta of the learned Hamiltonian

    H(q, p) = |A(c) p|^2 / 2 + epsilon |p|^2 / 2 + V(c),  c = trig(q) (raw x of a slide, cos and sin of an angle),

    a :class:`~sb3_achgn.world_models.hamiltonian.MechanicalHamiltonian` on the features c, so that H is periodic in
    the angles, even in p and quadratic and positive definite in p (M(q)^-1 = A^T A + epsilon I). One env step:

    - half the action's known impulse on p, dt tau(a) / 2 (``PhysicsSpec.generalized_force``: the action clipped,
      scaled and put on the actuated coordinates); the implicit midpoint rule for H over dt (symplectic and
      time-reversible for this non-separable H); the other half of the impulse (Strang splitting, second order);
    - plus AC-HGN's learned action embedding on the momenta, zero at zero action and zero at initialisation: what
      the known force does not explain (an actuator's own dynamics); F = A_zeta(x_t, a) - A_zeta(x_t, 0) by default,
      or G(c) a on the configuration alone (``action_embedding``; the agents' default, docs/world_models.md).

    Decoding is exact: q_dot = dH/dp = M(q)^-1 p, and the observation is ``generalized_to_obs(q, q_dot)``. This is
    Symplectic ODE-Net's structure (Zhong, Dey & Chakraborty, ICLR 2020) and the Hamiltonian twin of the LNN
    baseline; it departs from AC-HGN's encoder-decoder and GECO objective, which have nothing to learn here: the loss
    is the L1 error of the open-loop rollout in normalized units, as the LNN's and the DNN's (docs/world_models.md).

    :param obs_dim: observation size (must be the spec's).
    :param act_dim: action size (must be the spec's).
    :param dt: environment time step in seconds.
    :param physics_spec: the system's :class:`PhysicsSpec`; required.
    :param n_encoder_frames: must be 1: (q, q_dot) is read off one observation.
    :param hamiltonian_sizes: widths of the Hamiltonian's trunk (A and V share it).
    :param hidden_sizes: widths of the action embedding A_zeta.
    :param activation: a smooth activation of :data:`~sb3_achgn.world_models.hamiltonian.ACTIVATIONS` (H's).
    :param metric_floor: epsilon, the floor of M(q)^-1's eigenvalues.
    :param integrator: one of :data:`~sb3_achgn.world_models.integrators.INTEGRATORS`; ``"midpoint"`` by default.
    :param substeps: integrator steps per env step.
    :param known_force: add the spec's generalized force as an impulse (False: the learned embedding alone, as in
        AC-HGN).
    :param action_embedding: the learned force on the momenta: ``"state"`` (F = A_zeta(x_t, a) - A_zeta(x_t, 0), an
        MLP on the observation and the action), ``"configuration"`` (F = G(c) a, affine in the action with a gain
        matrix from an MLP on the configuration features c alone: the input map of a port-Hamiltonian system) or
        ``"none"`` (the known force alone; needs ``known_force``).
    :param shared_trunk: A(c) and V(c) read one hidden network (False: one network each, as the LNN's M and V).
    """

    name = "achgn_coords"
    default_learning_rate = 1e-3
    needs_physics_spec = True

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        dt: float,
        physics_spec: PhysicsSpec | None = None,
        n_encoder_frames: int = 1,
        hamiltonian_sizes: Sequence[int] = (64, 64),
        hidden_sizes: Sequence[int] = (64, 64),
        activation: str = "softplus",
        metric_floor: float = 1e-3,
        integrator: str = "midpoint",
        substeps: int = 1,
        known_force: bool = True,
        action_embedding: str = "state",
        shared_trunk: bool = True,
    ) -> None:
        super().__init__(obs_dim, act_dim, dt, physics_spec=physics_spec, n_encoder_frames=n_encoder_frames)
        check_coordinate_model(self.name, obs_dim, act_dim, physics_spec, n_encoder_frames, activation, substeps)
        if integrator not in INTEGRATORS:
            raise ValueError(f"Unknown integrator {integrator!r}; valid: {', '.join(INTEGRATORS)}")
        if not metric_floor > 0:
            raise ValueError(f"metric_floor must be > 0 (M(q) is its inverse), got {metric_floor!r}")
        if action_embedding not in ACTION_EMBEDDINGS:
            raise ValueError(f"Unknown action_embedding {action_embedding!r}; valid: {', '.join(ACTION_EMBEDDINGS)}")
        if not known_force and action_embedding == "none":
            raise ValueError("known_force=False with action_embedding='none' leaves the action no effect: keep one")
        self.spec, self.n = physics_spec, physics_spec.n
        self.latent_dim = self.n
        self.integrator, self.substeps, self.known_force = integrator, int(substeps), bool(known_force)
        self.action_embedding = action_embedding
        self.features = ConfigurationFeatures(physics_spec)
        self.exogenous = ExogenousEntries(physics_spec)  # none on the seven systems
        # The networks read c = trig(q) (P entries) where MechanicalHamiltonian reads (q, extra): n + (P - n).
        extra = self.features.dim - self.n
        self.hamiltonian_net = MechanicalHamiltonian(
            self.n, extra, tuple(hamiltonian_sizes), activation, None, metric_floor, bool(shared_trunk)
        )
        self.action_net = None
        if action_embedding == "state":
            self.action_net = mlp(obs_dim + act_dim, self.n, tuple(hidden_sizes), "silu")
        elif action_embedding == "configuration":  # (P,) -> (n * act_dim,): G(c)
            self.action_net = mlp(self.features.dim, self.n * act_dim, tuple(hidden_sizes), "silu")
        if self.action_net is not None:
            with th.no_grad():  # zero at initialisation: the known force alone to begin with
                self.action_net[-1].weight.zero_()
                self.action_net[-1].bias.zero_()
        self._record_config(
            n_encoder_frames=n_encoder_frames, hamiltonian_sizes=[int(h) for h in hamiltonian_sizes],
            hidden_sizes=[int(h) for h in hidden_sizes], activation=activation, metric_floor=float(metric_floor),
            integrator=integrator, substeps=self.substeps, known_force=self.known_force,
            action_embedding=action_embedding, shared_trunk=bool(shared_trunk),
        )  # fmt: skip

    # -- the Hamiltonian -----------------------------------------------------------------------------------------
    def _gradient(self, q: th.Tensor, p: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """dH/dq and dH/dp, each ``(B, n)``: the features' chain rule on the network's dH/dc."""
        features = self.features(q)
        dh_dfeatures, dh_dp = self.hamiltonian_net.configuration_gradient(features, p)
        # (B, n, P) @ (B, P, 1) -> (B, n)
        dh_dq = (self.features.jacobian(features) @ dh_dfeatures[..., None]).squeeze(-1)
        return dh_dq, dh_dp

    def _inverse_mass(self, q: th.Tensor) -> th.Tensor:
        """M(q)^-1 = A^T A + epsilon I ``(B, n, n)``."""
        factor = self.hamiltonian_net.factor(self.features(q))
        eye = th.eye(self.n, dtype=q.dtype, device=q.device)
        return factor.transpose(-1, -2) @ factor + self.hamiltonian_net.metric_floor * eye

    def hamiltonian(self, latent: th.Tensor) -> th.Tensor:
        """The learned H ``(B,)`` at s = (q, p) ``(B, 2n)`` (carried entries after them are ignored)."""
        q, p = latent[..., : self.n], latent[..., self.n : 2 * self.n]
        features = self.features(q)
        # MechanicalHamiltonian's input is (its q, p, its extra): here (c[:n], p, c[n:])
        return self.hamiltonian_net(th.cat([features[..., : self.n], p, features[..., self.n :]], -1))

    # -- the contract --------------------------------------------------------------------------------------------
    def encode(self, observations: th.Tensor) -> th.Tensor:
        """``(B, k, obs_dim) -> (B, 2n + c)``: q of the last frame, p = M(q) q_dot (a linear solve), then the c
        carried entries (a Gymnasium task's: :class:`~sb3_achgn.world_models.coordinates.ExogenousEntries`)."""
        last = observations[:, -1].to(self.obs_mean.dtype)
        q, q_dot = self.spec.obs_to_generalized(last)
        p = th.linalg.solve(self._inverse_mass(q), q_dot[..., None]).squeeze(-1)  # (B, n, n) \ (B, n, 1)
        return th.cat([q, p, self.exogenous.carried(last)], -1)

    def _damping_impulse(self, q: th.Tensor, p: th.Tensor, h: float) -> th.Tensor:
        """The joints' damping over h, ``-damping * q_dot * h`` with q_dot = M(q)^-1 p ``(B, n)`` (zero without)."""
        q_dot = (self._inverse_mass(q) @ p[..., None]).squeeze(-1)
        return self.spec.damping_force(q_dot) * h

    def step(self, latent: th.Tensor, action: th.Tensor) -> th.Tensor:
        return self.step_decoded(latent, action, self.decode(latent))

    def step_decoded(self, latent: th.Tensor, action: th.Tensor, decoded: th.Tensor) -> th.Tensor:
        """:meth:`step` given ``decoded = decode(latent)``, the observation the action embedding reads (a rollout
        hands it on: one metric evaluation fewer per step)."""
        q, p, carried = latent[..., : self.n], latent[..., self.n : 2 * self.n], latent[..., 2 * self.n :]
        action = action.to(latent.dtype)
        impulse = self.spec.generalized_force(action) * (0.5 * self.dt / self.substeps) if self.known_force else None
        h = self.dt / self.substeps
        damped = bool(self.spec.damping) and any(self.spec.damping)
        for _ in range(self.substeps):
            if impulse is not None:
                p = p + impulse
            if damped:  # half the damping impulse on each side, like the action's (Strang splitting)
                p = p + self._damping_impulse(q, p, 0.5 * h)
            q, p = INTEGRATORS[self.integrator](self._gradient, q, p, h)
            if damped:
                p = p + self._damping_impulse(q, p, 0.5 * h)
            if impulse is not None:
                p = p + impulse
        if self.action_embedding == "configuration":  # G(c) a at the step's starting configuration
            p = p + affine_force(self.action_net, self.features(latent[..., : self.n]), action / self.act_std, self.n)
        elif self.action_net is not None:
            x_t = self.normalize_obs(decoded)
            pushed = th.cat([x_t, self.normalize_act(action)], -1)
            at_zero = th.cat([x_t, self.normalize_act(th.zeros_like(action))], -1)
            p = p + zero_force(self.action_net, pushed, at_zero)
        return th.cat([q, p, carried], -1)

    def decode(self, latent: th.Tensor) -> th.Tensor:
        """``(B, 2n + c) -> (B, obs_dim)``: q_dot = M(q)^-1 p, then the observation at (q, q_dot), exactly (the
        predicted entries from their head)."""
        q, p, carried = latent[..., : self.n], latent[..., self.n : 2 * self.n], latent[..., 2 * self.n :]
        q_dot = (self._inverse_mass(q) @ p[..., None]).squeeze(-1)
        exogenous = self.exogenous.decode(self.features(q), q_dot, carried, self.obs_mean, self.obs_std)
        return self.spec.generalized_to_obs(q, q_dot, exogenous)

    def loss_tensors(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """L1 open-loop error over the window ``(B, T + 1, obs_dim)`` in normalized units (as the LNN's)."""
        observations = observations.to(self.obs_mean.dtype)
        predictions = self.rollout(observations[:, 0], actions)  # (B, T + 1, obs_dim); entry 0 is exact
        mae = (self.normalize_obs(predictions) - self.normalize_obs(observations)).abs().mean()
        return mae, {"loss": mae.detach(), "mae_normalized": mae.detach()}


register_world_model("achgn_coords", CoordinateHamiltonianNetwork)

"""The world-model contract that every model here honours, so one trainer, one evaluator and one Dyna loop serve all.

Shapes (B = batch, T = steps, k = encoder frames, d = latent size of the model):

- ``set_normalization(observations (N, obs_dim), actions (N, act_dim))``: per-dimension mean and standard deviation,
  stored as registered buffers (``obs_mean``, ``obs_std``, ``act_mean``, ``act_std``), saved with the weights.
- ``encode(observations (B, k, obs_dim)) -> latent (B, d)``: the latent state of the last of the first k observations
  (k = ``n_encoder_frames``, 1 by default). Raw observation units in, model units out.
- ``step(latent (B, d), action (B, act_dim)) -> latent (B, d)``: one env step of the latent dynamics.
- ``decode(latent (B, d)) -> observation (B, obs_dim)``: back to raw observation units.
- ``decoding_offset(observation (B, obs_dim), latent (B, d)) -> (B, obs_dim)``: what prediction adds to every
  decoded state of a rollout branched from ``observation``. Zero for ``decoding="absolute"``; for ``"delta"``
  ``observation - decode(latent)``, so that x_hat_t = x_0 + d(s_t) - d(s_0): the model predicts the *change* since
  the branch, and the autoencoder's round-trip error at x_0 cancels.
- ``rollout(observations (B, k, obs_dim) or (B, obs_dim), actions (B, T, act_dim)) -> (B, T + 1, obs_dim)``: open loop
  from the first observation(s) and the actions alone, decoded with the offset above; entry 0 is the decoded
  initial state (the observation itself under delta decoding).
- ``loss_tensors(observations (B, T + 1, obs_dim), actions (B, T, act_dim)) -> (scalar, {name: scalar tensor})``:
  the training objective on a window and named metrics, as tensors. It must be a pure function of the model's
  parameters and buffers (no ``.item()``, no Python branch on a tensor's value), so that an ensemble can
  ``torch.func.vmap`` it over stacked members; checks of the input belong in ``loss``.
- ``loss(observations, actions) -> (scalar, {name: float})``: the input checked, then ``loss_tensors``, its metrics
  as floats for logs (``world_model/<name>``).

Hamiltonian models also have ``hamiltonian(latent (B, d)) -> (B,)``: the learned H at zero action, the very
function whose gradient moves the latent state in ``step``.

Every model takes ``(obs_dim, act_dim, dt)`` and keyword hyperparameters, and records the hyperparameters that
rebuild it with ``_record_config(**keywords)`` in its ``__init__``; ``config`` returns them with the sizes and the
system, which is what :func:`~sb3_achgn.world_models.save_world_model` writes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any, ClassVar

import torch as th
from torch import nn

from sb3_achgn.envs.systems import PhysicsSpec


class WorldModel(nn.Module, ABC):
    """Base class of the world models; its module docstring is the contract.

    :param obs_dim: observation size.
    :param act_dim: action size.
    :param dt: environment time step in seconds.
    :param physics_spec: the system's :class:`PhysicsSpec`, where the model needs one (LNN) or None.
    :param n_encoder_frames: observations the encoder sees (k).
    """

    name: ClassVar[str] = ""
    decoding: str = "absolute"
    """``"absolute"`` or ``"delta"`` (see the module docstring); models whose latent state is the observation itself
    (DNN, LNN) decode exactly, where both are the same."""
    needs_physics_spec: ClassVar[bool] = False
    """Whether every model of the class reads (q, q_dot) off the observation through a :class:`PhysicsSpec` (the
    LNN); :meth:`needs_spec` says it for one set of hyperparameters."""
    default_learning_rate: ClassVar[float] = 1e-3
    """What the trainer uses unless it is given a learning rate."""

    @classmethod
    def needs_spec(cls, params: Mapping[str, Any]) -> bool:
        """Whether a model of this class built with the hyperparameters ``params`` needs a :class:`PhysicsSpec`."""
        del params
        return cls.needs_physics_spec

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        dt: float,
        physics_spec: PhysicsSpec | None = None,
        n_encoder_frames: int = 1,
    ) -> None:
        super().__init__()
        if dt <= 0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.obs_dim, self.act_dim, self.dt = obs_dim, act_dim, float(dt)
        self.physics_spec = physics_spec
        self.n_encoder_frames = n_encoder_frames
        self.register_buffer("obs_mean", th.zeros(obs_dim))
        self.register_buffer("obs_std", th.ones(obs_dim))
        self.register_buffer("act_mean", th.zeros(act_dim))
        self.register_buffer("act_std", th.ones(act_dim))
        self._config: dict[str, Any] = {}

    # -- normalization -------------------------------------------------------------------------------------------
    @th.no_grad()
    def set_normalization(self, observations: th.Tensor, actions: th.Tensor, min_std: float = 1e-3) -> None:
        """Per-dimension statistics of ``observations (N, obs_dim)`` and ``actions (N, act_dim)``.

        ``min_std`` keeps near-constant dimensions (a cos that hardly moves) from blowing up.
        """
        observations = th.as_tensor(observations, dtype=self.obs_mean.dtype).reshape(-1, self.obs_dim)
        actions = th.as_tensor(actions, dtype=self.act_mean.dtype).reshape(-1, self.act_dim)
        if not (th.isfinite(observations).all() and th.isfinite(actions).all()):
            raise ValueError("normalization data contain NaN or inf")
        self.obs_mean.copy_(observations.mean(0))
        self.obs_std.copy_(observations.std(0).clamp_min(min_std))
        self.act_mean.copy_(actions.mean(0))
        self.act_std.copy_(actions.std(0).clamp_min(min_std))

    def normalize_obs(self, obs: th.Tensor) -> th.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def denormalize_obs(self, obs: th.Tensor) -> th.Tensor:
        return obs * self.obs_std + self.obs_mean

    def normalize_act(self, action: th.Tensor) -> th.Tensor:
        return (action - self.act_mean) / self.act_std

    # -- the contract --------------------------------------------------------------------------------------------
    @abstractmethod
    def encode(self, observations: th.Tensor) -> th.Tensor:
        """``(B, k, obs_dim) -> (B, d)``."""

    @abstractmethod
    def step(self, latent: th.Tensor, action: th.Tensor) -> th.Tensor:
        """``(B, d), (B, act_dim) -> (B, d)``."""

    @abstractmethod
    def decode(self, latent: th.Tensor) -> th.Tensor:
        """``(B, d) -> (B, obs_dim)`` in raw observation units."""

    @abstractmethod
    def loss_tensors(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """Training objective on windows ``(B, T + 1, obs_dim)``, ``(B, T, act_dim)``, metrics as tensors."""

    def loss(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, dict[str, float]]:
        """The training objective on checked windows, and its metrics as floats."""
        self._check_window(observations, actions)
        loss, metrics = self.loss_tensors(observations, actions)
        return loss, {key: float(value) for key, value in metrics.items()}

    def decoding_offset(self, observation: th.Tensor, latent: th.Tensor, decoded: th.Tensor | None = None) -> th.Tensor:
        """``(B, obs_dim)`` added to every decoded state of a rollout that starts at ``observation`` (B, obs_dim);
        ``decoded``: ``decode(latent)`` where the caller has it already."""
        if self.decoding == "delta":
            return observation - (self.decode(latent) if decoded is None else decoded)
        return th.zeros_like(observation)

    def step_decoded(self, latent: th.Tensor, action: th.Tensor, decoded: th.Tensor) -> th.Tensor:
        """:meth:`step` given ``decoded = decode(latent)``, which a rollout has at hand: a model whose step reads
        the decoded observation (``achgn_coords``' action embedding) overrides this to decode once per state."""
        del decoded
        return self.step(latent, action)

    def rollout(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Open-loop prediction ``(B, T + 1, obs_dim)`` from the first observation(s) and actions (B, T, act_dim)."""
        frames = self._frames(observations)
        latent = self.encode(frames)
        decoded = self.decode(latent)
        offset = self.decoding_offset(frames[:, -1].to(latent.dtype), latent, decoded)
        predictions = [decoded + offset]
        for t in range(actions.shape[1]):
            latent = self.step_decoded(latent, actions[:, t], decoded)
            decoded = self.decode(latent)
            predictions.append(decoded + offset)
        # T + 1 tensors (B, obs_dim) -> (B, T + 1, obs_dim)
        return th.stack(predictions, 1)

    # -- helpers -------------------------------------------------------------------------------------------------
    def _frames(self, observations: th.Tensor) -> th.Tensor:
        """The encoder's input ``(B, k, obs_dim)`` from ``(B, obs_dim)`` or a window ``(B, >= k, obs_dim)``."""
        if observations.dim() == 2:
            observations = observations[:, None]
        if observations.shape[1] < self.n_encoder_frames:
            raise ValueError(f"{self.name} encodes {self.n_encoder_frames} frames, got {observations.shape[1]}")
        return observations[:, : self.n_encoder_frames]

    def _check_window(self, observations: th.Tensor, actions: th.Tensor) -> None:
        if observations.dim() != 3 or actions.dim() != 3 or observations.shape[1] != actions.shape[1] + 1:
            raise ValueError(
                f"windows must be observations (B, T + 1, {self.obs_dim}) and actions (B, T, {self.act_dim}); "
                f"got {tuple(observations.shape)} and {tuple(actions.shape)}"
            )
        if observations.shape[-1] != self.obs_dim or actions.shape[-1] != self.act_dim:
            raise ValueError(
                f"{self.name} was built for obs_dim {self.obs_dim} and act_dim {self.act_dim}, got windows of "
                f"{observations.shape[-1]} and {actions.shape[-1]}"
            )
        if not (th.isfinite(observations).all() and th.isfinite(actions).all()):
            raise ValueError("the batch contains NaN or inf; check the data source (replay buffer, dataset)")

    def _record_config(self, **hyperparameters: Any) -> None:
        """Record the keywords that rebuild this model, as the constructor took them, for :attr:`config`.

        Sequences are kept as lists and mappings as dicts, so a config comes back equal from JSON, YAML and
        ``torch.load(weights_only=True)``; keywords that cannot be saved (callables) are left out by the caller.
        """
        self._config = {key: _plain(value) for key, value in hyperparameters.items()}

    @property
    def config(self) -> dict[str, Any]:
        """Everything :func:`sb3_achgn.world_models.make_world_model` needs to rebuild this model."""
        return {
            "name": self.name,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "dt": self.dt,
            "system": self.physics_spec.name if self.physics_spec is not None else None,
            "kwargs": dict(self._config),
        }


def _plain(value: Any) -> Any:
    """``value`` with tuples as lists and mappings as dicts, recursively: what every serializer gives back."""
    if isinstance(value, list | tuple):
        return [_plain(item) for item in value]
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    return value

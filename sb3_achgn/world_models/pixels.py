"""World models of rendered frames: AC-HGN, HGN and a DNN baseline with one convolutional encoder and decoder.

The paper's case for AC-HGN over a Lagrangian network is that it needs no domain knowledge and no particular input
modality; HGN (Toth et al., ICLR 2020) learns its Hamiltonian from pixels. These models honour the
:class:`~sb3_achgn.world_models.WorldModel` contract with *flattened frames* as observations: an observation is one
RGB frame of ``frame_size x frame_size`` pixels in [0, 1], row-major (height, width, channel) and flattened, so
``obs_dim = frame_size ** 2 * 3`` (:func:`frames_to_observations` turns the uint8 frames of a dataset into them).
One frame shows where the links are, not how fast they move, so the encoder sees ``n_encoder_frames`` (k, 3 by
default) stacked frames, and windows are read as in HGN:

- ``rollout(observations (B, >= k, obs_dim), actions (B, T, act_dim)) -> (B, T + 1, obs_dim)``, aligned with a
  window of T steps: entries 0..k-2 are the seed frames as given, entry k-1 the decoded latent state of the seed,
  entries k..T predicted open loop from the actions k-1..T-1 (the first k-1 actions happened within the seed).
- ``loss_tensors`` on windows ``(B, T + 1, obs_dim)`` (T >= k): the same unroll from the first k frames.

The encoder is HGN's by default, one network over the k frames stacked as channels (``encoder="stacked"``);
``encoder="per_frame"`` encodes each frame alone to its positions and reads the momenta from their motion.

Decoding is absolute: the delta decoding of the state models (x_0 + d(s_t) - d(s_0)) would superimpose two
pictures of the chain. The registered names (:data:`PIXEL_WORLD_MODELS`):

=====================  ========================================================================================
``pixel_achgn``        s = (q, p) in R^{2n}; q' = q + dt dH/dp, p' = p - dt dH/dq + A(s, a) - A(s, 0); frames
                       decoded from q alone (HGN's decoder), so p must carry the velocity
``pixel_achgn_mech``   the same with a mechanical H = |A(q) p|^2 / 2 + V(q) (``hamiltonian_form="mechanical"``)
``pixel_hgn``          the same as ``pixel_achgn`` without the action force (no input for the agent's push)
``pixel_dnn``          the same encoder and decoder, latent step s' = s + MLP(s, a), frames decoded from all of s
=====================  ========================================================================================

All four are variational auto-encoders trained with GECO (:class:`~sb3_achgn.world_models.GECO`): minimise the KL
of the encoder subject to the per-pixel mean squared error of the unrolled frames staying below ``k_reconstruction``
(as a relative constraint, ``mse / k_reconstruction - 1``, so that the multiplier moves at the pace GECO intends).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from torch import nn

from sb3_achgn.data.dataset import Windows
from sb3_achgn.envs.systems import PhysicsSpec, get_physics_spec
from sb3_achgn.world_models.base import WorldModel
from sb3_achgn.world_models.convolutions import CHANNELS, ConvDecoder, ConvEncoder, conv_widths
from sb3_achgn.world_models.geco import GECO
from sb3_achgn.world_models.hamiltonian import HamiltonianMLP, MechanicalHamiltonian
from sb3_achgn.world_models.integrators import INTEGRATORS
from sb3_achgn.world_models.networks import mlp, zero_force
from sb3_achgn.world_models.registry import UnknownWorldModelError

DYNAMICS = ("hamiltonian", "mlp")
HAMILTONIAN_FORMS = ("mlp", "mechanical")
ENCODERS = ("stacked", "per_frame")


def frames_to_observations(frames: np.ndarray | th.Tensor) -> np.ndarray | th.Tensor:
    """uint8 frames ``(..., S, S, 3)`` -> float32 observations ``(..., S * S * 3)`` in [0, 1]."""
    if frames.shape[-1] != CHANNELS or frames.shape[-2] != frames.shape[-3]:
        raise ValueError(f"frames must be square RGB (..., S, S, 3), got shape {tuple(frames.shape)}")
    flat = frames.reshape(*frames.shape[:-3], -1)
    if isinstance(flat, th.Tensor):
        return flat.float() / 255.0
    return flat.astype(np.float32) / np.float32(255.0)


def pixel_windows(windows: Windows) -> Windows:
    """The same windows with the flattened frames in [0, 1] as observations: what the pixel models train on."""
    if windows.frames is None:
        raise ValueError(
            "these windows carry no frames: generate the dataset with generate_trajectories(..., render=SIZE)"
        )
    return Windows(frames_to_observations(windows.frames), windows.actions, windows.rewards, windows.frames)


def observations_to_frames(observations: np.ndarray, frame_size: int) -> np.ndarray:
    """Observations ``(..., S * S * 3)`` -> uint8 frames ``(..., S, S, 3)`` (clipped to [0, 1] first)."""
    frames = np.clip(np.asarray(observations), 0.0, 1.0).reshape(*observations.shape[:-1], frame_size, frame_size, 3)
    return np.round(frames * 255.0).astype(np.uint8)


def stacks_to_frames(stacks: th.Tensor) -> th.Tensor:
    """Frame stacks as SB3 stores them, ``(..., 3k, S, S)`` in 0..255 channels first (oldest frame first), ->
    the pixel models' frames ``(..., k, S * S * 3)`` in [0, 1]."""
    *batch, channels, size, _ = stacks.shape
    # (..., 3k, S, S) -> (..., k, 3, S, S) -> (..., k, S, S, 3) -> (..., k, S * S * 3)
    frames = stacks.reshape(*batch, channels // CHANNELS, CHANNELS, size, size).movedim(-3, -1)
    return frames.flatten(-3).float() / 255.0


def frames_to_stack_channels(frames: th.Tensor, frame_size: int) -> th.Tensor:
    """Observations ``(..., S * S * 3)`` in [0, 1] -> one frame of a stack ``(..., 3, S, S)`` in 0..255, rounded as
    the uint8 frames of the environment are (the inverse of :func:`stacks_to_frames` for one frame)."""
    images = frames.clamp(0.0, 1.0).unflatten(-1, (frame_size, frame_size, CHANNELS)).movedim(-1, -3)
    return (images * 255.0).round()


def stack_windows(windows: Windows, n_frames: int) -> Windows:
    """Windows of frame stacks ``(W, T + 1, 3k, S, S)`` (cut from a replay buffer) -> the pixel models' windows.

    A stack at t holds the frames t - k + 1 .. t, so the k frames of the first stack and the newest frame of each
    later one are the window's frames ``(W, k + T, S * S * 3)``. The k - 1 actions within the seed are not in the
    window; the models do not read them (``rollout`` and ``loss`` start acting at entry k - 1), so they are zeros,
    and so are the seed's rewards.
    """
    stacks = th.as_tensor(windows.observations)
    if stacks.ndim != 5 or stacks.shape[2] != n_frames * CHANNELS:
        raise ValueError(
            f"expected windows of {n_frames}-frame stacks (W, T + 1, {3 * n_frames}, S, S), got {tuple(stacks.shape)}"
        )
    first = stacks_to_frames(stacks[:, 0])  # (W, k, S * S * 3)
    newest = stacks_to_frames(stacks[:, 1:, -CHANNELS:])[:, :, 0]  # (W, T, S * S * 3)
    observations = th.cat([first, newest], 1).numpy()
    seed_actions = np.zeros((len(windows), n_frames - 1, windows.actions.shape[-1]), dtype=windows.actions.dtype)
    seed_rewards = np.zeros((len(windows), n_frames - 1), dtype=windows.rewards.dtype)
    actions = np.concatenate([seed_actions, windows.actions], 1)
    return Windows(observations, actions, np.concatenate([seed_rewards, windows.rewards], 1))


class PixelWorldModel(WorldModel):
    """A world model of rendered frames (see the module docstring for the three configurations and the shapes).

    :param obs_dim: ignored, since the observations are frames: ``obs_dim`` is ``frame_size ** 2 * 3``. It is in
        the signature so that the model is built like every other (``make_pixel_world_model(name, system=...)``).
    :param act_dim: action size.
    :param dt: environment time step in seconds.
    :param physics_spec: the system's spec (recorded in the config), or None.
    :param frame_size: S, the frames' width and height in pixels (a power of two: 32 or 64).
    :param n_encoder_frames: stacked frames the encoder sees (k >= 2 shows velocities).
    :param latent_dim: n; the latent state has 2n numbers for every model.
    :param dynamics: ``"hamiltonian"`` (AC-HGN, HGN) or ``"mlp"`` (the DNN baseline).
    :param action_mode: ``"embedding"`` (AC-HGN's zero-force action force on the momenta) or ``"none"`` (HGN);
        the MLP dynamics always see the action.
    :param conv_width: channels of the first convolution (doubled once, as the frames shrink).
    :param hidden_size: width of the encoder's and decoder's fully connected layer.
    :param hamiltonian_sizes: hidden widths of H (and of the DNN's latent MLP).
    :param hamiltonian_form: ``"mlp"`` (any scalar network H(q, p), HGN's) or ``"mechanical"``
        (:class:`~sb3_achgn.world_models.hamiltonian.MechanicalHamiltonian`: a kinetic energy quadratic in p plus a
        potential of q, with its gradient from autograd). The latent q of the per-frame encoder is a configuration
        read off one frame, so the mechanical form applies to it as to a state's coordinates. The time reversal of
        the state models does not: which pixels would be negated?
    :param time_scale: the latent clock runs ``time_scale`` times faster than the environment's.
    :param integrator: ``"euler"`` (the paper's) or ``"leapfrog"``.
    :param encoder: ``"stacked"`` (HGN's: one convolutional network over the k frames stacked as channels, to the
        latent state) or ``"per_frame"`` (one convolutional network over each frame alone, to its positions q_i;
        the momenta from q_{k-1} and the finite differences (q_i - q_{i-1}) / dt, through an MLP). With
        ``"per_frame"`` and Hamiltonian dynamics, whose frames are drawn from q alone, each seed frame is also
        reconstructed from its own q_i in the loss, so the positions are fitted on every frame and the motion
        between them is what the momenta read.
    :param k_reconstruction: GECO's threshold on the per-pixel mean squared error of the unrolled frames (the
        constraint is ``mse / k_reconstruction - 1 <= 0``).
    :param geco_kwargs: keyword arguments of :class:`GECO`.
    """

    name = "pixel_achgn"
    default_learning_rate = 1e-3

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        dt: float,
        physics_spec: PhysicsSpec | None = None,
        frame_size: int = 64,
        n_encoder_frames: int = 3,
        latent_dim: int = 4,
        dynamics: str = "hamiltonian",
        action_mode: str = "embedding",
        conv_width: int = 32,
        hidden_size: int = 256,
        hamiltonian_sizes: tuple[int, ...] = (128, 128),
        hamiltonian_form: str = "mlp",
        time_scale: float = 1.0,
        integrator: str = "euler",
        encoder: str = "stacked",
        k_reconstruction: float = 2e-4,
        geco_kwargs: dict[str, float] | None = None,
    ) -> None:
        del obs_dim  # the frames decide it
        if dynamics not in DYNAMICS:
            raise ValueError(f"dynamics must be one of {', '.join(DYNAMICS)}, got {dynamics!r}")
        if action_mode not in ("embedding", "none"):
            raise ValueError(f"action_mode must be 'embedding' or 'none', got {action_mode!r}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"Unknown integrator {integrator!r}; valid: {', '.join(INTEGRATORS)}")
        if hamiltonian_form not in HAMILTONIAN_FORMS:
            valid = ", ".join(HAMILTONIAN_FORMS)
            raise ValueError(f"hamiltonian_form must be one of {valid}, got {hamiltonian_form!r}")
        if hamiltonian_form == "mechanical" and dynamics != "hamiltonian":
            raise ValueError("hamiltonian_form='mechanical' shapes H: it needs dynamics='hamiltonian'")
        if n_encoder_frames < 1:
            raise ValueError(f"n_encoder_frames must be at least 1, got {n_encoder_frames}")
        if encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {', '.join(ENCODERS)}, got {encoder!r}")
        if encoder == "per_frame" and n_encoder_frames < 2:
            raise ValueError("encoder='per_frame' reads the motion between frames: pass n_encoder_frames >= 2")
        conv_widths(frame_size, conv_width)  # checks frame_size
        super().__init__(frame_size**2 * CHANNELS, act_dim, dt, physics_spec, n_encoder_frames)
        self._record_config(
            frame_size=frame_size, n_encoder_frames=n_encoder_frames, latent_dim=latent_dim, dynamics=dynamics,
            action_mode=action_mode, conv_width=conv_width, hidden_size=hidden_size,
            hamiltonian_sizes=hamiltonian_sizes, hamiltonian_form=hamiltonian_form, time_scale=time_scale,
            integrator=integrator, encoder=encoder, k_reconstruction=k_reconstruction, geco_kwargs=geco_kwargs,
        )  # fmt: skip
        self.frame_size, self.latent_dim, self.dynamics = frame_size, latent_dim, dynamics
        self.action_mode, self.time_scale, self.integrator = action_mode, time_scale, integrator
        self.k_reconstruction = k_reconstruction
        n = latent_dim
        self.momentum_encoder: nn.Sequential | None = None
        if encoder == "stacked":
            self.encoder = ConvEncoder(frame_size, n_encoder_frames, 2 * (2 * n), conv_width, hidden_size)
        else:  # positions (mean, log-variance) from each frame; momenta from the positions and their differences
            self.encoder = ConvEncoder(frame_size, 1, 2 * n, conv_width, hidden_size)
            self.momentum_encoder = mlp(n_encoder_frames * n, 2 * n, (hidden_size,), "silu")
        decoded_from = n if dynamics == "hamiltonian" else 2 * n
        self.decoder = ConvDecoder(frame_size, decoded_from, conv_width, hidden_size)
        sizes = tuple(hamiltonian_sizes)
        self.hamiltonian_net: HamiltonianMLP | MechanicalHamiltonian | None = None
        self.action_net: nn.Sequential | None = None
        self.latent_net: nn.Sequential | None = None
        if dynamics == "hamiltonian":
            if hamiltonian_form == "mechanical":
                self.hamiltonian_net = MechanicalHamiltonian(n, 0, sizes, "softplus")
            else:
                self.hamiltonian_net = HamiltonianMLP(2 * n, sizes, "softplus")
            if action_mode == "embedding":
                self.action_net = mlp(2 * n + act_dim, n, sizes, "silu")
        else:
            self.latent_net = mlp(2 * n + act_dim, 2 * n, sizes, "silu")
        self.geco = GECO(("reconstruction",), **(geco_kwargs or {}))

    # -- normalization: the frames are already in [0, 1] -----------------------------------------------------------
    @th.no_grad()
    def set_normalization(self, observations: th.Tensor, actions: th.Tensor, min_std: float = 1e-3) -> None:
        """Action statistics from ``actions (N, act_dim)``; the frames keep mean 0 and scale 1 (they lie in [0, 1])."""
        observations = th.as_tensor(observations)
        actions = th.as_tensor(actions, dtype=self.act_mean.dtype).reshape(-1, self.act_dim)
        if not (th.isfinite(observations).all() and th.isfinite(actions).all()):
            raise ValueError("normalization data contain NaN or inf")
        self.act_mean.copy_(actions.mean(0))
        self.act_std.copy_(actions.std(0).clamp_min(min_std))

    # -- pieces --------------------------------------------------------------------------------------------------
    def _encoder_stats(self, frames: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """Mean and log-variance of q(s | k frames) ``(B, 2n)`` each; with ``encoder="per_frame"`` also the mean
        positions of every seed frame ``(B, k, n)`` (None with the stacked encoder)."""
        if self.momentum_encoder is None:
            mean, log_var = self.encoder(frames).chunk(2, -1)
            return mean, log_var.clamp(-10.0, 5.0), None
        batch, k = frames.shape[0], self.n_encoder_frames
        # (B, k, obs_dim) -> (B * k, 1, obs_dim) -> (B * k, 2n) -> (B, k, n) twice
        q_mean, q_log_var = self.encoder(frames.reshape(batch * k, 1, -1)).unflatten(0, (batch, k)).chunk(2, -1)
        rates = (q_mean[:, 1:] - q_mean[:, :-1]) / (self.dt * self.time_scale)  # (B, k - 1, n)
        p_mean, p_log_var = self.momentum_encoder(th.cat([q_mean[:, -1], rates.flatten(1)], -1)).chunk(2, -1)
        mean = th.cat([q_mean[:, -1], p_mean], -1)
        log_var = th.cat([q_log_var[:, -1], p_log_var], -1)
        return mean, log_var.clamp(-10.0, 5.0), q_mean

    def hamiltonian(self, latent: th.Tensor) -> th.Tensor:
        """The learned H ``(B,)`` at latent states ``(B, 2n)`` (Hamiltonian dynamics only)."""
        if self.hamiltonian_net is None:
            raise AttributeError("pixel_dnn has no Hamiltonian; its latent step is an MLP")
        return self.hamiltonian_net(latent)

    def force(self, latent: th.Tensor, action: th.Tensor) -> th.Tensor | None:
        """AC-HGN's push on the momenta, A(s, a) - A(s, 0) ``(B, n)``, zero at zero action; None without one."""
        if self.action_net is None:
            return None
        pushed = th.cat([latent, self.normalize_act(action)], -1)
        at_zero = th.cat([latent, self.normalize_act(th.zeros_like(action))], -1)
        return zero_force(self.action_net, pushed, at_zero)

    # -- the contract --------------------------------------------------------------------------------------------
    def encode(self, observations: th.Tensor) -> th.Tensor:
        """The mean of q(s | k frames) ``(B, 2n)``: the latent state at the k-th frame."""
        return self._encoder_stats(self._frames(observations))[0]

    def step(self, latent: th.Tensor, action: th.Tensor) -> th.Tensor:
        if self.latent_net is not None:
            return latent + self.latent_net(th.cat([latent, self.normalize_act(action)], -1))
        q, p = latent.split(self.latent_dim, -1)
        hamiltonian = self.hamiltonian_net

        def gradient(q: th.Tensor, p: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
            grad = hamiltonian.gradient(th.cat([q, p], -1))
            return grad[..., : self.latent_dim], grad[..., self.latent_dim :]

        q_next, p_next = INTEGRATORS[self.integrator](
            gradient, q, p, self.dt * self.time_scale, self.force(latent, action)
        )
        return th.cat([q_next, p_next], -1)

    def decode(self, latent: th.Tensor) -> th.Tensor:
        """``(B, 2n) -> (B, S * S * 3)`` in [0, 1]; the Hamiltonian models draw the frame from the positions q alone."""
        return self._decode_unclipped(latent).clamp(0.0, 1.0)

    def _decode_unclipped(self, latent: th.Tensor) -> th.Tensor:
        """What training fits: clipping would stop the gradient of every pixel predicted outside [0, 1]."""
        return self.decoder(latent[..., : self.latent_dim] if self.dynamics == "hamiltonian" else latent)

    def _unroll(self, latent: th.Tensor, actions: th.Tensor, clip: bool = True) -> th.Tensor:
        """Decoded frames ``(B, T + 1, obs_dim)`` of the latent state and T steps under ``actions (B, T, act_dim)``."""
        states = [latent]
        for t in range(actions.shape[1]):
            states.append(self.step(states[-1], actions[:, t]))
        # T + 1 states (B, 2n) -> (B * (T + 1), 2n) -> one decoder pass -> (B, T + 1, obs_dim)
        stacked = th.stack(states, 1).flatten(0, 1)
        decoded = self.decode(stacked) if clip else self._decode_unclipped(stacked)
        return decoded.unflatten(0, (latent.shape[0], actions.shape[1] + 1))

    def rollout(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        k = self.n_encoder_frames
        if actions.shape[1] < k - 1:
            raise ValueError(f"{self.name} seeds on {k} frames: pass at least {k - 1} actions (those within the seed)")
        frames = self._frames(observations)
        predicted = self._unroll(self.encode(frames), actions[:, k - 1 :])
        return th.cat([frames[:, : k - 1].to(predicted.dtype), predicted], 1)

    def loss_tensors(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        k = self.n_encoder_frames
        mean, log_var, seed_positions = self._encoder_stats(observations[:, :k])
        latent = mean + th.randn_like(mean) * (0.5 * log_var).exp() if self.training else mean
        decoded = self._unroll(latent, actions[:, k - 1 :], clip=False)
        if seed_positions is not None and self.dynamics == "hamiltonian":
            # the seed frames drawn from their own positions (B, k - 1, obs_dim), before the unrolled ones
            seeds = self.decoder(seed_positions[:, :-1].flatten(0, 1)).unflatten(0, (latent.shape[0], k - 1))
            decoded = th.cat([seeds, decoded], 1)
            error = decoded - observations
        else:
            error = decoded - observations[:, k - 1 :]
        mse = (error**2).mean()
        kl = 0.5 * (mean**2 + log_var.exp() - 1.0 - log_var).sum(-1).mean()
        # Relative to the threshold: a frame's error is a small number (the links cover a few percent of it), and
        # GECO's multiplier moves by exp(nu * C) a step, so C = mse - k would leave it, and the KL, where they start.
        loss, metrics = self.geco(kl, {"reconstruction": mse / self.k_reconstruction - 1.0})
        metrics.update({"loss": loss.detach(), "kl": kl.detach(), "pixel_mse": mse.detach()})
        return loss, metrics

    def _check_window(self, observations: th.Tensor, actions: th.Tensor) -> None:
        super()._check_window(observations, actions)
        if actions.shape[1] < self.n_encoder_frames:
            raise ValueError(
                f"{self.name} seeds on {self.n_encoder_frames} frames and predicts from there: windows need at "
                f"least {self.n_encoder_frames} steps, got {actions.shape[1]}"
            )


PIXEL_WORLD_MODELS: dict[str, dict[str, Any]] = {
    "pixel_achgn": {"dynamics": "hamiltonian", "action_mode": "embedding"},
    "pixel_achgn_mech": {"dynamics": "hamiltonian", "action_mode": "embedding", "hamiltonian_form": "mechanical"},
    "pixel_hgn": {"dynamics": "hamiltonian", "action_mode": "none"},
    "pixel_dnn": {"dynamics": "mlp"},
}
"""name -> the preset keywords of :class:`PixelWorldModel`."""


def make_pixel_world_model(
    name: str,
    *,
    system: str | PhysicsSpec | None = None,
    act_dim: int | None = None,
    dt: float | None = None,
    **kwargs: Any,
) -> PixelWorldModel:
    """Build the pixel model ``name`` for one of the seven systems (``system=``) or given ``act_dim`` and ``dt``.

    :param kwargs: :class:`PixelWorldModel`'s keywords (``frame_size=32``, ...) on top of the name's preset.
    """
    if name not in PIXEL_WORLD_MODELS:
        raise UnknownWorldModelError(
            f"Unknown pixel world model {name!r}. Valid names: {', '.join(PIXEL_WORLD_MODELS)}."
        )
    spec: PhysicsSpec | None = None
    if system is not None:
        spec = system if isinstance(system, PhysicsSpec) else get_physics_spec(system)
        act_dim, dt = spec.act_dim, spec.dt
    if act_dim is None or dt is None:
        raise ValueError("make_pixel_world_model needs system=, or both act_dim= and dt=")
    kwargs.pop("obs_dim", None)  # a saved config records it; the frame size decides it
    model = PixelWorldModel(0, act_dim, dt, physics_spec=spec, **{**PIXEL_WORLD_MODELS[name], **kwargs})
    model.name = name
    return model

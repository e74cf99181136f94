"""A bootstrapped ensemble of world models run as one vectorised model, with elites and disagreement (MBPO).

The method of MBPO (Janner et al., 2019, "When to Trust Your Model", Sec. 5 and App. C) and PETS (Chua et al.,
2018), as mbrl-lib's ``GaussianMLP(ensemble_size=7)`` with ``num_elites=5`` implements it: E members of one
architecture, each from its own initialisation and trained on its own bootstrap of the data; the E_elite members
with the lowest held-out error predict; a Dyna branches from a random elite per row. Deviations: the members are
any registered world model (deterministic predictions, each model's own objective) rather than Gaussian MLPs, and the
spread of the elites' predictions (:meth:`WorldModelEnsemble.disagreement`) stands for their predicted variance.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from torch import nn
from torch.func import functional_call, stack_module_state, vmap

from sb3_achgn.data.dataset import Windows
from sb3_achgn.envs.systems import PhysicsSpec
from sb3_achgn.world_models.base import WorldModel
from sb3_achgn.world_models.registry import make_world_model

NORMALIZATION_BUFFERS = ("obs_mean", "obs_std", "act_mean", "act_std")
"""The statistics that all members share: the ensemble's own buffers, passed to every member."""


class _MethodCall(nn.Module):
    """``forward(method, *args)`` is ``model.<method>(*args)``, so that ``functional_call`` runs any method."""

    def __init__(self, model: WorldModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, method: str, *args: th.Tensor) -> Any:
        return getattr(self.model, method)(*args)


class WorldModelEnsemble(WorldModel):
    """E members of one registered world model, run at once with ``torch.func.vmap`` (MBPO's ensemble).

    Every member's parameters and buffers are stacked along a leading member dimension (``stack_module_state``)
    and live in :attr:`members`, a copy of one member whose tensors are all ``(E, ...)``: real parameters and
    buffers of this module, so one optimizer, ``state_dict``, ``.to(device)`` and :class:`WorldModelTrainer`
    serve the ensemble as they serve one model. A method of the members runs as ``vmap`` of ``functional_call``
    of one template member (on the meta device, holding no data) over the stacked tensors, with
    ``randomness="different"`` so each member draws its own encoder noise; GECO's in-place buffer updates write
    into the stacked buffers. The normalization statistics are one set, the ensemble's, passed to every member.

    Contract shapes: the latent is ``(B, E * d)``, the members' latents side by side; ``decode`` and ``rollout``
    are the elites' mean (linear, so the base ``decoding_offset`` of the mean is the mean of the members' offsets).
    :meth:`predict_members`, :meth:`decode_members` and :meth:`member_decoding_offset` give every member's own,
    :meth:`random_elite` picks one elite per row (MBPO's branching) and :meth:`disagreement` their spread. A Dyna's
    imagined step, with each member's delta decoding kept to its own branch::

        latent = ensemble.encode(obs[:, None])                    # (B, E * d)
        offsets = ensemble.member_decoding_offset(obs, latent)    # (E, B, obs_dim)
        latent = ensemble.step(latent, action)
        predictions = ensemble.decode_members(latent, offsets)    # (E, B, obs_dim)
        next_obs, spread = ensemble.random_elite(predictions), ensemble.disagreement(predictions)  # (B, obs_dim), (B,)

    Training: ``loss_tensors`` takes windows ``(B, T + 1, obs_dim)`` (every member the same) or ``(E, B, T + 1,
    obs_dim)`` (member e its own batch) and returns the sum of the members' losses, so each member's gradient is
    its own loss's, and the mean of their metrics. The bootstrap (Efron's; MBPO's) is drawn over the training
    windows by :meth:`bootstrap` and batches from it by :meth:`batch_indices`: the trainer's ``fit`` and ``refit``
    draw one per call and hand the members ``(E, B)`` batches. A Dyna that calls ``train_step`` itself passes
    ``(E, B, ...)`` batches for bootstrapped members. Elites are chosen on held-out windows by
    :meth:`select_elites` (the trainer does it at each validation); before that they are members 0..E_elite-1.

    :param member: the registry name of the members (see :data:`~sb3_achgn.world_models.WORLD_MODELS`).
    :param ensemble_size: E, the number of members (MBPO: 7).
    :param n_elites: members that predict (MBPO: 5).
    :param bootstrap: each member trains on its own bootstrap of the windows (True) or on independent batches of
        all of them (False, as deep ensembles do: Lakshminarayanan et al., 2017).
    :param seed: member i is initialised under ``torch.manual_seed(seed + i)`` (the global generator is left as
        it was); None: the members are drawn one after the other from the global generator.
    :param system: one of the seven systems, as for :func:`make_world_model`.
    :param env: a Gymnasium env, as for :func:`make_world_model`.
    :param obs_dim: observation size, with ``act_dim`` and ``dt`` where there is no system or env.
    :param act_dim: action size.
    :param dt: environment time step in seconds.
    :param member_kwargs: the members' hyperparameters, on top of the name's preset.
    """

    name = "ensemble"

    def __init__(
        self,
        member: str,
        ensemble_size: int = 7,
        n_elites: int = 5,
        *,
        bootstrap: bool = True,
        seed: int | None = None,
        system: str | PhysicsSpec | None = None,
        env: gym.Env | None = None,
        obs_dim: int | None = None,
        act_dim: int | None = None,
        dt: float | None = None,
        **member_kwargs: Any,
    ) -> None:
        if ensemble_size < 1 or not 1 <= n_elites <= ensemble_size:
            raise ValueError(f"need 1 <= n_elites <= ensemble_size, got {n_elites} elites of {ensemble_size}")
        where = {"system": system, "env": env, "obs_dim": obs_dim, "act_dim": act_dim, "dt": dt}
        members = []
        with th.random.fork_rng(devices=[], enabled=seed is not None):
            for index in range(ensemble_size):
                if seed is not None:
                    th.manual_seed(seed + index)
                members.append(make_world_model(member, **where, **member_kwargs))
        first = members[0]
        super().__init__(first.obs_dim, first.act_dim, first.dt, first.physics_spec, first.n_encoder_frames)
        self.member_name, self.ensemble_size, self.n_elites = member, ensemble_size, n_elites
        self.use_bootstrap = bootstrap
        self.decoding = first.decoding
        self.default_learning_rate = first.default_learning_rate
        self._record_config(
            member=member,
            ensemble_size=ensemble_size,
            n_elites=n_elites,
            bootstrap=bootstrap,
            seed=seed,
            member_kwargs=first.config["kwargs"],
        )
        parameters, buffers = stack_module_state(members)
        self.members = copy.deepcopy(first)
        for name, value in parameters.items():
            module, leaf = self._owner(name)
            module._parameters[leaf] = nn.Parameter(value)
        for name, value in buffers.items():
            module, leaf = self._owner(name)
            module._buffers[leaf] = value  # a non-persistent buffer stays non-persistent
        for name in NORMALIZATION_BUFFERS:
            del self.members._buffers[name]
        # Outside the module tree: no tensors of its own, so `.to`, `state_dict` and `parameters` never see it.
        self.__dict__["_template"] = _MethodCall(copy.deepcopy(first).to("meta"))
        self.register_buffer("elite_indices", th.arange(n_elites))
        self.bootstrap_indices: np.ndarray | None = None
        """Each member's training windows ``(E, n_windows)`` from the last :meth:`bootstrap`; not saved."""

    def _owner(self, name: str) -> tuple[nn.Module, str]:
        prefix, _, leaf = name.rpartition(".")
        return self.members.get_submodule(prefix), leaf

    # -- every member at once ------------------------------------------------------------------------------------
    def _vmap(self, method: str, *args: th.Tensor, in_dims: tuple[int | None, ...]) -> Any:
        """``member.<method>(*args)`` of every member, outputs ``(E, ...)``; ``in_dims`` 0 marks per-member args."""
        template = self._template
        template.train(self.training)
        shared = {f"model.{name}": getattr(self, name) for name in NORMALIZATION_BUFFERS}
        parameters = {f"model.{name}": value for name, value in self.members.named_parameters()}
        buffers = {f"model.{name}": value for name, value in self.members.named_buffers()}

        def one_member(parameters: dict[str, th.Tensor], buffers: dict[str, th.Tensor], *member_args: Any) -> Any:
            return functional_call(template, (parameters, buffers, shared), (method, *member_args), strict=True)

        return vmap(one_member, in_dims=(0, 0, *in_dims), randomness="different")(parameters, buffers, *args)

    def _split(self, latent: th.Tensor) -> th.Tensor:
        # (B, E * d) -> (B, E, d) -> (E, B, d)
        return latent.unflatten(-1, (self.ensemble_size, -1)).transpose(0, 1)

    @staticmethod
    def _join(latents: th.Tensor) -> th.Tensor:
        # (E, B, d) -> (B, E, d) -> (B, E * d)
        return latents.transpose(0, 1).flatten(1)

    # -- the contract --------------------------------------------------------------------------------------------
    def encode(self, observations: th.Tensor) -> th.Tensor:
        return self._join(self._vmap("encode", observations, in_dims=(None,)))

    def step(self, latent: th.Tensor, action: th.Tensor) -> th.Tensor:
        return self._join(self._vmap("step", self._split(latent), action, in_dims=(0, None)))

    def decode(self, latent: th.Tensor) -> th.Tensor:
        """The elites' mean ``(B, obs_dim)``."""
        return self.decode_members(latent)[self.elite_indices].mean(0)

    def rollout(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The elites' mean open-loop prediction ``(B, T + 1, obs_dim)``."""
        return self.predict_members(observations, actions)[self.elite_indices].mean(0)

    def loss_tensors(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """Sum of the members' losses on ``(B, T + 1, obs_dim)`` or per-member ``(E, B, T + 1, obs_dim)`` windows."""
        per_member = 0 if observations.dim() == 4 else None  # a branch on the shape, not on a value
        losses, metrics = self._vmap("loss_tensors", observations, actions, in_dims=(per_member, per_member))
        # (E,) -> scalars: the sum's gradient for each member is its own loss's, whatever E
        return losses.sum(), {key: value.mean() for key, value in metrics.items()}

    def loss(self, observations: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, dict[str, float]]:
        if observations.dim() == 4 or actions.dim() == 4:
            if observations.dim() != actions.dim() or {observations.shape[0], actions.shape[0]} != {self.ensemble_size}:
                raise ValueError(
                    f"per-member windows must be observations (E, B, T + 1, {self.obs_dim}) and actions "
                    f"(E, B, T, {self.act_dim}) with E = {self.ensemble_size}; got {tuple(observations.shape)} "
                    f"and {tuple(actions.shape)}"
                )
            # (E, B, ...) -> (E * B, ...) for the checks
            self._check_window(observations.flatten(0, 1), actions.flatten(0, 1))
        else:
            self._check_window(observations, actions)
        loss, metrics = self.loss_tensors(observations, actions)
        return loss, {key: float(value) for key, value in metrics.items()}

    # -- per member ----------------------------------------------------------------------------------------------
    def predict_members(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Every member's open-loop prediction ``(E, B, T + 1, obs_dim)``."""
        return self._vmap("rollout", observations, actions, in_dims=(None, None))

    def decode_members(self, latent: th.Tensor, offsets: th.Tensor | None = None) -> th.Tensor:
        """Every member's decoded observation ``(E, B, obs_dim)``, plus its own ``offsets`` (E, B, obs_dim) if given."""
        decoded = self._vmap("decode", self._split(latent), in_dims=(0,))
        return decoded if offsets is None else decoded + offsets

    def member_decoding_offset(self, observation: th.Tensor, latent: th.Tensor) -> th.Tensor:
        """Each member's :meth:`~WorldModel.decoding_offset` ``(E, B, obs_dim)`` for a branch at ``observation``."""
        return self._vmap("decoding_offset", observation, self._split(latent), in_dims=(None, 0))

    def random_elite(self, predictions: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
        """One random elite's prediction per row, ``(E, B, obs_dim) -> (B, obs_dim)`` (MBPO's model rollouts)."""
        batch = predictions.shape[1]
        # Drawn on the CPU, so that a CPU generator serves a model on any device.
        choice = th.randint(self.n_elites, (batch,), generator=generator).to(predictions.device)
        return predictions[self.elite_indices[choice], th.arange(batch, device=predictions.device)]

    def disagreement(self, predictions: th.Tensor) -> th.Tensor:
        """The elites' spread per row, ``(E, B, obs_dim) -> (B,)``: the largest distance of an elite's prediction
        to the elites' mean, in normalized units (each dimension divided by its standard deviation).

        MOPO's penalty (Yu et al., 2020) is the largest predicted standard deviation of a member; deterministic
        members predict none, and the distance to the mean is the spread that stands for it (Lu et al., 2022,
        "Revisiting Design Choices in Offline Model-Based RL", compare such measures)."""
        elites = predictions[self.elite_indices]
        # (n_elites, B, obs_dim) -> distances (n_elites, B) -> (B,)
        return ((elites - elites.mean(0)) / self.obs_std).norm(dim=-1).amax(0)

    def member_state_dict(self, index: int) -> dict[str, th.Tensor]:
        """Member ``index``'s ``state_dict``, with the shared normalization: what a standalone member loads."""
        persistent = set(self._template.model.state_dict())
        state = {name: value[index] for name, value in self.members.state_dict().items()}
        state.update({name: getattr(self, name) for name in NORMALIZATION_BUFFERS})
        return {name: value.detach().clone() for name, value in state.items() if name in persistent}

    def member(self, index: int) -> WorldModel:
        """A standalone copy of member ``index`` (its weights and buffers, the shared normalization)."""
        model = copy.deepcopy(self._template.model).to_empty(device=self.obs_mean.device).to(self.obs_mean.dtype)
        tensors = [*self.members.named_parameters(), *self.members.named_buffers()]
        sources = {name: value[index] for name, value in tensors}
        sources.update({name: getattr(self, name) for name in NORMALIZATION_BUFFERS})
        with th.no_grad():
            for name, tensor in [*model.named_parameters(), *model.named_buffers()]:
                tensor.copy_(sources[name])
        return model.train(self.training)

    def clip_grad_norm_(self, max_norm: float) -> th.Tensor:
        """Clip each member's gradient to ``max_norm`` on its own, as ``clip_grad_norm_`` clips one model's; the
        members' norms ``(E,)`` before clipping."""
        gradients = [p.grad for p in self.members.parameters() if p.grad is not None]
        if not gradients:
            return self.obs_mean.new_zeros(self.ensemble_size)
        # each (E, ...) -> (E, n) -> squared norms (E,), summed over the tensors
        norms = th.stack([g.reshape(self.ensemble_size, -1).square().sum(1) for g in gradients]).sum(0).sqrt()
        scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
        for gradient in gradients:
            gradient.mul_(scale.view(-1, *(1,) * (gradient.dim() - 1)))
        return norms

    # -- bootstrap and elites ------------------------------------------------------------------------------------
    def bootstrap(self, n_windows: int, rng: np.random.Generator) -> np.ndarray:
        """Draw each member's training windows ``(E, n_windows)``: ``n_windows`` indices with replacement per member
        (about 63% of the windows each, some repeated), or all of them without ``bootstrap``."""
        if n_windows < 1:
            raise ValueError("no windows to bootstrap")
        if self.use_bootstrap:
            self.bootstrap_indices = rng.integers(n_windows, size=(self.ensemble_size, n_windows))
        else:
            self.bootstrap_indices = np.tile(np.arange(n_windows), (self.ensemble_size, 1))
        return self.bootstrap_indices

    def batch_indices(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """Window indices ``(E, batch_size)``: row e drawn uniformly from member e's bootstrap."""
        if self.bootstrap_indices is None:
            raise RuntimeError("draw the members' training windows with bootstrap(n_windows, rng) first")
        rows = rng.integers(self.bootstrap_indices.shape[1], size=(self.ensemble_size, batch_size))
        return np.take_along_axis(self.bootstrap_indices, rows, axis=1)

    @th.no_grad()
    def member_errors(self, windows: Windows, batch_size: int = 1024) -> np.ndarray:
        """Each member's open-loop MAE ``(E,)`` on ``windows``, in raw units over steps 1..T (as ``evaluate``)."""
        if len(windows) == 0:
            raise ValueError("no windows to measure the members on")
        was_training = self.training
        self.eval()
        dtype, device = self.obs_mean.dtype, self.obs_mean.device
        totals = np.zeros(self.ensemble_size)
        try:
            for start in range(0, len(windows), batch_size):
                obs = th.tensor(windows.observations[start : start + batch_size], dtype=dtype, device=device)
                act = th.tensor(windows.actions[start : start + batch_size], dtype=dtype, device=device)
                predictions = self.predict_members(obs[:, : self.n_encoder_frames], act)
                # (E, B, T, obs_dim) -> (E,); a member that diverges has an unbounded error
                errors = (predictions[:, :, 1:].double() - obs[None, :, 1:].double()).abs()
                errors = th.where(th.isfinite(errors), errors, th.inf)
                totals += errors.sum((1, 2, 3)).cpu().numpy()
        finally:
            self.train(was_training)
        return totals / (windows.observations[:, 1:].size)

    def set_elites(self, indices: np.ndarray | th.Tensor | list[int]) -> None:
        """Make the members at ``indices`` (``n_elites`` distinct ones) the elites."""
        indices = th.as_tensor(np.asarray(indices), dtype=th.long).flatten()
        if len(indices) != self.n_elites or len(set(indices.tolist())) != self.n_elites:
            raise ValueError(f"need {self.n_elites} distinct elites, got {indices.tolist()}")
        if not bool(((indices >= 0) & (indices < self.ensemble_size)).all()):
            raise ValueError(f"elites must be members 0..{self.ensemble_size - 1}, got {indices.tolist()}")
        self.elite_indices.copy_(indices)

    def select_elites(self, windows: Windows) -> np.ndarray:
        """Make the ``n_elites`` members with the lowest MAE on held-out ``windows`` the elites; their MAEs (E,)."""
        errors = self.member_errors(windows)
        self.set_elites(np.argsort(errors, kind="stable")[: self.n_elites])
        return errors

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> WorldModelEnsemble:
        """Rebuild an ensemble from its :attr:`config` (untrained: load the weights after)."""
        kwargs = dict(config["kwargs"])
        member_kwargs = kwargs.pop("member_kwargs")
        if config["system"] is not None:
            where = {"system": config["system"]}
        else:
            where = {"obs_dim": config["obs_dim"], "act_dim": config["act_dim"], "dt": config["dt"]}
        return cls(**kwargs, **where, **member_kwargs)

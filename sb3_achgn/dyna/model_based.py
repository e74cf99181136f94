"""What every model-based agent here shares: a world model refit on the agent's replay buffer, and the rewards and
terminations of imagined transitions.

:class:`WorldModelMixin` is put before an SB3 off-policy agent's class. The Dyna agents
(:class:`sb3_achgn.dyna.mixin.DynaMixin`: imagined transitions in the agent's batches) and the Dreamer
(:class:`sb3_achgn.dreamer.ACHGNDreamer`: the actor trained through the model) both stand on it, so the world model
is built, refit, saved and loaded (:class:`~sb3_achgn.dyna.archive.DynaArchiveMixin`) the same way in each, and
imagined rewards and terminations come from the same sources (:class:`~sb3_achgn.dyna.rewards.ImaginedRewardsMixin`);
the refits are :class:`~sb3_achgn.dyna.refits.RefitMixin`'s.
"""

from __future__ import annotations

import inspect
import warnings
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_achgn.dyna.archive import DynaArchiveMixin
from sb3_achgn.dyna.imagination import RewardHead, TerminationHead, TransitionFn
from sb3_achgn.dyna.keywords import check_agent_keywords, check_model_keywords, check_model_window, default_ensemble
from sb3_achgn.dyna.refits import RefitMixin
from sb3_achgn.dyna.rewards import ImaginedRewardsMixin
from sb3_achgn.envs.registration import resolve_env_id
from sb3_achgn.envs.systems import SYSTEMS, PhysicsSpec, get_physics_spec
from sb3_achgn.envs.task_functions import task_functions
from sb3_achgn.world_models import (
    RefitResult,
    WorldModel,
    WorldModelEnsemble,
    WorldModelTrainer,
    WorldModelUnavailableError,
    check_pixel_spaces,
    check_spaces,
    make_world_model,
)
from sb3_achgn.world_models.convolutions import CHANNELS
from sb3_achgn.world_models.pixels import PIXEL_WORLD_MODELS, make_pixel_world_model
from sb3_achgn.world_models.registry import (
    DEFAULT_WITHOUT_COORDINATES,
    WORLD_MODELS,
    check_layout_size,
    coordinates_of,
    default_world_model,
    task_coordinates,
    tasks_with_coordinates,
    world_model_class,
)

SelfAgent = TypeVar("SelfAgent", bound="WorldModelMixin")


class WorldModelMixin(RefitMixin, ImaginedRewardsMixin, DynaArchiveMixin):
    """A world model for an SB3 off-policy agent: built from the env, refit on the replay buffer, saved with it.

    Put it (or a mixin built on it) before the agent's class. The world model (AC-HGN by default; an ensemble of
    ``ensemble_size`` members with ``n_elites`` elites, MBPO's) is refit on windows of the agent's replay buffer,
    warm-started and early-stopped on the newest windows, held out (:meth:`WorldModelTrainer.refit`). It sees
    actions as the buffer stores them (rescaled to [-1, 1]) and raw observations (under ``VecNormalize`` too).

    Rewards of imagined transitions: the seven sb3_achgn systems' batched reward (``physics_spec.reward``); else
    ``reward_fn``; else a closed form shipped for the Gymnasium task (:mod:`sb3_achgn.envs.task_functions`);
    else a learned reward head. Terminations: ``termination_fn``; else the task's closed form; else never while
    the real buffer holds no termination (tasks that only truncate); else a learned head. ``reward_source`` and
    ``termination_source`` say which is used. All of them are torch functions, differentiable where they are
    smooth (the seven systems' reward, the closed forms, the learned reward head).

    :param world_model: None (default): AC-HGN in its best measured form for the task, ``"achgn_coords"`` (AC-HGN in
        the task's coordinates) where the task has coordinates (the seven systems, Pendulum-v1), else ``"achgn"``;
        the choice and its reason are logged once (printed with ``verbose >= 1``; a warning where the task has no
        coordinates). Or a registry name (``"achgn"``, ``"achgn_star"``, ``"dnn_residual"``, ``"lnn"``, ...), built as
        named, or a :class:`WorldModel` subclass (a single model: no ensemble of a class).
    :param world_model_kwargs: keyword arguments of the world model (of each member).
    :param ensemble_size: members of the world-model ensemble (1: a single model). None (the default): MBPO's 7,
        or a single model for a pixel model and a world-model class, which cannot be ensembles
        (:func:`~sb3_achgn.dyna.keywords.default_ensemble`). One model of the default's form reached -200 on
        Pendulum-v1 in the ensemble's steps at a quarter of its refit time, and failed two seeds of five on the
        paper's pendulum (docs/dyna.md, "The default world model"), so the default stays the ensemble.
    :param n_elites: members that predict (a random elite per imagined transition or trajectory). None (the
        default): ``min(5, ensemble_size)``.
    :param model_train_freq: environment steps between world-model refits.
    :param model_gradient_steps: the most world-model gradient steps of one refit (it stops early on the held-out
        windows after ``model_patience`` checks without improvement, every ``model_eval_every`` steps).
    :param model_batch_size: windows per world-model gradient step (per member).
    :param model_window: steps per training window (the unroll trained through). It must fit in the env's episodes
        (``max_episode_steps``) and in the replay buffer beside the held-out part, else construction fails.
    :param model_min_window: where no window of ``model_window`` steps could be cut for ``model_train_freq`` steps
        (early episodes shorter than it), a refit cuts the longest windows it can, down to this many steps; None:
        none shorter, the refit waits. A refit that cannot cut windows is skipped, warned about once and counted
        (``world_model/refits_skipped``); after ``MAX_SKIPPED_REFIT_FREQS`` (10) ``model_train_freq`` of steps
        without a refit, ``learn`` raises :class:`NoRefitError`.
    :param model_learning_starts: environment steps before the first refit.
    :param model_learning_rate: world-model learning rate (None: the model's recommended one).
    :param model_patience: held-out checks without improvement before a refit stops (0: never early).
    :param model_refit_patience: the same for every refit after the first that succeeded: those start from a
        fitted model and gain within their first checks, if at all (None: ``model_patience``; docs/dyna.md).
    :param model_eval_every: gradient steps between held-out checks in a refit.
    :param model_holdout_fraction: the newest share of the replay buffer held out of training at each refit.
    :param model_max_windows: the most training windows cut from the buffer per refit (its cost stays flat).
    :param reward_fn: ``(obs, action, next_obs) -> reward`` on batches of torch tensors, actions in the env's units.
    :param termination_fn: ``(obs, action, next_obs) -> terminated`` (bool or 0/1), likewise.
    :param agent_kwargs: the base agent's keywords, unchanged.
    """

    def __init__(
        self,
        policy: str | type,
        env: gym.Env | Any | str,
        *,
        world_model: str | type[WorldModel] | None = None,
        world_model_kwargs: dict[str, Any] | None = None,
        ensemble_size: int | None = None,
        n_elites: int | None = None,
        model_train_freq: int = 250,
        model_gradient_steps: int = 500,
        model_batch_size: int = 64,
        model_window: int = 4,
        model_min_window: int | None = None,
        model_learning_starts: int = 250,
        model_learning_rate: float | None = None,
        model_patience: int = 5,
        model_refit_patience: int | None = 1,
        model_eval_every: int = 50,
        model_holdout_fraction: float = 0.1,
        model_max_windows: int = 20_000,
        reward_fn: TransitionFn | None = None,
        termination_fn: TransitionFn | None = None,
        _init_setup_model: bool = True,
        **agent_kwargs: Any,
    ) -> None:
        if isinstance(env, str):
            env = resolve_env_id(env)  # the seven systems' short names work here too
        # None: chosen in _setup_model, once the task's coordinates are known (DEFAULT_WITHOUT_COORDINATES till then)
        self._world_model_default = world_model is None
        world_model = DEFAULT_WITHOUT_COORDINATES if world_model is None else world_model
        self.world_model_name = world_model if isinstance(world_model, str) else world_model.__name__
        self.world_model_class = None if isinstance(world_model, str) else world_model
        self.pixel_model = isinstance(world_model, str) and world_model in PIXEL_WORLD_MODELS
        """Whether the world model sees frame stacks (sb3_achgn.dyna.pixels) rather than state vectors."""
        if env is not None:  # None when SB3's `load` rebuilds the agent: the spaces come from the archive
            spaces_of = gym.make(env) if isinstance(env, str) else env
            self._check_agent_spaces(spaces_of.observation_space, spaces_of.action_space)
        self.world_model_kwargs = dict(world_model_kwargs or {})
        single = self.pixel_model or self.world_model_class is not None  # neither can be an ensemble
        self.ensemble_size, self.n_elites = default_ensemble(ensemble_size, n_elites, single)
        self.model_train_freq, self.model_gradient_steps = model_train_freq, model_gradient_steps
        self.model_batch_size, self.model_window = model_batch_size, model_window
        self.model_min_window = model_min_window
        self.model_learning_starts, self.model_learning_rate = model_learning_starts, model_learning_rate
        self.model_patience, self.model_eval_every = model_patience, model_eval_every
        self.model_refit_patience = model_refit_patience
        self.model_holdout_fraction, self.model_max_windows = model_holdout_fraction, model_max_windows
        self.reward_fn, self.termination_fn = reward_fn, termination_fn
        check_model_keywords(self)  # before the env's and the base agent's set-up; all keywords: _setup_model
        self.world_model_failures = 0
        self.refits_skipped = 0
        """Refit attempts that found no windows to cut (``world_model/refits_skipped``)."""
        self._skipping_since: int | None = None  # the step of the first skipped attempt since the last refit
        self.refit_window: int | None = None
        """The window of the latest refit: ``model_window``, or shorter down to ``model_min_window``."""
        self._warned_skipped_refit = self._warned_short_window = self._warned_diverged_refit = False  # once each
        self._last_model_train: int | None = None  # no refit yet: the first is due at model_learning_starts
        self._seen_termination = False
        self.last_refit: RefitResult | None = None
        """What the latest successful refit did (held-out MAE before and after, steps, seconds)."""
        self._model_setting: dict[str, Any] | None = None
        """What rebuilds the world model and its reward source (sizes, dt, system, task id): set from the env
        once, saved, and used by ``load`` when there is no env."""
        self.dyna_agent = type(self).__name__
        """The agent class that saved an archive (``load`` refuses another one's)."""
        super().__init__(policy, env, _init_setup_model=False, **agent_kwargs)
        if _init_setup_model:
            self._setup_model()

    @classmethod
    def keywords(cls) -> frozenset[str]:
        """Every keyword the constructor takes by name: the mixins' and the base agent's (not ``policy``, ``env``).

        ``inspect.signature(cls.__init__)`` shows only ``**kwargs`` for the thin subclasses; this walks the classes.
        """
        names: set[str] = set()
        for klass in cls.__mro__:
            if "__init__" in vars(klass) and klass is not object:
                for parameter in inspect.signature(klass.__init__).parameters.values():
                    if parameter.kind in (parameter.POSITIONAL_OR_KEYWORD, parameter.KEYWORD_ONLY):
                        names.add(parameter.name)
        return frozenset(names - {"self", "policy", "env"})

    # -- set-up --------------------------------------------------------------------------------------------------
    def _check_agent_spaces(self, observation_space: gym.Space, action_space: gym.Space) -> tuple[int, int]:
        """``(obs_dim, act_dim)`` for the world model asked for: state vectors, or frame stacks for a pixel model."""
        if self.pixel_model:
            n_frames, size, act_dim = check_pixel_spaces(observation_space, action_space)
            return n_frames * CHANNELS * size * size, act_dim
        return check_spaces(observation_space, action_space)

    def _env_attr(self, name: str) -> Any:
        if self.env is None:
            return None
        try:
            return self.env.get_attr(name, 0)[0]
        except AttributeError:
            return None

    def _read_model_setting(self, obs_dim: int, act_dim: int) -> dict[str, Any]:
        spec = self._env_attr("physics_spec")
        dt = self._env_attr("dt")
        env_spec = self._env_attr("spec")
        if spec is None and not dt:
            raise ValueError(
                f"{type(self).__name__} needs the environment's time step: {self.env} has no `dt` (MuJoCo and "
                "Gymnasium's classic-control envs have one); wrap it to provide `dt`"
            )
        return {
            "obs_dim": obs_dim, "act_dim": act_dim, "dt": float(spec.dt if spec is not None else dt),
            "system": spec.name if spec is not None else None, "env_id": env_spec.id if env_spec is not None else None,
        }  # fmt: skip

    def _build_world_model(self, setting: dict[str, Any], spec: PhysicsSpec | None) -> WorldModel:
        kwargs = self.world_model_kwargs
        if self.pixel_model:  # the frame size and the frames stacked are the observation space's
            n_frames, size, _ = check_pixel_spaces(self.observation_space, self.action_space)
            where = {"system": spec} if spec is not None else {"act_dim": setting["act_dim"], "dt": setting["dt"]}
            frames = {"frame_size": size, "n_encoder_frames": n_frames}
            return make_pixel_world_model(self.world_model_name, **where, **{**kwargs, **frames})
        if self.world_model_class is not None:
            return self.world_model_class(
                setting["obs_dim"], setting["act_dim"], setting["dt"], physics_spec=spec, **kwargs
            )
        if spec is not None:
            where: dict[str, Any] = {"system": spec}
        else:
            where = {"obs_dim": setting["obs_dim"], "act_dim": setting["act_dim"], "dt": setting["dt"]}
        if self.ensemble_size == 1:
            return make_world_model(self.world_model_name, **where, **kwargs)
        return WorldModelEnsemble(
            self.world_model_name, self.ensemble_size, self.n_elites, seed=self.seed, **where, **kwargs
        )

    def _world_model_recipe(self) -> tuple[type[WorldModel], dict[str, Any]]:
        """The world model's class and its hyperparameters (the registry preset under ``world_model_kwargs``)."""
        if self.world_model_class is not None:
            return self.world_model_class, dict(self.world_model_kwargs)
        cls, preset = world_model_class(self.world_model_name)
        return cls, {**preset, **self.world_model_kwargs}

    def _reads_coordinates(self) -> bool:
        """Whether the world model is one that reads the task's coordinates (``cls.needs_spec``: the LNN,
        ``achgn_coords``, ``achgn_mech``), rather than learning from the observation alone."""
        if self.pixel_model:
            return False
        cls, params = self._world_model_recipe()
        return cls.needs_spec(params)

    def _world_model_spec(self, spec: PhysicsSpec | None) -> PhysicsSpec | None:
        """The spec the world model is built with: the system's; on a Gymnasium task, its coordinates
        (``TaskFunctions.coordinates``, e.g. Pendulum-v1's) for a model that needs a spec (the LNN, ``achgn_mech``),
        else None. A model that needs one where the env gives none is refused with this agent's fix."""
        if spec is not None or self.pixel_model:  # a system, or frames (the pixel models take the system's spec)
            return spec
        cls, params = self._world_model_recipe()
        found = task_coordinates(cls, self._model_setting["env_id"], params)
        check_layout_size(found, self._model_setting["obs_dim"])
        if found is None and cls.needs_spec(params):
            tasks = tasks_with_coordinates()
            others = ", ".join(repr(n) for n, (c, p) in WORLD_MODELS.items() if not c.needs_spec(p))
            raise WorldModelUnavailableError(
                f"{type(self).__name__}(world_model={self.world_model_name!r}) needs the system's generalized "
                f"coordinates, actuated coordinates and action scale (a PhysicsSpec), which "
                f"{self._model_setting['env_id'] or 'this env'} does not give. Pass an env that does: one of the "
                f"seven systems ({', '.join(SYSTEMS)}, e.g. env='pendulum') or {tasks}, or declare the env's "
                f"observation layout (sb3_achgn.envs.declare_layout); or a world model that runs on any env: "
                f"world_model= one of {others}."
            )
        return found

    def _check_keywords(self) -> None:
        """Every keyword check, at construction and in ``load`` (whose keyword overrides come in unchecked):
        the world model's and the base agent's; the Dyna and the Dreamer add theirs."""
        check_model_keywords(self)
        check_agent_keywords(self)

    def _max_episode_steps(self) -> int | None:
        """The env's episode limit (its ``TimeLimit``, else its spec's ``max_episode_steps``), None if it has none."""
        limit = self._env_attr("_max_episode_steps")
        if limit is None:
            limit = getattr(self._env_attr("spec"), "max_episode_steps", None)
        return int(limit) if limit is not None else None

    def _setup_model(self) -> None:
        self._check_keywords()
        super()._setup_model()
        if self.env is not None:  # else (`load` without an env) at `learn`, once there is one
            check_model_window(self, self._max_episode_steps())
        obs_dim, act_dim = self._check_agent_spaces(self.observation_space, self.action_space)
        if self._model_setting is None:  # a new agent; `load` restores the saved setting before calling this
            self._model_setting = self._read_model_setting(obs_dim, act_dim)
        setting = self._model_setting
        spec = get_physics_spec(setting["system"]) if setting["system"] is not None else None
        self._physics_spec = spec
        # The closed forms read state vectors: an agent on frames learns its rewards and terminations.
        self._task = None if self.pixel_model else task_functions(setting["env_id"])
        if self._world_model_default:  # a new agent with no world model named; `load` restores the choice made
            coordinates = spec if spec is not None else coordinates_of(setting["env_id"])
            if coordinates is not None and coordinates.obs_dim != setting["obs_dim"]:
                coordinates = None  # another layout than the env's: the models without coordinates (refused if named)
            self.world_model_name, defaults, why = default_world_model(coordinates, self.world_model_kwargs)
            self.world_model_kwargs = {**defaults, **self.world_model_kwargs}  # saved: `load` rebuilds the same
            self._world_model_default = False
            if self.world_model_name == DEFAULT_WITHOUT_COORDINATES:
                warnings.warn(f"{type(self).__name__}: {why}", stacklevel=2)
            elif self.verbose:
                print(f"{type(self).__name__}: {why}")
        self.world_model = self._build_world_model(setting, self._world_model_spec(spec)).to(self.device)
        self.world_model_trainer = WorldModelTrainer(
            self.world_model, gradient_steps=self.model_gradient_steps, batch_size=self.model_batch_size,
            learning_rate=self.model_learning_rate, eval_every=self.model_eval_every, patience=self.model_patience,
            progress_bar=False, device=str(self.device), seed=self.seed or 0,
        )  # fmt: skip
        # A pixel model's heads read the latent states of the frame stacks (stack_latents), not the stacks.
        head_inputs = 2 * self.world_model.latent_dim if self.pixel_model else obs_dim
        self.reward_head = RewardHead(head_inputs, act_dim).to(self.device)
        self.termination_head = TerminationHead(head_inputs).to(self.device)
        self.heads_optimizer = th.optim.Adam(
            [*self.reward_head.parameters(), *self.termination_head.parameters()], lr=1e-3
        )
        if spec is not None and not self.pixel_model:
            self.reward_source = "env"
        elif self.reward_fn is not None:
            self.reward_source = "reward_fn"
        else:
            self.reward_source = "closed_form" if self._task is not None and self._task.reward else "learned"
        self._model_rng = np.random.default_rng(self.seed)
        self._elite_generator = th.Generator().manual_seed(self.seed or 0)
        if self.verbose:
            print(
                f"{type(self).__name__}: world model {self.world_model_name} (ensemble of {self.ensemble_size}); "
                f"imagined rewards from {self.reward_source}"
            )

    def learn(
        self: SelfAgent,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfAgent:
        """The base agent's ``learn``; TensorBoard runs are named after the class unless ``tb_log_name`` is given."""
        if self.env is not None:  # an env given to `load` or `set_env` since construction
            check_model_window(self, self._max_episode_steps())
        return super().learn(  # type: ignore[misc]
            total_timesteps=total_timesteps, callback=callback, log_interval=log_interval,
            tb_log_name=tb_log_name or type(self).__name__,
            reset_num_timesteps=reset_num_timesteps, progress_bar=progress_bar,
        )  # fmt: skip

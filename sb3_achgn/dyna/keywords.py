"""The Dyna keywords that need more than a type: the rollout-horizon schedule, and the checks run at construction."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from sb3_achgn.dyna.windows import longest_refit_window
from sb3_achgn.envs.task_functions import WHOLE_RANGE_TASKS

BRANCH_STARTS = ("replay", "whole_range")
"""Where imagined branches may start (``branch_starts``): the replay buffer's real states only (MBPO), or also
states drawn over the whole reachable range of one of the seven systems (:func:`sb3_achgn.data.sample_initial_states`).
A function ``(n, rng) -> (n, *obs_shape)`` raw observations is the third choice."""

BranchStarts = str | Callable[[int, np.random.Generator], Any]
"""``"replay"``, ``"whole_range"`` or a function ``(n, rng) -> (n, *obs_shape)`` (see :data:`BRANCH_STARTS`)."""

HorizonSchedule = int | Sequence[int] | Callable[[float], int]
"""An int; MBPO's ``[start, end, h_min, h_max]`` (h_min until ``start`` environment steps, then linear to h_max at
``end``); or a function of the remaining progress (1 -> 0), as SB3's schedules are."""


def horizon_at(schedule: HorizonSchedule, num_timesteps: int, progress_remaining: float) -> int:
    """The rollout horizon a schedule gives now (see :data:`HorizonSchedule`)."""
    if callable(schedule):
        horizon = int(schedule(progress_remaining))
    elif isinstance(schedule, int | np.integer):
        horizon = int(schedule)
    else:
        start, end, h_min, h_max = schedule
        fraction = min(max((num_timesteps - start) / max(end - start, 1), 0.0), 1.0)
        horizon = int(h_min + fraction * (h_max - h_min))
    if horizon < 1:
        raise ValueError(f"the rollout-horizon schedule gave {horizon}; it must give at least 1")
    return horizon


def largest_horizon(schedule: HorizonSchedule) -> int:
    """The longest horizon a schedule gives (a callable: over 101 points of the progress), to size the buffer."""
    if callable(schedule):
        return max(horizon_at(schedule, 0, progress) for progress in np.linspace(1.0, 0.0, 101))
    if isinstance(schedule, int | np.integer):
        return int(schedule)
    return int(schedule[3])


def check_horizon_schedule(schedule: Any) -> None:
    """Refuse a horizon that is not an int >= 1, a ``[start, end, h_min, h_max]`` or a callable."""
    if callable(schedule):
        return
    if isinstance(schedule, int | np.integer) and not isinstance(schedule, bool):
        if schedule < 1:
            raise ValueError(f"rollout_horizon must be at least 1, got {schedule}")
        return
    if isinstance(schedule, Sequence) and len(schedule) == 4 and all(isinstance(v, int | np.integer) for v in schedule):
        start, end, h_min, h_max = schedule
        if not (0 <= start <= end and 1 <= h_min <= h_max):
            raise ValueError(
                f"rollout_horizon [start, end, h_min, h_max] needs 0 <= start <= end and 1 <= h_min <= h_max, "
                f"got {list(schedule)}"
            )
        return
    raise ValueError(
        f"rollout_horizon must be an int >= 1, MBPO's [start, end, h_min, h_max] (environment steps, horizons) or "
        f"a function of the remaining progress; got {schedule!r}"
    )


def check_integers(values: dict[str, Any], least: int) -> None:
    """Refuse any of ``values`` (keyword -> value) that is not an integer of at least ``least``."""
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < least:
            raise ValueError(f"{name} must be an integer of at least {least}, got {value!r}")


def is_number(value: Any) -> bool:
    """A real number (int or float, numpy's too), not a bool."""
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)


def check_positive(values: dict[str, Any], allow_none: bool = False) -> None:
    """Refuse any of ``values`` (keyword -> value) that is not a finite number above 0 (or None, where allowed)."""
    for name, value in values.items():
        if value is None and allow_none:
            continue
        if not (is_number(value) and math.isfinite(value) and value > 0):
            none = " (or None)" if allow_none else ""
            raise ValueError(f"{name} must be a finite number above 0{none}, got {value!r}")


def check_agent_keywords(agent: Any) -> None:
    """Refuse the base agent's keywords that SB3 takes unchecked and that would not train as asked.

    SB3's SAC (and sb3-contrib's CrossQ and TQC, the Dreamer's learner) accept ``batch_size=0`` (empty batches, NaN
    losses), ``gradient_steps=0`` (no update, and here no refit), ``train_freq=0`` (``learn`` never ends),
    ``target_update_interval=0`` (a division by zero at the first update) and non-finite rates.
    """
    check_integers({"batch_size": agent.batch_size, "buffer_size": agent.buffer_size}, 1)
    check_integers({"learning_starts": agent.learning_starts}, 0)
    steps = agent.gradient_steps
    if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or not (steps >= 1 or steps == -1):
        raise ValueError(
            f"gradient_steps must be an integer of at least 1 (or -1: as many as environment steps collected), got "
            f"{steps!r}; with 0 neither the world model nor the agent would ever be trained"
        )
    frequency = agent.train_freq[0] if isinstance(agent.train_freq, tuple) else agent.train_freq  # TrainFreq too
    check_integers({"train_freq": frequency}, 1)
    rate = agent.learning_rate
    # 0 is allowed: rl_zoo3's enjoy loads every agent with learning_rate=0.0 (custom_objects), to act only
    if not callable(rate) and not (is_number(rate) and math.isfinite(rate) and rate >= 0):
        raise ValueError(f"learning_rate must be a finite number of at least 0 (or a schedule), got {rate!r}")
    if not (is_number(agent.gamma) and 0.0 <= agent.gamma <= 1.0):
        raise ValueError(f"gamma must be in [0, 1], got {agent.gamma!r}")
    if not (is_number(agent.tau) and 0.0 < agent.tau <= 1.0):
        raise ValueError(f"tau must be in (0, 1] (0: the target networks would never move), got {agent.tau!r}")
    for name in ("target_update_interval", "policy_delay", "n_steps"):  # SAC and TQC's, CrossQ's, SB3's n-step
        if hasattr(agent, name):
            check_integers({name: getattr(agent, name)}, 1)
    coef = getattr(agent, "ent_coef", "auto")
    if isinstance(coef, str):
        start = coef[len("auto_") :] if coef.startswith("auto_") else None
        if coef != "auto" and not (start is not None and _positive_text(start)):
            raise ValueError(f"ent_coef must be 'auto', 'auto_<initial value>' or a number >= 0, got {coef!r}")
    elif not (is_number(coef) and math.isfinite(coef) and coef >= 0):
        raise ValueError(f"ent_coef must be 'auto', 'auto_<initial value>' or a number >= 0, got {coef!r}")


def _positive_text(text: str) -> bool:
    try:
        value = float(text)
    except ValueError:
        return False
    return math.isfinite(value) and value > 0


MBPO_ENSEMBLE_SIZE, MBPO_ELITES = 7, 5
"""MBPO's ensemble: 7 members, 5 elites (Janner et al. 2019), what ``ensemble_size=None`` gives every world model
that can be an ensemble (not a pixel model, not a world-model class)."""


def default_ensemble(ensemble_size: Any, n_elites: Any, single: bool) -> tuple[Any, Any]:
    """``(ensemble_size, n_elites)`` with a None filled in: ``ensemble_size`` 1 where ``single`` (else MBPO's 7),
    ``n_elites`` ``min(5, ensemble_size)``. Values given are returned as given, for the keyword checks to judge."""
    if ensemble_size is None:
        ensemble_size = 1 if single else MBPO_ENSEMBLE_SIZE
    if n_elites is None:
        n_elites = min(MBPO_ELITES, ensemble_size) if is_number(ensemble_size) else MBPO_ELITES
    return ensemble_size, n_elites


def check_model_keywords(agent: Any) -> None:
    """Refuse a model-based agent's world-model keywords that would silently do something else than asked."""
    check_integers(
        {
            "model_train_freq": agent.model_train_freq, "model_gradient_steps": agent.model_gradient_steps,
            "model_batch_size": agent.model_batch_size, "model_window": agent.model_window,
            "model_eval_every": agent.model_eval_every, "model_max_windows": agent.model_max_windows,
            "ensemble_size": agent.ensemble_size, "n_elites": agent.n_elites,
        },
        1,
    )  # fmt: skip
    check_integers({"model_learning_starts": agent.model_learning_starts, "model_patience": agent.model_patience}, 0)
    if agent.model_min_window is not None:
        check_integers({"model_min_window": agent.model_min_window}, 1)
    if agent.model_refit_patience is not None:
        check_integers({"model_refit_patience": agent.model_refit_patience}, 0)
    check_positive({"model_learning_rate": agent.model_learning_rate}, allow_none=True)
    if not 1 <= agent.n_elites <= agent.ensemble_size:
        raise ValueError(f"n_elites must be in [1, ensemble_size={agent.ensemble_size}], got {agent.n_elites}")
    if agent.pixel_model and agent.ensemble_size > 1:
        raise ValueError(
            f"the pixel world models ({agent.world_model_name}) are single models, not ensembles: pass "
            "ensemble_size=1, n_elites=1"
        )
    if agent.world_model_class is not None and agent.ensemble_size > 1:
        raise ValueError(
            f"an ensemble is built from a registered world model name, not the class {agent.world_model_name}: "
            "register it (sb3_achgn.world_models.registry.register_world_model) or pass ensemble_size=1"
        )
    if not (is_number(agent.model_holdout_fraction) and 0.0 < agent.model_holdout_fraction < 1.0):
        raise ValueError(f"model_holdout_fraction must be in (0, 1), got {agent.model_holdout_fraction}")


def check_dyna_keywords(agent: Any) -> None:
    """Refuse a Dyna agent's imagination keywords that would silently do something else than asked, naming the fix."""
    check_integers(
        {
            "rollout_freq": agent.rollout_freq, "branches_per_step": agent.branches_per_step,
            "imagined_buffer_steps": agent.imagined_buffer_steps,
        },
        1,
    )  # fmt: skip
    if not (is_number(agent.real_ratio) and 0.0 <= agent.real_ratio <= 1.0):
        raise ValueError(f"real_ratio must be in [0, 1], got {agent.real_ratio}")
    clip = agent.clip_sigma
    if clip is not None and not (is_number(clip) and clip > 0 and not math.isnan(clip)):
        raise ValueError(
            f"clip_sigma must be a positive number of standard deviations (math.inf: no distance check; None: the "
            f"default for the branch starts), got {clip!r}"
        )
    if agent.max_disagreement is not None and not (is_number(agent.max_disagreement) and agent.max_disagreement > 0):
        raise ValueError(f"max_disagreement must be positive (or None: never stop), got {agent.max_disagreement}")
    check_horizon_schedule(agent.rollout_horizon)
    starts = agent.branch_starts
    if not (starts is None or callable(starts) or (isinstance(starts, str) and starts in BRANCH_STARTS)):
        raise ValueError(
            f"branch_starts must be 'replay', 'whole_range' (the seven systems, {', '.join(WHOLE_RANGE_TASKS)}, "
            "tasks with an observation layout), a function (n, rng) -> (n, *obs_shape) raw observations or None "
            f"(chosen for the world model), got {starts!r}"
        )
    fraction = agent.branch_starts_fraction
    if not (is_number(fraction) and 0.0 < fraction <= 1.0):
        raise ValueError(
            f"branch_starts_fraction must be in (0, 1]: the share of branches that start at branch_starts' states "
            f"rather than replay states; got {fraction!r}"
        )


def check_model_window(agent: Any, max_episode_steps: int | None) -> None:
    """Refuse a ``model_window`` that no refit could ever cut: longer than the env's episodes, or than the replay
    buffer can hold beside its held-out part (the world model would never be trained, the agent its base alone)."""
    if max_episode_steps is not None and agent.model_window > max_episode_steps:
        raise ValueError(
            f"model_window={agent.model_window} is longer than the env's episodes (max_episode_steps="
            f"{max_episode_steps}): no window can be cut from the replay buffer, and the world model would never be "
            f"trained; pass model_window <= {max_episode_steps}"
        )
    buffer = agent.replay_buffer
    n_stored = buffer.buffer_size - (1 if buffer.optimize_memory_usage else 0)  # per env column
    longest = longest_refit_window(n_stored, buffer.n_envs, agent.model_holdout_fraction)
    if agent.model_window > longest:
        raise ValueError(
            f"model_window={agent.model_window} cannot be cut from a replay buffer of buffer_size={agent.buffer_size} "
            f"({n_stored} transitions per env) with model_holdout_fraction={agent.model_holdout_fraction}: a refit "
            f"needs training windows before the held-out part and 2 held-out windows in it, which fit {longest} steps "
            f"at most; pass model_window <= {longest}, or a larger buffer_size"
        )

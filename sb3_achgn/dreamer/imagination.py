"""Differentiable imagination for the Dreamer: the actor rolled out in a world model's latent space, λ-returns.

:func:`imagine` encodes real start states once, steps the latent dynamics with the actor's reparameterised actions
and decodes every state (with the model's ``decoding``: delta decoding adds the change since the start), so the
actions' effect on every later state, reward and value is one differentiable graph (Dreamer: Hafner et al., 2020;
the AC-HGN paper's learner: Ramesh & Ravindran, 2023). For an ensemble, each trajectory follows one random elite
from start to end. :func:`lambda_returns` is TD(λ)'s return, bootstrapped with a (target) value at the end.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch as th

from sb3_achgn.world_models import WorldModel, WorldModelEnsemble

StochasticPolicy = Callable[[th.Tensor], tuple[th.Tensor, th.Tensor]]
"""``obs (B, obs_dim) -> (action (B, act_dim), log_prob (B,))``, reparameterised (differentiable in the obs)."""


@dataclass
class Trajectory:
    """``horizon`` imagined steps from ``B`` start states, time first."""

    states: th.Tensor
    """``(T + 1, B, obs_dim)``: the real start states, then the model's predictions, in raw observation units."""
    actions: th.Tensor
    """``(T, B, act_dim)``, in [-1, 1] (the replay buffer's units)."""
    log_probs: th.Tensor
    """``(T, B)``: log pi(a_t | s_t)."""


def imagine(
    world_model: WorldModel,
    observations: th.Tensor,
    policy: StochasticPolicy,
    horizon: int,
    generator: th.Generator | None = None,
) -> Trajectory:
    """Roll ``policy`` out for ``horizon`` steps from ``observations (B, obs_dim)`` inside ``world_model``.

    Nothing is detached: gradients reach the policy through every predicted state. Freeze the model's parameters
    (``requires_grad_(False)``) for them to reach the policy only. ``generator`` (CPU) draws an ensemble's elites.
    """
    if horizon < 1:
        raise ValueError(f"horizon must be at least 1, got {horizon}")
    dtype = world_model.obs_mean
    start = observations.to(dtype)
    latent = world_model.encode(start[:, None])  # (B, d), or (B, E * d) for an ensemble
    ensemble = isinstance(world_model, WorldModelEnsemble)
    if ensemble:
        offsets = world_model.member_decoding_offset(start, latent)  # (E, B, obs_dim)
        rows = th.arange(len(start), device=start.device)
        draw = th.randint(world_model.n_elites, (len(start),), generator=generator).to(start.device)
        member = world_model.elite_indices[draw]  # (B,): each trajectory's elite, for its whole length
    else:
        decoded = world_model.decode(latent)  # (B, obs_dim), handed on to each step (step_decoded)
        offset = world_model.decoding_offset(start, latent, decoded)
    states, actions, log_probs = [start], [], []
    state = start
    for _ in range(horizon):
        action, log_prob = policy(state.float())
        if ensemble:
            latent = world_model.step(latent, action.to(dtype))
            state = world_model.decode_members(latent, offsets)[member, rows]  # (E, B, obs_dim) -> (B, obs_dim)
        else:
            latent = world_model.step_decoded(latent, action.to(dtype), decoded)
            decoded = world_model.decode(latent)
            state = decoded + offset
        states.append(state)
        actions.append(action)
        log_probs.append(log_prob)
    # T + 1 (and T) tensors (B, ...) -> (T + 1, B, ...)
    return Trajectory(th.stack(states).float(), th.stack(actions), th.stack(log_probs))


def lambda_returns(
    rewards: th.Tensor, next_values: th.Tensor, continues: th.Tensor, gamma: float, lam: float
) -> th.Tensor:
    """The λ-return ``(T, B)`` of every imagined state s_0 .. s_{T-1}.

    V_λ(s_t) = r_t + gamma c_t ((1 - λ) V'(s_{t+1}) + λ V_λ(s_{t+1})), with V_λ(s_T) = V'(s_T).

    :param rewards: ``(T, B)``, r_t of the transition s_t -> s_{t+1}.
    :param next_values: ``(T, B)``, V'(s_{t+1}) (the target critic's).
    :param continues: ``(T, B)``, c_t = 0 where the transition terminates, else 1.
    :param gamma: the discount gamma.
    :param lam: λ (0: one-step TD targets; 1: the discounted sum of rewards, bootstrapped at s_T).
    """
    if not rewards.shape == next_values.shape == continues.shape:
        raise ValueError(
            f"rewards, next_values and continues must have one shape (T, B); got {tuple(rewards.shape)}, "
            f"{tuple(next_values.shape)} and {tuple(continues.shape)}"
        )
    following = next_values[-1]  # V_λ(s_T) = V'(s_T)
    returns = []
    for t in reversed(range(len(rewards))):
        following = rewards[t] + gamma * continues[t] * ((1.0 - lam) * next_values[t] + lam * following)
        returns.append(following)
    return th.stack(returns[::-1])

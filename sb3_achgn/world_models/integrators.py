"""Integrators of Hamiltonian latent dynamics, as pure functions of the vector field.

``gradient(q, p) -> (dH/dq, dH/dp)`` is all they know of H: no integrator assumes dq/dt = p, and none
keeps state. AC-HGN (docs/achgn.md, eq. 3) uses explicit Euler with the action embedding added to the momenta,
without a dt factor:  q' = q + dt dH/dp,  p' = p - dt dH/dq + force.  Leapfrog is offered as an option.
"""

from __future__ import annotations

from collections.abc import Callable

import torch as th

Gradient = Callable[[th.Tensor, th.Tensor], tuple[th.Tensor, th.Tensor]]


def euler_step(
    gradient: Gradient, q: th.Tensor, p: th.Tensor, dt: float | th.Tensor, force: th.Tensor | None = None
) -> tuple[th.Tensor, th.Tensor]:
    """Explicit Euler (the paper's eq. 3): both derivatives at (q, p); ``force`` is added to p as is."""
    dh_dq, dh_dp = gradient(q, p)
    q_next = q + dt * dh_dp
    p_next = p - dt * dh_dq
    return q_next, p_next if force is None else p_next + force


def leapfrog_step(
    gradient: Gradient, q: th.Tensor, p: th.Tensor, dt: float | th.Tensor, force: th.Tensor | None = None
) -> tuple[th.Tensor, th.Tensor]:
    """Leapfrog (Stoermer-Verlet): half kick, drift, half kick; ``force`` is added to p after the step.

    Symplectic, second order and time-reversible for separable H(q, p) = T(p) + V(q); for a
    non-separable learned H the drift uses dH/dp at (q, p_half), as HGN's public code does.
    """
    dh_dq, _ = gradient(q, p)
    p_half = p - 0.5 * dt * dh_dq
    _, dh_dp = gradient(q, p_half)
    q_next = q + dt * dh_dp
    dh_dq_next, _ = gradient(q_next, p_half)
    p_next = p_half - 0.5 * dt * dh_dq_next
    return q_next, p_next if force is None else p_next + force


INTEGRATORS: dict[str, Callable[..., tuple[th.Tensor, th.Tensor]]] = {"euler": euler_step, "leapfrog": leapfrog_step}

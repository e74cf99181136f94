"""Integrators of Hamiltonian latent dynamics, as pure functions of the vector field.

``gradient(q, p) -> (dH/dq, dH/dp)`` is all they know of H: no integrator assumes dq/dt = p, and none
keeps state. AC-HGN (docs/achgn.md, eq. 3) uses explicit Euler with the action embedding added to the momenta,
without a dt factor:  q' = q + dt dH/dp,  p' = p - dt dH/dq + force.

Which scheme suits which H (tested on the non-separable H = (1 + q^2) p^2 / 2 + q^2 / 2 in tests/):

- ``euler``: first order, not symplectic; the energy of an oscillator grows by (1 + dt^2) each step.
- ``leapfrog``: Stoermer-Verlet for a *separable* H = T(p) + V(q) (symplectic, second order, reversible). On a
  non-separable H, such as the mechanical |A(q) p|^2 / 2 + V(q), it is none of these: first order, not
  reversible and dissipative.
- ``stormer_verlet``: the generalized Stoermer-Verlet scheme (Hairer, Lubich & Wanner, *Geometric Numerical
  Integration*, 2006, eq. VI.3.4), symplectic and time-reversible for any H; its two implicit stages are
  solved by ``iterations`` fixed-point iterations each (2 x iterations + 2 gradient evaluations per step).
- ``midpoint``: the implicit midpoint rule s' = s + dt J grad H((s + s') / 2), symplectic and time-symmetric
  for any H, solved by ``iterations`` fixed-point iterations from an Euler predictor (iterations + 1
  evaluations; one iteration already gives second order, each more cuts the reversibility defect by dt).

The implicit schemes are exact only as the iterations converge (dt times the Lipschitz constant of grad H
below 1); with few iterations they are explicit Runge-Kutta-like schemes that inherit the order but keep the
symplectic and reversibility properties up to a defect of O(dt^(iterations + 2)).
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

    Symplectic, second order and time-reversible for separable H(q, p) = T(p) + V(q) only. For a
    non-separable H the drift uses dH/dp at (q, p_half), as HGN's public code does, and the scheme is then first
    order, not reversible and not symplectic: use ``stormer_verlet`` or ``midpoint`` there.
    """
    dh_dq, _ = gradient(q, p)
    p_half = p - 0.5 * dt * dh_dq
    _, dh_dp = gradient(q, p_half)
    q_next = q + dt * dh_dp
    dh_dq_next, _ = gradient(q_next, p_half)
    p_next = p_half - 0.5 * dt * dh_dq_next
    return q_next, p_next if force is None else p_next + force


def stormer_verlet_step(
    gradient: Gradient,
    q: th.Tensor,
    p: th.Tensor,
    dt: float | th.Tensor,
    force: th.Tensor | None = None,
    iterations: int = 2,
) -> tuple[th.Tensor, th.Tensor]:
    """Generalized Stoermer-Verlet for any H; ``force`` is added to p after the step.

    p_half = p - dt/2 dH/dq(q, p_half)                              (implicit in p_half)
    q' = q + dt/2 [dH/dp(q, p_half) + dH/dp(q', p_half)]              (implicit in q')
    p' = p_half - dt/2 dH/dq(q', p_half)                             (explicit)

    Each implicit stage takes ``iterations`` fixed-point iterations; for a separable H they converge in one and
    the scheme is :func:`leapfrog_step`.
    """
    p_half = p
    for _ in range(iterations):
        dh_dq, _ = gradient(q, p_half)
        p_half = p - 0.5 * dt * dh_dq
    _, dh_dp = gradient(q, p_half)
    q_next = q + dt * dh_dp
    for _ in range(iterations):
        _, dh_dp_next = gradient(q_next, p_half)
        q_next = q + 0.5 * dt * (dh_dp + dh_dp_next)
    dh_dq_next, _ = gradient(q_next, p_half)
    p_next = p_half - 0.5 * dt * dh_dq_next
    return q_next, p_next if force is None else p_next + force


def midpoint_step(
    gradient: Gradient,
    q: th.Tensor,
    p: th.Tensor,
    dt: float | th.Tensor,
    force: th.Tensor | None = None,
    iterations: int = 1,
) -> tuple[th.Tensor, th.Tensor]:
    """Implicit midpoint for any H, by fixed-point iterations from an explicit Euler predictor; ``force`` is added
    to p after the step.

    (q', p') = (q, p) + dt (dH/dp, -dH/dq) at ((q + q') / 2, (p + p') / 2).
    """
    dh_dq, dh_dp = gradient(q, p)
    q_next, p_next = q + dt * dh_dp, p - dt * dh_dq
    for _ in range(iterations):
        dh_dq, dh_dp = gradient(0.5 * (q + q_next), 0.5 * (p + p_next))
        q_next, p_next = q + dt * dh_dp, p - dt * dh_dq
    return q_next, p_next if force is None else p_next + force


INTEGRATORS: dict[str, Callable[..., tuple[th.Tensor, th.Tensor]]] = {
    "euler": euler_step,
    "leapfrog": leapfrog_step,
    "stormer_verlet": stormer_verlet_step,
    "midpoint": midpoint_step,
}

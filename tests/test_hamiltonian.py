"""The Hamiltonian network's hand-written input gradient against autograd, and the integrators on an oscillator."""

import math

import pytest
import torch as th

from sb3_achgn.world_models import ACTIVATIONS, HamiltonianMLP, autograd_input_gradient, euler_step, leapfrog_step


def network(activation: str, in_dim: int = 6, seed: int = 0) -> HamiltonianMLP:
    th.manual_seed(seed)
    return HamiltonianMLP(in_dim, hidden_sizes=(16, 12), activation=activation).double()


@pytest.mark.parametrize("activation", list(ACTIVATIONS))
def test_input_gradient_equals_autograd(activation):
    net = network(activation)
    x = th.randn(5, 7, 6, dtype=th.float64) * 2.0  # (batch, time, in_dim): any leading shape
    value, grad = net.value_and_gradient(x)
    reference = autograd_input_gradient(net, x)
    assert value.shape == (5, 7) and grad.shape == x.shape
    th.testing.assert_close(value, net(x), rtol=0, atol=1e-12)
    th.testing.assert_close(grad, reference, rtol=0, atol=1e-8)
    th.testing.assert_close(net.gradient(x), grad, rtol=0, atol=0)
    assert grad.abs().max() > 1e-3  # a gradient that is not trivially zero


@pytest.mark.parametrize("activation", list(ACTIVATIONS))
def test_parameter_gradients_through_the_input_gradient_equal_autograd(activation):
    """Training differentiates a loss of dH/dx by the weights: second derivatives of H must agree too."""
    x = th.randn(32, 6, dtype=th.float64)
    target = th.randn(32, 6, dtype=th.float64)

    def parameter_gradients(use_reference: bool) -> list[th.Tensor]:
        net = network(activation)
        grad = autograd_input_gradient(net, x) if use_reference else net.gradient(x)
        loss = ((grad - target) ** 2).sum() + net(x).sum()
        return list(th.autograd.grad(loss, list(net.parameters())))

    for ours, reference in zip(parameter_gradients(False), parameter_gradients(True), strict=True):
        th.testing.assert_close(ours, reference, rtol=0, atol=1e-8)


def test_unsupported_activations_are_refused():
    with pytest.raises(ValueError, match="smooth one: softplus, tanh, silu, sigmoid"):
        HamiltonianMLP(4, activation="relu")
    with pytest.raises(ValueError, match="at least one hidden layer"):
        HamiltonianMLP(4, hidden_sizes=())


def oscillator(q: th.Tensor, p: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """H = (q^2 + p^2) / 2: dH/dq = q, dH/dp = p; the exact flow is a rotation of (q, p)."""
    return q, p


def integrate(step, q0: float, p0: float, dt: float, n: int) -> tuple[th.Tensor, th.Tensor]:
    q, p = th.tensor(q0, dtype=th.float64), th.tensor(p0, dtype=th.float64)
    for _ in range(n):
        q, p = step(oscillator, q, p, dt)
    return q, p


def global_error(step, dt: float, horizon: float = 1.0) -> float:
    q, p = integrate(step, 1.0, 0.0, dt, round(horizon / dt))
    return math.hypot(q.item() - math.cos(horizon), p.item() + math.sin(horizon))


@pytest.mark.parametrize(("step", "order"), [(euler_step, 1), (leapfrog_step, 2)])
def test_order_of_convergence(step, order):
    ratio = global_error(step, 0.01) / global_error(step, 0.005)
    assert ratio == pytest.approx(2**order, rel=0.05)


def test_euler_energy_grows_by_exactly_one_plus_dt_squared_per_step():
    dt, n = 0.05, 200
    q, p = integrate(euler_step, 0.6, -0.8, dt, n)
    assert (q**2 + p**2).item() == pytest.approx((1 + dt**2) ** n, rel=1e-12)


def test_leapfrog_energy_stays_bounded_and_the_step_is_reversible():
    dt = 0.1
    q, p = th.tensor(1.0, dtype=th.float64), th.tensor(0.0, dtype=th.float64)
    energies = []
    for _ in range(20000):
        q, p = leapfrog_step(oscillator, q, p, dt)
        energies.append(0.5 * (q**2 + p**2).item())
    early, late = max(abs(e - 0.5) for e in energies[:1000]), max(abs(e - 0.5) for e in energies[-1000:])
    assert early < dt**2 and late < 1.1 * early  # bounded oscillation of order dt^2, no drift
    for _ in range(20000):
        q, p = leapfrog_step(oscillator, q, p, -dt)
    assert abs(q.item() - 1.0) < 1e-9 and abs(p.item()) < 1e-9


@pytest.mark.parametrize("step", [euler_step, leapfrog_step])
def test_integrators_use_the_vector_field_not_dq_dt_equals_p(step):
    """With H = p^2 / 4 + 3 q (mass 2, constant force), dq/dt = p / 2 and dp/dt = -3; the force adds to p as is."""

    def field(q: th.Tensor, p: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        return th.full_like(q, 3.0), p / 2

    q, p = th.tensor([0.5], dtype=th.float64), th.tensor([2.0], dtype=th.float64)
    q_next, p_next = step(field, q, p, 0.1)
    pushed_q, pushed_p = step(field, q, p, 0.1, force=th.tensor([0.25], dtype=th.float64))
    expected_q = 0.5 + 0.1 * 1.0 if step is euler_step else 0.5 + 0.1 * (2.0 - 0.15) / 2
    assert q_next.item() == pytest.approx(expected_q, abs=1e-15)
    assert p_next.item() == pytest.approx(2.0 - 0.3, abs=1e-15)
    assert pushed_q.item() == q_next.item() and pushed_p.item() == pytest.approx(p_next.item() + 0.25, abs=1e-15)

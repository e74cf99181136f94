"""achgn_coords, AC-HGN in the task's coordinates: exact maps, its Hamiltonian's gradient, the known impulse, time
reversal and energy of its unforced flow, save/load, and a clear error where a task has no coordinates."""

import pytest
import torch as th

from sb3_achgn.data import generate_trajectories
from sb3_achgn.envs import SYSTEMS
from sb3_achgn.world_models import (
    WorldModelUnavailableError,
    autograd_input_gradient,
    load_world_model,
    make_world_model,
    save_world_model,
)


def model(system: str = "cartpole", seed: int = 0, **kwargs):
    th.manual_seed(seed)
    return make_world_model("achgn_coords", system=system, **kwargs).double()


def observations(system: str, n: int = 16) -> th.Tensor:
    data = generate_trajectories(system, 2, n, seed=0)
    return th.tensor(data.observations.reshape(-1, data.observations.shape[-1]), dtype=th.float64)


@pytest.mark.parametrize("system", list(SYSTEMS))
def test_encoding_and_decoding_are_exact_and_the_gradient_is_the_hamiltonians(system):
    net = model(system)
    x = observations(system)
    latent = net.encode(x[:, None])
    th.testing.assert_close(net.decode(latent), x, rtol=0, atol=1e-10)
    n = net.n
    dh_dq, dh_dp = net._gradient(latent[:, :n], latent[:, n:])
    reference = autograd_input_gradient(net.hamiltonian, latent)
    th.testing.assert_close(th.cat([dh_dq, dh_dp], -1), reference, rtol=0, atol=1e-10)


def test_with_a_flat_hamiltonian_a_step_adds_exactly_the_known_impulse():
    """A = 0 and V = 0: H = epsilon |p|^2 / 2, dH/dq = 0, so p' - p is dt tau(a) and nothing else."""
    net = model("cartpole")
    with th.no_grad():
        for parameter in net.hamiltonian_net.parameters():
            parameter.zero_()
    latent = net.encode(observations("cartpole")[:8, None])
    action = th.linspace(-1.5, 1.5, 8, dtype=th.float64)[:, None]  # clipped beyond +-1
    after = net.step(latent, action)
    expected = net.spec.generalized_force(action) * net.dt  # the cart's force, x action_scale, clipped
    th.testing.assert_close(after[:, net.n :] - latent[:, net.n :], expected, rtol=0, atol=1e-12)
    assert expected[:, 1:].abs().max() == 0 and expected[:, 0].abs().max() > 0  # only the cart is pushed


@pytest.mark.parametrize("system", ["pendulum", "acrobot", "acro3bot"])
def test_the_unforced_flow_is_reversible_and_keeps_its_energy(system):
    """Zero action: the learned force vanishes exactly, and the midpoint rule on H leaves H nearly constant over
    400 steps and retraces its path when the momenta are negated."""
    net = model(system, integrator="midpoint")
    latent = net.encode(observations(system, 4)[:6, None])
    zero = th.zeros(len(latent), net.act_dim, dtype=th.float64)
    energy = net.hamiltonian(latent)
    state = latent
    with th.no_grad():
        for _ in range(400):
            state = net.step(state, zero)
        assert th.isfinite(state).all()
        drift = (net.hamiltonian(state) - energy).abs() / (energy.abs() + 1.0)
        assert drift.max() < 1e-2
        one = net.step(latent, zero)
        back = net.step(th.cat([one[:, : net.n], -one[:, net.n :]], -1), zero)
    th.testing.assert_close(back[:, : net.n], latent[:, : net.n], rtol=0, atol=1e-4)
    th.testing.assert_close(-back[:, net.n :], latent[:, net.n :], rtol=1e-5, atol=1e-4)


def test_save_and_load_predict_identically(tmp_path):
    net = make_world_model("achgn_coords", system="acrobot", substeps=2)
    x = observations("acrobot").float()
    net.set_normalization(x, th.rand(len(x), 1) * 2 - 1)
    with th.no_grad():
        net.action_net[-1].weight.normal_()  # a learned force that is not zero
    path = save_world_model(net, tmp_path / "coords.pt")
    again = load_world_model(path, name="achgn_coords", system="acrobot")
    actions = th.rand(5, 6, 1) * 2 - 1
    assert again.substeps == 2
    th.testing.assert_close(again.rollout(x[:5], actions), net.rollout(x[:5], actions), rtol=0, atol=0)


def test_a_task_without_coordinates_is_refused_with_the_models_that_run_anywhere():
    with pytest.raises(WorldModelUnavailableError, match="achgn_coords needs the system's generalized coordinates"):
        make_world_model("achgn_coords", obs_dim=5, act_dim=1, dt=0.05)


@pytest.mark.parametrize("system", ["pendulum", "cart2pole"])
def test_the_rollout_is_the_contracts_step_by_step_one(system):
    """The rollout hands each decoded state on to the next step (step_decoded) instead of decoding it twice: bit for
    bit the contract's encode - step - decode loop, whose step decodes for itself."""
    net = model(system)
    with th.no_grad():
        net.action_net[-1].weight.normal_()  # a learned force that reads the decoded state
    spec = net.spec
    q, q_dot = th.randn(6, spec.n, dtype=th.float64), th.randn(6, spec.n, dtype=th.float64)
    start = spec.generalized_to_obs(q, q_dot)
    actions = th.rand(6, 5, net.act_dim, dtype=th.float64) * 2 - 1
    latent = net.encode(start[:, None])
    expected = [net.decode(latent)]
    for t in range(actions.shape[1]):
        latent = net.step(latent, actions[:, t])
        expected.append(net.decode(latent))
    th.testing.assert_close(net.rollout(start, actions), th.stack(expected, 1), rtol=0, atol=0)


def test_the_configuration_embedding_is_affine_in_the_action_and_blind_to_the_momenta():
    """action_embedding='configuration': F = G(c) a. With a flat H (A = 0, V = 0) and no known force the integrator
    leaves p as it is, so p' - p is F alone: the same at two momenta, doubled by a doubled action, zero at zero."""
    net = model("cart2pole", action_embedding="configuration", known_force=False, shared_trunk=False)
    with th.no_grad():
        for parameter in net.hamiltonian_net.parameters():
            parameter.zero_()
        net.action_net[-1].weight.normal_()
    latent = net.encode(observations("cart2pole")[:6, None])
    other = th.cat([latent[:, : net.n], latent[:, net.n :] + th.randn_like(latent[:, net.n :])], -1)
    action = th.rand(6, net.act_dim, dtype=th.float64) * 2 - 1

    def push(state, a):
        return net.step(state, a)[:, net.n :] - state[:, net.n :]

    assert push(latent, action).abs().min() > 0
    th.testing.assert_close(push(other, action), push(latent, action), rtol=0, atol=1e-12)
    th.testing.assert_close(push(latent, 2 * action), 2 * push(latent, action), rtol=0, atol=1e-12)
    th.testing.assert_close(push(latent, 0 * action), th.zeros_like(action.expand(-1, net.n)), rtol=0, atol=0)


def test_without_an_embedding_the_step_is_the_known_force_alone():
    """action_embedding='none' steps as the default form does at initialisation (its learned force is zero there),
    on the same Hamiltonian; with known_force=False too the action would do nothing, which is refused."""
    with_force, without = model("acrobot"), model("acrobot", action_embedding="none")
    without.hamiltonian_net.load_state_dict(with_force.hamiltonian_net.state_dict())
    start = observations("acrobot")[:5]
    actions = th.rand(5, 7, 1, dtype=th.float64) * 2 - 1
    th.testing.assert_close(without.rollout(start, actions), with_force.rollout(start, actions), rtol=0, atol=0)
    assert without.action_net is None
    with pytest.raises(ValueError, match="leaves the action no effect"):
        model("acrobot", action_embedding="none", known_force=False)
    with pytest.raises(ValueError, match="Unknown action_embedding 'affine'; valid: state, configuration, none"):
        model("acrobot", action_embedding="affine")


def test_the_embedding_and_the_trunks_survive_save_and_load(tmp_path):
    net = make_world_model("achgn_coords", system="cartpole", action_embedding="configuration", shared_trunk=False)
    with th.no_grad():
        net.action_net[-1].weight.normal_()
    again = load_world_model(save_world_model(net, tmp_path / "coords.pt"), name="achgn_coords", system="cartpole")
    assert (again.action_embedding, again.hamiltonian_net.potential is not None) == ("configuration", True)
    start, actions = observations("cartpole")[:4].float(), th.rand(4, 6, 1) * 2 - 1
    th.testing.assert_close(again.rollout(start, actions), net.rollout(start, actions), rtol=0, atol=0)

"""AC-HGN with the time-reversal symmetry built in (``time_reversal=True``): exact properties on tiny models."""

import gymnasium as gym
import pytest
import torch as th

from sb3_achgn.dyna import ACHGNDyna
from sb3_achgn.envs.task_functions import task_functions
from sb3_achgn.world_models import (
    WorldModelEnsemble,
    WorldModelUnavailableError,
    autograd_input_gradient,
    load_world_model,
    make_world_model,
    save_world_model,
)

SMALL = {"hidden_sizes": (16, 16), "hamiltonian_sizes": (16, 16), "latent_dim": 3}
NAMES = ["achgn", "achgn_star", "achgn_paper", "hgn", "inp_hgn"]


def build(name: str = "achgn", system: str = "cart2pole", seed: int = 0, **kwargs):
    """cart2pole: a cart position, two angles as cos/sin and three velocities, with statistics of non-zero mean (so
    that negating a velocity is not negating its normalized value)."""
    th.manual_seed(seed)
    model = make_world_model(name, system=system, **{**SMALL, "time_reversal": True, **kwargs}).double()
    generator = th.Generator().manual_seed(seed + 1)
    observations = th.randn(64, model.obs_dim, generator=generator, dtype=th.float64)
    actions = th.rand(64, model.act_dim, generator=generator, dtype=th.float64) * 2 - 1
    model.set_normalization(observations * 2 + 1, actions * 0.5 + 0.3)
    return model


def observations(model, n: int = 9, seed: int = 3) -> th.Tensor:
    return th.randn(n, model.obs_dim, generator=th.Generator().manual_seed(seed), dtype=th.float64) * 2 + 1


def test_the_reversed_observation_negates_exactly_the_velocities():
    model = build()
    assert model.reversal_signs.tolist() == [1, 1, 1, 1, 1, -1, -1, -1]  # x, cos/sin of two angles, 3 velocities
    x = observations(model)
    reversed_raw = model.denormalize_obs(model.reverse_observation(model.normalize_obs(x)))
    th.testing.assert_close(reversed_raw, x * model.reversal_signs, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_encoder_decoder_and_hamiltonian_are_symmetric(name):
    """encode(R x) = (q, -p), decode(q, -p) = R decode(q, p), H(q, -p) = H(q, p): a motion and its mirror image
    (velocities negated) get one H."""
    model = build(name)
    model.eval()
    x = observations(model)
    latent = model.encode(x)
    th.testing.assert_close(model.encode(x * model.reversal_signs), model.reverse_latent(latent), rtol=0, atol=1e-12)
    th.testing.assert_close(
        model.decode(model.reverse_latent(latent)), model.decode(latent) * model.reversal_signs, rtol=0, atol=1e-12
    )
    th.testing.assert_close(
        model.hamiltonian(model.reverse_latent(latent)), model.hamiltonian(latent), rtol=0, atol=1e-12
    )
    # and the symmetry is not trivial: H does depend on p, the encoder's p on the velocities
    assert (model.hamiltonian(latent + 0.3) - model.hamiltonian(latent)).abs().max() > 1e-6
    assert latent[:, model.latent_dim :].abs().max() > 1e-3


@pytest.mark.parametrize("form", ["zero_force", "paper", "affine", "configuration"])
def test_the_action_force_is_even_under_time_reversal(form):
    model = build(action_embedding=form)
    x = model.normalize_obs(observations(model))
    action = th.rand(len(x), model.act_dim, dtype=th.float64)
    force = model.force(x, action)
    th.testing.assert_close(model.force(model.reverse_observation(x), action), force, rtol=0, atol=1e-12)
    if form != "paper":  # and still exactly zero at the zero action
        zero = th.zeros_like(action)
        assert th.equal(model.force(x, zero), th.zeros(len(x), model.latent_dim, dtype=th.float64))


@pytest.mark.parametrize("name", ["achgn", "inp_hgn"])
def test_the_step_is_moved_by_the_symmetric_hamiltonian(name):
    """Euler at zero action: q' - q = dt dH/dp, p' - p = -dt dH/dq with H = model.hamiltonian (the symmetric one),
    its gradient by autograd against the step's hand-written one."""
    model = build(name, action_embedding="zero_force")
    latent = th.randn(7, 2 * model.latent_dim, dtype=th.float64)
    zero = th.zeros(7, model.act_dim, dtype=th.float64)
    gradient = autograd_input_gradient(model.hamiltonian, latent)
    n, dt = model.latent_dim, model.time_step
    expected = th.cat([latent[:, :n] + dt * gradient[:, n:], latent[:, n:] - dt * gradient[:, :n]], -1)
    th.testing.assert_close(model.step(latent, zero), expected, rtol=0, atol=1e-12)


def test_it_needs_the_observation_layout_and_one_frame():
    with pytest.raises(ValueError, match="system="):
        make_world_model("achgn", obs_dim=3, act_dim=1, dt=0.05, time_reversal=True)
    with pytest.raises(ValueError, match="n_encoder_frames=1"):
        make_world_model("achgn", system="pendulum", time_reversal=True, n_encoder_frames=2)


def test_without_it_the_model_has_the_same_tensors_as_before():
    """Checkpoints saved before the option existed keep loading: no new buffer unless it is switched on."""
    plain = make_world_model("achgn", system="pendulum", **SMALL)
    assert "reversal_signs" not in plain.state_dict()
    assert "reversal_signs" in make_world_model("achgn", system="pendulum", time_reversal=True, **SMALL).state_dict()


def test_a_checkpoint_rebuilds_the_symmetric_model(tmp_path):
    model = build(system="pendulum").float()  # checkpoints hold float32 tensors
    model.eval()
    x, actions = observations(model, 5)[:, None].float(), th.rand(5, 6, model.act_dim)
    save_world_model(model, tmp_path / "model.pt")
    again = load_world_model(tmp_path / "model.pt")
    again.eval()
    assert again.time_reversal
    th.testing.assert_close(again.rollout(x, actions), model.rollout(x, actions), rtol=0, atol=0)


def test_an_ensemble_of_symmetric_members_is_symmetric():
    th.manual_seed(0)
    ensemble = WorldModelEnsemble("achgn", 3, 2, system="pendulum", seed=0, time_reversal=True, **SMALL)
    ensemble.eval()
    x = th.randn(6, ensemble.obs_dim) + 0.5
    signs = th.tensor([1.0, 1.0, -1.0])
    latent, mirrored = ensemble.encode(x[:, None]), ensemble.encode((x * signs)[:, None])
    for index in range(3):
        member = make_world_model("achgn", system="pendulum", time_reversal=True, **SMALL)
        member.load_state_dict(ensemble.member_state_dict(index))
        member.eval()
        d = latent.shape[1] // 3
        th.testing.assert_close(latent[:, index * d : (index + 1) * d], member.encode(x), rtol=0, atol=1e-6)
        th.testing.assert_close(
            mirrored[:, index * d : (index + 1) * d], member.reverse_latent(member.encode(x)), rtol=0, atol=1e-6
        )


def test_the_mechanical_hamiltonian_is_a_kinetic_plus_a_potential_energy():
    """H(q, p) = |A(q) p|^2 / 2 + V(q): even in p, its excess over V(q) = H(q, 0) a quadratic form in p (so
    H(q, 2p) - V = 4 (H(q, p) - V) >= 0), and its gradient is the one that moves the step."""
    model = build(hamiltonian_form="mechanical", time_reversal=False, action_embedding="zero_force")
    n = model.latent_dim
    latent = th.randn(7, 2 * n, dtype=th.float64)
    q, p = latent[:, :n], latent[:, n:]
    potential = model.hamiltonian(th.cat([q, th.zeros_like(p)], -1))
    kinetic = model.hamiltonian(latent) - potential
    assert (kinetic >= 0).all() and kinetic.max() > 1e-6
    th.testing.assert_close(model.hamiltonian(th.cat([q, 2 * p], -1)) - potential, 4 * kinetic, rtol=1e-9, atol=1e-12)
    th.testing.assert_close(model.hamiltonian(th.cat([q, -p], -1)), model.hamiltonian(latent), rtol=0, atol=1e-12)
    gradient = autograd_input_gradient(model.hamiltonian, latent)
    zero = th.zeros(7, model.act_dim, dtype=th.float64)
    expected = th.cat([q + model.time_step * gradient[:, n:], p - model.time_step * gradient[:, :n]], -1)
    th.testing.assert_close(model.step(latent, zero), expected, rtol=0, atol=1e-12)


def test_unknown_hamiltonian_forms_name_the_valid_ones():
    with pytest.raises(ValueError, match="'mlp' or 'mechanical'"):
        make_world_model("achgn", system="pendulum", hamiltonian_form="separable")


def test_a_gymnasium_task_with_coordinates_gives_the_observation_layout(tmp_path):
    """Pendulum-v1 is no sb3_achgn system, but its observation is (cos, sin, speed): ``achgn_mech`` (time reversal
    on) takes its layout from the task's coordinates, from an env as in a Dyna, and a checkpoint rebuilds it."""
    env = gym.make("Pendulum-v1")
    model = make_world_model("achgn_mech", env=env, **SMALL)
    assert model.physics_spec is task_functions("Pendulum-v1").coordinates
    assert model.reversal_signs.tolist() == [1, 1, -1] and model.dt == 0.05
    model.eval()
    x = th.randn(5, 3, generator=th.Generator().manual_seed(0))
    th.testing.assert_close(model.encode(x * model.reversal_signs), model.reverse_latent(model.encode(x)))
    save_world_model(model, tmp_path / "model.pt")
    again = load_world_model(tmp_path / "model.pt")
    again.eval()
    actions = th.rand(5, 4, 1, generator=th.Generator().manual_seed(1)) * 2 - 1
    th.testing.assert_close(again.rollout(x[:, None], actions), model.rollout(x[:, None], actions), rtol=0, atol=0)
    dyna = ACHGNDyna(
        "MlpPolicy", "Pendulum-v1", world_model="achgn_mech", world_model_kwargs=SMALL, ensemble_size=2, n_elites=1
    )
    assert dyna.world_model.physics_spec is task_functions("Pendulum-v1").coordinates
    with pytest.raises(WorldModelUnavailableError, match="Pendulum-v1"):  # a task without coordinates
        make_world_model("achgn_mech", env=gym.make("Swimmer-v5"), **SMALL)
    assert make_world_model("achgn", env=env, **SMALL).physics_spec is None  # no time reversal: no spec needed

"""The mechanical AC-HGN (``achgn_mech``) as registered: its unforced flow on the chains, save/load, and the Dyna
with its default, vectorised ensemble."""

import pytest
import torch as th

from sb3_achgn.data import generate_trajectories
from sb3_achgn.dreamer import ACHGNDreamer
from sb3_achgn.dyna import ACHGNDyna
from sb3_achgn.world_models import WorldModelEnsemble, load_world_model, make_world_model, save_world_model
from sb3_achgn.world_models.registry import COORDINATE_KEYWORDS


def unforced_drift(system: str, integrator: str, steps: int = 1000) -> tuple[bool, float]:
    """Whether 1000 unforced steps stay finite, and the largest relative change of the learned H over them."""
    th.manual_seed(0)
    # time_scale 3: a flow three times faster than at initialisation, as a trained model's can be
    model = make_world_model("achgn_mech", system=system, integrator=integrator, time_scale=3.0).double()
    data = generate_trajectories(system, 2, 30, seed=0, initial_states="whole_range")
    x = th.tensor(data.observations.reshape(-1, data.observations.shape[-1]), dtype=th.float64)
    model.set_normalization(x, th.zeros(len(x), model.act_dim, dtype=th.float64))
    with th.no_grad():
        latent = model.encode(x[::5, None])
        start = model.hamiltonian(latent)
        zero = th.zeros(len(latent), model.act_dim, dtype=th.float64)
        for _ in range(steps):
            latent = model.step(latent, zero)
        drift = ((model.hamiltonian(latent) - start).abs() / (start.abs() + 1.0)).max().item()
    return bool(th.isfinite(latent).all()), drift


@pytest.mark.parametrize("system", ["acrobot", "cart3pole", "acro3bot"])
def test_the_registered_integrator_keeps_a_long_unforced_rollout_finite_and_its_energy(system):
    """The midpoint rule that ``achgn_mech`` runs with keeps H to 1e-3 over 1000 steps of the chains' flow (1e-6 to
    2e-5 measured), where explicit Euler (the paper's scheme, and ``achgn_mech``'s before) changes it by 0.3 to 2 %,
    over a hundred times as much."""
    assert make_world_model("achgn_mech", system=system).integrator == "midpoint"
    finite, drift = unforced_drift(system, "midpoint")
    assert finite and drift < 1e-3
    finite, euler_drift = unforced_drift(system, "euler")
    assert euler_drift > 100 * drift


def test_the_mechanical_form_saves_and_loads(tmp_path):
    model = make_world_model("achgn_mech", system="cartpole", hidden_sizes=(32, 32), hamiltonian_sizes=(32, 32))
    data = generate_trajectories("cartpole", 2, 20, seed=0)
    x = th.tensor(data.observations, dtype=th.float32)
    actions = th.tensor(data.actions[:, :8], dtype=th.float32)
    model.set_normalization(x.reshape(-1, x.shape[-1]), actions.reshape(-1, 1))
    path = save_world_model(model, tmp_path / "mech.pt")
    again = load_world_model(path, name="achgn_mech", system="cartpole")
    assert again.hamiltonian_net.potential_out is not None and again.integrator == "midpoint"
    th.testing.assert_close(again.rollout(x[:, 0], actions), model.rollout(x[:, 0], actions), rtol=0, atol=0)


@pytest.mark.parametrize("system", ["pendulum", "cartpole", "acro3bot"])
def test_the_registered_action_force_is_blind_to_the_velocities(system):
    """``achgn_mech`` pushes as a mechanical system's actuators do: F = G(c) a with c the configuration entries, so
    changing every velocity entry of an observation leaves the force unchanged, and changing a position does not."""
    model = make_world_model("achgn_mech", system=system).double()
    velocities = [i for i, entry in enumerate(model.physics_spec.observation_layout) if entry.kind == "velocity"]
    th.manual_seed(0)
    x, action = th.randn(8, model.obs_dim, dtype=th.float64), th.randn(8, model.act_dim, dtype=th.float64)
    moved = x.clone()
    moved[:, velocities] += th.randn(8, len(velocities), dtype=th.float64)
    th.testing.assert_close(model.force(moved, action), model.force(x, action), rtol=0, atol=0)
    shifted = x.clone()
    shifted[:, model.configuration_entries[0]] += 1.0
    assert not th.allclose(model.force(shifted, action), model.force(x, action))


def test_an_archive_of_the_earlier_mechanical_form_loads_as_that_form(tmp_path):
    """``achgn_mech`` was registered with the zero-force embedding and a 128-128 H before the configuration force;
    a checkpoint keeps every constructor keyword, so one saved then rebuilds that form, not today's preset."""
    earlier = make_world_model(
        "achgn_mech", system="pendulum", action_embedding="zero_force", hamiltonian_sizes=(128, 128)
    )
    data = generate_trajectories("pendulum", 2, 20, seed=0)
    x, actions = th.tensor(data.observations, dtype=th.float32), th.tensor(data.actions[:, :8], dtype=th.float32)
    earlier.set_normalization(x.reshape(-1, x.shape[-1]), actions.reshape(-1, 1))
    again = load_world_model(save_world_model(earlier, tmp_path / "earlier.pt"), name="achgn_mech", system="pendulum")
    today = make_world_model("achgn_mech", system="pendulum")
    assert (today.action_embedding_form, today.config["kwargs"]["hamiltonian_sizes"]) == ("configuration", [96, 96])
    assert (again.action_embedding_form, again.config["kwargs"]["hamiltonian_sizes"]) == ("zero_force", [128, 128])
    th.testing.assert_close(again.rollout(x[:, 0], actions), earlier.rollout(x[:, 0], actions), rtol=0, atol=0)


@pytest.mark.parametrize("world_model", ["achgn_mech", "achgn_coords"])
def test_the_dyna_refits_and_imagines_with_its_default_ensemble(world_model):
    """``ACHGNDyna("MlpPolicy", "Pendulum-v1", world_model="achgn_mech")`` once crashed at its first refit: the
    ensemble's vmap met autograd's input gradient. Default ensemble size, Pendulum-v1's coordinates."""
    agent = ACHGNDyna(
        "MlpPolicy", "Pendulum-v1", world_model=world_model, learning_starts=50, model_learning_starts=100,
        model_train_freq=100, model_gradient_steps=5, model_window=4, model_batch_size=16, rollout_freq=50,
        rollout_horizon=2, branches_per_step=1, imagined_buffer_steps=200, policy_kwargs={"net_arch": [32, 32]},
        world_model_kwargs={"hamiltonian_sizes": (32, 32), "hidden_sizes": (32, 32)}, gradient_steps=1, batch_size=32,
        seed=0,
    )  # fmt: skip
    assert isinstance(agent.world_model, WorldModelEnsemble) and agent.ensemble_size > 1
    agent.learn(150)
    assert agent.last_refit is not None and agent.last_refit.steps == 5
    assert agent.imagined_buffer.size() > 0


SMALL_AGENT = {"learning_starts": 10, "policy_kwargs": {"net_arch": [16, 16]}, "seed": 0}


def test_the_default_world_model_is_ac_hgn_in_coordinates_where_the_task_has_them(tmp_path, capsys):
    agent = ACHGNDyna("MlpPolicy", "Pendulum-v1", verbose=1, **SMALL_AGENT)
    assert agent.world_model_name == "achgn_coords" and agent.world_model.members.name == "achgn_coords"
    assert agent.world_model_kwargs == COORDINATE_KEYWORDS
    assert COORDINATE_KEYWORDS == {"action_embedding": "configuration", "shared_trunk": False}
    member = agent.world_model.members
    assert member.action_embedding == "configuration" and member.hamiltonian_net.potential is not None  # own V net
    assert "world model 'achgn_coords': AC-HGN in the task's coordinates, with {'action_embedding'" in (
        capsys.readouterr().out
    )
    agent.save(tmp_path / "agent")
    loaded = ACHGNDyna.load(tmp_path / "agent")
    assert loaded.world_model_name == "achgn_coords" and not loaded._world_model_default
    assert loaded.world_model.members.action_embedding == "configuration"
    # A named model is built as named: the registry's achgn is the AC-HGN that learns its phase space.
    assert ACHGNDyna("MlpPolicy", "pendulum", world_model="achgn", **SMALL_AGENT).world_model_name == "achgn"


def test_the_ensemble_is_mbpos_unless_the_model_cannot_be_one_and_a_size_given_is_kept():
    from sb3_achgn.world_models.coordinate_hgn import CoordinateHamiltonianNetwork

    default = ACHGNDyna("MlpPolicy", "Pendulum-v1", **SMALL_AGENT)  # the default world model: MBPO's ensemble
    assert (default.ensemble_size, default.n_elites) == (7, 5) and default.world_model.ensemble_size == 7
    three = ACHGNDyna("MlpPolicy", "Pendulum-v1", ensemble_size=3, **SMALL_AGENT)  # n_elites follows: all three
    assert (three.ensemble_size, three.n_elites) == (3, 3) and three.world_model.n_elites == 3
    one = ACHGNDyna("MlpPolicy", "Pendulum-v1", ensemble_size=1, **SMALL_AGENT)
    assert one.n_elites == 1 and not isinstance(one.world_model, WorldModelEnsemble)
    with pytest.raises(ValueError, match=r"n_elites must be in \[1, ensemble_size=2\], got 3"):
        ACHGNDyna("MlpPolicy", "Pendulum-v1", ensemble_size=2, n_elites=3, **SMALL_AGENT)
    with pytest.raises(ValueError, match="ensemble_size must be an integer of at least 1, got 0"):
        ACHGNDyna("MlpPolicy", "Pendulum-v1", ensemble_size=0, **SMALL_AGENT)
    # a class cannot be an ensemble: left to the default it is one model, not an error
    own = ACHGNDyna("MlpPolicy", "Pendulum-v1", world_model=CoordinateHamiltonianNetwork, **SMALL_AGENT)
    assert (own.ensemble_size, own.n_elites) == (1, 1) and isinstance(own.world_model, CoordinateHamiltonianNetwork)


def test_without_coordinates_the_default_falls_back_to_the_latent_ac_hgn_and_says_why():
    with pytest.warns(UserWarning, match=r"'achgn', AC-HGN with a learned phase space: the task has no coordinates"):
        agent = ACHGNDyna("MlpPolicy", "Swimmer-v5", **SMALL_AGENT)
    assert agent.world_model_name == "achgn"
    kwargs = {"latent_dim": 4}  # a latent AC-HGN's keyword: the coordinate form cannot take it
    with pytest.warns(UserWarning, match=r"world_model_kwargs \['latent_dim'\] are not 'achgn_coords''s"):
        agent = ACHGNDyna("MlpPolicy", "pendulum", world_model_kwargs=kwargs, **SMALL_AGENT)
    assert agent.world_model_name == "achgn" and agent.world_model.members.latent_dim == 4


def test_on_a_system_with_a_cart_the_default_is_ac_hgn_in_coordinates_with_a_higher_floor(tmp_path, capsys):
    agent = ACHGNDyna("MlpPolicy", "cartpole", verbose=1, **SMALL_AGENT)
    assert agent.world_model_name == "achgn_coords"
    assert agent.world_model_kwargs == {**COORDINATE_KEYWORDS, "metric_floor": 0.01}
    assert agent.world_model.members.hamiltonian_net.metric_floor == 0.01
    assert "'shared_trunk': False, 'metric_floor': 0.01} (a cart)" in capsys.readouterr().out
    agent.save(tmp_path / "agent")
    assert ACHGNDyna.load(tmp_path / "agent").world_model.members.hamiltonian_net.metric_floor == 0.01
    mine = ACHGNDyna("MlpPolicy", "cartpole", world_model_kwargs={"metric_floor": 0.1}, **SMALL_AGENT)
    assert mine.world_model.members.hamiltonian_net.metric_floor == 0.1  # the caller's keyword over the default's
    no_cart = ACHGNDyna("MlpPolicy", "pendulum", **SMALL_AGENT)
    assert no_cart.world_model.members.hamiltonian_net.metric_floor == 1e-3
    assert no_cart.world_model_kwargs == COORDINATE_KEYWORDS


def test_on_a_mujoco_task_with_a_layout_the_default_is_the_mechanical_ac_hgn(capsys):
    agent = ACHGNDyna("MlpPolicy", "InvertedPendulum-v5", verbose=1, **SMALL_AGENT)
    assert agent.world_model_name == "achgn_mech" and agent.world_model.members.integrator == "midpoint"
    assert agent.world_model_kwargs == {}
    assert "world model 'achgn_mech': the mechanical AC-HGN (a MuJoCo task's layout" in capsys.readouterr().out


def dreamer_keywords() -> dict:
    """SMALL_AGENT's values afresh: SB3 writes SAC's keys (``use_sde``) into the policy_kwargs it is given."""
    return {"learning_starts": 10, "policy_kwargs": {"net_arch": [16, 16]}, "seed": 0}


def test_the_dreamers_default_is_chosen_as_the_dynas(tmp_path):
    agent = ACHGNDreamer("MlpPolicy", "pendulum", **dreamer_keywords())
    assert agent.world_model_name == "achgn_coords" and agent.world_model.name == "achgn_coords"
    agent.save(tmp_path / "dreamer")
    assert ACHGNDreamer.load(tmp_path / "dreamer").world_model_name == "achgn_coords"
    cart = ACHGNDreamer("MlpPolicy", "cartpole", **dreamer_keywords())
    assert cart.world_model_kwargs == {**COORDINATE_KEYWORDS, "metric_floor": 0.01}
    with pytest.warns(UserWarning, match="the task has no coordinates"):
        assert ACHGNDreamer("MlpPolicy", "Swimmer-v5", **dreamer_keywords()).world_model_name == "achgn"

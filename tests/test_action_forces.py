"""AC-HGN's action forces, its Hamiltonian and delta decoding: exact properties on tiny untrained models."""

import pytest
import torch as th

from sb3_achgn.world_models import autograd_input_gradient, make_world_model
from sb3_achgn.world_models.hgn import ACTION_EMBEDDINGS

SMALL = {"hidden_sizes": (16, 16), "hamiltonian_sizes": (16, 16), "latent_dim": 3}


def build(name: str = "achgn", system: str = "cart3pole", seed: int = 0, **kwargs):
    """cart3pole: two actions, so the affine form's gain matrix is not a vector."""
    th.manual_seed(seed)
    sizes = SMALL if name.startswith(("achgn", "hgn", "inp_hgn")) else {}
    model = make_world_model(name, system=system, **{**sizes, **kwargs}).double()
    generator = th.Generator().manual_seed(seed + 1)
    observations = th.randn(64, model.obs_dim, generator=generator, dtype=th.float64)
    actions = th.rand(64, model.act_dim, generator=generator, dtype=th.float64) * 2 - 1
    # Action statistics with a non-zero mean, so normalize_act(0) != 0 and "zero action" is not trivially zero input.
    model.set_normalization(observations * 2 + 1, actions * 0.5 + 0.3)
    return model


@pytest.mark.parametrize("form", ["zero_force", "affine", "configuration"])
def test_force_is_exactly_zero_at_zero_action(form):
    model = build(action_embedding=form)
    x = th.randn(9, model.obs_dim, dtype=th.float64)
    zero = th.zeros(9, model.act_dim, dtype=th.float64)
    assert th.equal(model.force(x, zero), th.zeros(9, model.latent_dim, dtype=th.float64))
    assert model.force(x, zero + 0.5).abs().max() > 1e-4


def test_paper_force_does_not_vanish_at_zero_action():
    model = build(action_embedding="paper")
    x = th.randn(9, model.obs_dim, dtype=th.float64)
    assert model.force(x, th.zeros(9, model.act_dim, dtype=th.float64)).abs().min() > 0


def test_affine_force_is_linear_in_the_action():
    model = build(action_embedding="affine")
    x = th.randn(5, model.obs_dim, dtype=th.float64)
    a, b = th.rand(5, model.act_dim, dtype=th.float64), th.rand(5, model.act_dim, dtype=th.float64)
    th.testing.assert_close(model.force(x, 2 * a - 3 * b), 2 * model.force(x, a) - 3 * model.force(x, b))


@pytest.mark.parametrize("time_reversal", [False, True])
def test_the_configuration_force_is_the_affine_force_of_the_configuration_entries(time_reversal):
    """F = G(c) a with c every entry but the velocities: the same gain network fed the observation with its
    velocities zeroed out gives the affine form's F whatever the velocities are (so F is blind to them), and no
    mirrored pass changes it under time reversal."""
    model = build(action_embedding="configuration", time_reversal=time_reversal)
    velocities = [i for i, entry in enumerate(model.physics_spec.observation_layout) if entry.kind == "velocity"]
    assert model.configuration_entries.tolist() == [i for i in range(model.obs_dim) if i not in velocities]
    assert "configuration_entries" not in model.state_dict()  # rebuilt from the layout: checkpoints hold no index
    x = th.randn(7, model.obs_dim, dtype=th.float64)
    a, b = th.rand(7, model.act_dim, dtype=th.float64), th.rand(7, model.act_dim, dtype=th.float64)
    moved = x.clone()
    moved[:, velocities] += th.randn(7, len(velocities), dtype=th.float64)
    assert th.equal(model.force(moved, a), model.force(x, a))
    th.testing.assert_close(model.force(x, 2 * a - 3 * b), 2 * model.force(x, a) - 3 * model.force(x, b))
    gain = model.action_net(x[:, model.configuration_entries]).unflatten(-1, (model.latent_dim, model.act_dim))
    expected = (gain @ (a / model.act_std)[..., None]).squeeze(-1)
    th.testing.assert_close(model.force(x, a), expected, rtol=0, atol=1e-12)
    assert model.force(x, a).abs().min() > 0  # and it is not trivially zero


def test_the_configuration_force_needs_the_layout_and_an_action_embedding():
    with pytest.raises(ValueError, match=r"PhysicsSpec.*system="):
        make_world_model("achgn", obs_dim=3, act_dim=1, dt=0.05, action_embedding="configuration")
    with pytest.raises(ValueError, match="action_mode='embedding'"):
        make_world_model("achgn", system="pendulum", action_embedding="configuration", action_mode="none")


def test_zero_force_is_the_paper_embedding_minus_its_value_at_zero():
    zero_force, paper = build(action_embedding="zero_force"), build(action_embedding="paper")
    paper.load_state_dict(zero_force.state_dict())  # the same A_zeta network
    x = th.randn(6, zero_force.obs_dim, dtype=th.float64)
    a = th.rand(6, zero_force.act_dim, dtype=th.float64)
    expected = paper.force(x, a) - paper.force(x, th.zeros_like(a))
    th.testing.assert_close(zero_force.force(x, a), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["achgn", "achgn_star", "hgn", "inp_hgn"])
def test_hamiltonian_is_the_function_that_moves_the_state(name):
    """Euler: q' - q = dt dH/dp and p' - p = -dt dH/dq + F(x, a), with H = model.hamiltonian."""
    model = build(name)
    latent = th.randn(7, 2 * model.latent_dim, dtype=th.float64)
    assert model.hamiltonian(latent).shape == (7,)
    grad = autograd_input_gradient(model.hamiltonian, latent)
    dh_dq, dh_dp = grad.split(model.latent_dim, -1)
    if name == "inp_hgn":
        action = th.zeros(7, model.act_dim, dtype=th.float64)  # INP-HGN's H(q, p, a) is taken at a = 0
    else:
        action = th.rand(7, model.act_dim, dtype=th.float64) * 2 - 1  # the action force acts on p only
    q, p = latent.split(model.latent_dim, -1)
    q_next, p_next = model.step(latent, action).split(model.latent_dim, -1)
    dt = model.time_step
    th.testing.assert_close(q_next - q, dt * dh_dp)
    force = model.force(model.decoder(latent), action)
    th.testing.assert_close(p_next - p, -dt * dh_dq + (0 if force is None else force))


@pytest.mark.parametrize("name", ["achgn", "hgn"])
def test_delta_decoding_is_absolute_decoding_plus_the_round_trip_offset(name):
    delta, absolute = build(name, decoding="delta"), build(name, decoding="absolute")
    absolute.load_state_dict(delta.state_dict())
    x0 = th.randn(5, delta.obs_dim, dtype=th.float64)
    actions = th.rand(5, 6, delta.act_dim, dtype=th.float64) * 2 - 1
    offset = x0 - delta.decode(delta.encode(x0[:, None]))
    th.testing.assert_close(delta.decoding_offset(x0, delta.encode(x0[:, None])), offset)
    predicted = delta.rollout(x0, actions)
    th.testing.assert_close(predicted, absolute.rollout(x0, actions) + offset[:, None], rtol=0, atol=1e-12)
    th.testing.assert_close(predicted[:, 0], x0, rtol=0, atol=1e-12)  # the branch point is predicted exactly
    # The generic contract's rollout (encode, step, decode + offset) agrees with the model's own fast one.
    generic = super(type(delta), delta).rollout(x0, actions)
    th.testing.assert_close(generic, predicted, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["dnn_residual", "lnn"])
def test_models_that_decode_exactly_have_no_offset(name):
    model = build(name, system="pendulum")
    x0 = th.randn(4, model.obs_dim, dtype=th.float64)
    x0[:, :2] = th.nn.functional.normalize(x0[:, :2], dim=-1)  # (cos q, sin q) on the circle, as the LNN reads it
    offset = model.decoding_offset(x0, model.encode(x0[:, None]))
    assert th.equal(offset, th.zeros_like(offset))


def test_paper_rows_are_registered_in_the_paper_form():
    for name in ("achgn_paper", "achgn_star_paper"):
        model = make_world_model(name, system="pendulum", **SMALL)
        assert (model.action_embedding_form, model.decoding) == ("paper", "absolute")
        assert model.config["name"] == name
    default = make_world_model("achgn", system="pendulum", **SMALL)
    assert (default.action_embedding_form, default.decoding) == ("zero_force", "delta")
    assert set(ACTION_EMBEDDINGS) == {"paper", "zero_force", "affine", "configuration"}


@pytest.mark.parametrize(
    ("keyword", "value", "message"),
    [("action_embedding", "gravity", "action_embedding must be one of"), ("decoding", "relative", "decoding must be")],
)
def test_bad_keywords_name_the_valid_values(keyword, value, message):
    with pytest.raises(ValueError, match=message):
        make_world_model("achgn", system="pendulum", **{keyword: value})

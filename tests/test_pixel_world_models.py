"""Pixel world models: shapes through encoder, step and decoder, the rollout's alignment, the physics of the latent
step against a reference computed here, save/load, and clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_achgn.world_models import (
    CheckpointMismatchError,
    WorldModelTrainer,
    autograd_input_gradient,
    load_world_model,
    save_world_model,
)
from sb3_achgn.world_models.pixels import (
    PIXEL_WORLD_MODELS,
    frames_to_observations,
    make_pixel_world_model,
    observations_to_frames,
)

SIZE = 16


def _model(name: str, **kwargs):
    th.manual_seed(0)
    return make_pixel_world_model(name, system="pendulum", frame_size=SIZE, conv_width=8, hidden_size=32, **kwargs)


def _window(batch: int = 3, steps: int = 5, act_dim: int = 1, seed: int = 0) -> tuple[th.Tensor, th.Tensor]:
    generator = th.Generator().manual_seed(seed)
    observations = th.rand(batch, steps + 1, SIZE * SIZE * 3, generator=generator)
    actions = th.rand(batch, steps, act_dim, generator=generator) * 2 - 1
    return observations, actions


@pytest.mark.parametrize("name", list(PIXEL_WORLD_MODELS))
def test_shapes_through_encoder_step_decoder_and_rollout(name: str) -> None:
    model = _model(name)
    observations, actions = _window()
    latent = model.encode(observations[:, :3])
    assert latent.shape == (3, 2 * model.latent_dim)
    assert model.step(latent, actions[:, 0]).shape == latent.shape
    frame = model.decode(latent)
    assert frame.shape == (3, SIZE * SIZE * 3)
    assert float(frame.detach().min()) >= 0.0 and float(frame.detach().max()) <= 1.0
    rollout = model.rollout(observations, actions)
    assert rollout.shape == observations.shape
    # The first k - 1 entries are the seed frames as given; entry k - 1 is the decoded seed state.
    assert th.equal(rollout[:, :2], observations[:, :2])
    assert th.allclose(rollout[:, 2], frame, atol=1e-6)


def test_hamiltonian_step_is_euler_on_the_learned_h_with_a_force_that_vanishes_at_zero_action() -> None:
    model = _model("pixel_achgn").double()
    latent = th.randn(4, 2 * model.latent_dim, dtype=th.float64)
    n = model.latent_dim
    grad = autograd_input_gradient(model.hamiltonian_net, latent)  # the reference: autograd
    q, p = latent[:, :n], latent[:, n:]
    expected = th.cat([q + model.dt * grad[:, n:], p - model.dt * grad[:, :n]], -1)
    zero = th.zeros(4, 1, dtype=th.float64)
    assert th.equal(model.force(latent, zero), th.zeros(4, n, dtype=th.float64))  # exactly: zero_force
    assert th.allclose(model.step(latent, zero), expected, atol=1e-10)
    pushed = model.step(latent, th.ones(4, 1, dtype=th.float64))
    # A push moves only the momenta, and by the force
    assert th.allclose(pushed[:, :n], expected[:, :n], atol=1e-10)
    assert th.allclose(pushed[:, n:] - expected[:, n:], model.force(latent, th.ones(4, 1, dtype=th.float64)))


def test_the_mechanical_h_is_a_kinetic_energy_in_p_plus_a_potential_and_the_step_is_euler_on_it() -> None:
    """pixel_achgn_mech: H(q, p) = |A(q) p|^2 / 2 + V(q), so H(q, 0) = V(q), H is even in p and its kinetic part
    scales with |p|^2; the latent step is Euler on that H (autograd's gradient) plus the zero-force push."""
    model = _model("pixel_achgn_mech", encoder="per_frame").double()
    n = model.latent_dim
    q, p = th.randn(5, n, dtype=th.float64), th.randn(5, n, dtype=th.float64)
    potential = model.hamiltonian(th.cat([q, th.zeros_like(p)], -1))
    kinetic = model.hamiltonian(th.cat([q, p], -1)) - potential
    assert float(kinetic.min()) >= 0.0 and float(kinetic.max()) > 1e-6
    th.testing.assert_close(model.hamiltonian(th.cat([q, -p], -1)) - potential, kinetic, rtol=0, atol=1e-12)
    th.testing.assert_close(model.hamiltonian(th.cat([q, 3 * p], -1)) - potential, 9 * kinetic, rtol=1e-10, atol=0)
    latent, action = th.cat([q, p], -1), th.rand(5, 1, dtype=th.float64) * 2 - 1
    grad = autograd_input_gradient(model.hamiltonian, latent)
    expected = th.cat([q + model.dt * grad[:, n:], p - model.dt * grad[:, :n] + model.force(latent, action)], -1)
    th.testing.assert_close(model.step(latent, action), expected, rtol=0, atol=1e-12)
    assert model.config["kwargs"]["hamiltonian_form"] == "mechanical"


def test_hgn_ignores_the_actions_and_the_dnn_has_no_hamiltonian() -> None:
    hgn = _model("pixel_hgn")
    observations, actions = _window()
    assert hgn.force(hgn.encode(observations[:, :3]), actions[:, 0]) is None
    assert th.equal(hgn.rollout(observations, actions), hgn.rollout(observations, -actions))
    dnn = _model("pixel_dnn")
    assert not th.equal(dnn.rollout(observations, actions), dnn.rollout(observations, -actions))
    with pytest.raises(AttributeError, match="no Hamiltonian"):
        dnn.hamiltonian(dnn.encode(observations[:, :3]))


def test_the_hamiltonian_models_draw_frames_from_the_positions_alone() -> None:
    model = _model("pixel_achgn")
    latent = th.randn(2, 2 * model.latent_dim)
    moved = latent.clone()
    moved[:, model.latent_dim :] += 5.0  # other momenta, the same positions
    assert th.equal(model.decode(latent), model.decode(moved))


def test_frames_and_observations_round_trip() -> None:
    frames = np.random.default_rng(0).integers(0, 256, size=(2, 3, SIZE, SIZE, 3), dtype=np.uint8)
    observations = frames_to_observations(frames)
    assert observations.shape == (2, 3, SIZE * SIZE * 3) and observations.dtype == np.float32
    assert float(observations.max()) <= 1.0
    np.testing.assert_array_equal(observations_to_frames(observations, SIZE), frames)
    np.testing.assert_allclose(frames_to_observations(th.as_tensor(frames)).numpy(), observations)
    with pytest.raises(ValueError, match="square RGB"):
        frames_to_observations(frames[..., :2])


@pytest.mark.parametrize("name", list(PIXEL_WORLD_MODELS))
def test_save_and_load_give_the_same_predictions(name: str, tmp_path) -> None:
    model = _model(name, latent_dim=3)
    observations, actions = _window()
    model.set_normalization(observations.reshape(-1, model.obs_dim), actions.reshape(-1, 1) * 0.5)
    path = save_world_model(model, tmp_path / "model.pt")
    loaded = load_world_model(path, name=name, system="pendulum")
    assert loaded.config == model.config
    model.eval(), loaded.eval()
    assert th.equal(loaded.rollout(observations, actions), model.rollout(observations, actions))
    other = next(other for other in PIXEL_WORLD_MODELS if other != name)
    with pytest.raises(CheckpointMismatchError, match=f"holds a '{name}' world model"):
        load_world_model(path, name=other)


def test_normalization_leaves_the_frames_in_their_own_units() -> None:
    model = _model("pixel_achgn")
    observations, actions = _window()
    model.set_normalization(observations.reshape(-1, model.obs_dim), 3.0 * actions.reshape(-1, 1))
    assert th.equal(model.obs_mean, th.zeros(model.obs_dim)) and th.equal(model.obs_std, th.ones(model.obs_dim))
    assert float(model.act_std) == pytest.approx(float((3.0 * actions).std()), rel=1e-5)


def test_training_on_one_batch_lowers_its_pixel_error() -> None:
    model = _model("pixel_achgn")
    _, actions = _window(batch=4, steps=4)
    # Dark frames with a bright square that moves one pixel a step: far from the initial grey decoder output
    observations = th.zeros(4, 5, SIZE, SIZE, 3)
    for t in range(5):
        observations[:, t, 4:8, 2 + t : 6 + t] = 0.9
    observations = observations.flatten(2)
    model.eval()
    before = float(model.loss(observations, actions)[1]["pixel_mse"])
    trainer = WorldModelTrainer(model, learning_rate=3e-3, progress_bar=False, seed=0)
    for _ in range(30):
        trainer.train_step(observations, actions)
    model.eval()
    after = float(model.loss(observations, actions)[1]["pixel_mse"])
    assert after < 0.8 * before


def test_bad_input_is_refused_with_the_fix() -> None:
    with pytest.raises(ValueError, match="power of two"):
        make_pixel_world_model("pixel_achgn", system="pendulum", frame_size=24)
    with pytest.raises(ValueError, match="Valid names: pixel_achgn"):
        make_pixel_world_model("pixel_lnn", system="pendulum")
    with pytest.raises(ValueError, match="hamiltonian_form must be one of mlp, mechanical"):
        make_pixel_world_model("pixel_achgn", system="pendulum", hamiltonian_form="quadratic")
    with pytest.raises(ValueError, match="needs dynamics='hamiltonian'"):
        make_pixel_world_model("pixel_dnn", system="pendulum", hamiltonian_form="mechanical")
    model = _model("pixel_dnn")
    observations, actions = _window(steps=2)
    with pytest.raises(ValueError, match="at least 3 steps"):
        model.loss(observations, actions)
    observations, actions = _window()
    observations[0, 1, 5] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        model.loss(observations, actions)
    with pytest.raises(ValueError, match="at least 2 actions"):
        model.rollout(observations[:, :3], actions[:, :1])


def test_the_per_frame_encoder_reads_positions_from_the_last_frame_and_momenta_from_the_motion() -> None:
    model = _model("pixel_achgn", encoder="per_frame")
    model.eval()
    n = model.latent_dim
    observations, _ = _window()
    seeds = observations[:, :3]
    latent = model.encode(seeds)
    # The positions are the single-frame encoder's at the last frame: the earlier frames do not move them ...
    other = seeds.clone()
    other[:, :2] = th.rand_like(other[:, :2])
    assert th.equal(model.encode(other)[:, :n], latent[:, :n])
    assert th.allclose(latent[:, :n], model.encoder(seeds[:, 2:3]).chunk(2, -1)[0], atol=1e-6)
    # ... and reach the momenta only through their own positions: a still chain (k copies of a frame) gives the
    # momentum network zero rates
    still = seeds[:, 2:3].expand(-1, 3, -1)
    expected = model.momentum_encoder(th.cat([latent[:, :n], th.zeros(3, 2 * n)], -1)).chunk(2, -1)[0]
    assert th.allclose(model.encode(still)[:, n:], expected, atol=1e-6)
    assert not th.allclose(model.encode(other)[:, n:], latent[:, n:])


def test_the_per_frame_encoder_fits_every_seed_frame_from_its_own_positions() -> None:
    model = _model("pixel_achgn", encoder="per_frame")
    model.eval()  # no sampling: the loss is a function of the frames
    observations, actions = _window()
    metrics = model.loss(observations, actions)[1]
    n = model.latent_dim
    with th.no_grad():
        positions = model.encoder(observations.reshape(-1, 1, model.obs_dim)).chunk(2, -1)[0]
        seeds = model.decoder(positions).unflatten(0, observations.shape[:2])[:, :2]  # seed frames 0 and 1
        unrolled = model._unroll(model.encode(observations[:, :3]), actions[:, 2:], clip=False)
    assert positions.shape[-1] == n
    expected = ((th.cat([seeds, unrolled], 1) - observations) ** 2).mean()
    assert float(metrics["pixel_mse"]) == pytest.approx(float(expected), rel=1e-5)
    # The DNN decodes from the whole state, so it has no seed positions to draw from: only the unroll is fitted
    dnn = _model("pixel_dnn", encoder="per_frame")
    dnn.eval()
    with th.no_grad():
        unrolled = dnn._unroll(dnn.encode(observations[:, :3]), actions[:, 2:], clip=False)
    expected = ((unrolled - observations[:, 2:]) ** 2).mean()
    assert float(dnn.loss(observations, actions)[1]["pixel_mse"]) == pytest.approx(float(expected), rel=1e-5)


@pytest.mark.parametrize("name", list(PIXEL_WORLD_MODELS))
def test_a_per_frame_model_saves_and_loads(name: str, tmp_path) -> None:
    model = _model(name, encoder="per_frame")
    observations, actions = _window()
    path = save_world_model(model, tmp_path / "model.pt")
    loaded = load_world_model(path, name=name, system="pendulum")
    assert loaded.config["kwargs"]["encoder"] == "per_frame"
    model.eval(), loaded.eval()
    assert th.equal(loaded.rollout(observations, actions), model.rollout(observations, actions))
    # A checkpoint written before the option existed (no "encoder" in its config) loads with the stacked encoder
    older = _model(name)
    payload = th.load(save_world_model(older, tmp_path / "older.pt"), weights_only=True)
    del payload["config"]["kwargs"]["encoder"]
    th.save(payload, tmp_path / "older.pt")
    loaded = load_world_model(tmp_path / "older.pt", name=name)
    assert loaded.config["kwargs"]["encoder"] == "stacked" and loaded.momentum_encoder is None
    older.eval(), loaded.eval()
    assert th.equal(loaded.rollout(observations, actions), older.rollout(observations, actions))


def test_bad_encoder_settings_are_refused_with_the_fix() -> None:
    with pytest.raises(ValueError, match="encoder must be one of stacked, per_frame"):
        _model("pixel_achgn", encoder="frames")
    with pytest.raises(ValueError, match="n_encoder_frames >= 2"):
        _model("pixel_achgn", encoder="per_frame", n_encoder_frames=1)

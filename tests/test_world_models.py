"""The world-model contract, GECO, the trainer, the evaluator and checkpoints, on tiny budgets."""

import inspect
import json
from itertools import pairwise

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_achgn.data import generate_trajectories
from sb3_achgn.world_models import (
    GECO,
    WORLD_MODELS,
    CheckpointMismatchError,
    TrainingDivergedError,
    UnknownWorldModelError,
    UnsupportedSpaceError,
    WorldModelTrainer,
    evaluate,
    load_world_model,
    make_world_model,
    save_world_model,
)

# The LNN's known-physics callables (a test's exact M(q) or V(q)) cannot be saved and are not part of its config.
UNSAVED = {"mass_matrix", "potential"}
SMALL = {"hidden_sizes": (32, 32), "hamiltonian_sizes": (32, 32), "latent_dim": 4}


def small_kwargs(name: str) -> dict:
    if name.startswith("dnn"):
        return {"hidden_sizes": (32, 32)}
    if name in ("lnn", "achgn_coords"):
        return {}
    return dict(SMALL)


def build(name: str, system: str = "cartpole", seed: int = 0, **kwargs):
    th.manual_seed(seed)
    return make_world_model(name, system=system, **{**small_kwargs(name), **kwargs})


@pytest.mark.parametrize("name", list(WORLD_MODELS))
def test_contract_shapes_and_determinism(name, windows):
    model = build(name)
    obs = th.as_tensor(windows.observations[:5], dtype=th.float32)
    act = th.as_tensor(windows.actions[:5], dtype=th.float32)
    model.set_normalization(obs.reshape(-1, 5), act.reshape(-1, 1))
    latent = model.encode(obs[:, :1])
    assert latent.dim() == 2 and latent.shape[0] == 5
    assert model.step(latent, act[:, 0]).shape == latent.shape
    assert model.decode(latent).shape == (5, 5)
    prediction = model.rollout(obs[:, 0], act)
    assert prediction.shape == (5, 9, 5) and th.isfinite(prediction).all()
    again = build(name)
    again.load_state_dict(model.state_dict())
    th.testing.assert_close(again.rollout(obs[:, 0], act), prediction, rtol=0, atol=0)
    th.manual_seed(0)
    loss, metrics = model.loss(obs, act)
    assert loss.dim() == 0 and th.isfinite(loss) and "mae_normalized" in metrics
    assert all(isinstance(value, float) for value in metrics.values())


@pytest.mark.parametrize("name", ["dnn", "achgn", "achgn_star", "hgn", "inp_hgn", "lnn"])
def test_every_model_fits_a_tiny_dataset(name, windows):
    """The six models of the paper's Table 2 (the regularized variants are AC-HGN with constraints switched on)."""
    if name == "hgn":  # HGN cannot account for actions: fit it to unforced motion
        actions = np.zeros((8, 60, 1))
        windows = generate_trajectories("cartpole", 8, 60, seed=0, actions=actions).windows(8, stride=4)
    model = build(name)
    obs = th.as_tensor(windows.observations, dtype=th.float32)
    act = th.as_tensor(windows.actions, dtype=th.float32)
    model.set_normalization(obs.reshape(-1, 5), act.reshape(-1, 1))
    model.eval()
    start = model.loss(obs, act)[1]["mae_normalized"]
    trainer = WorldModelTrainer(model, gradient_steps=300, batch_size=16, learning_rate=3e-3, progress_bar=False)
    trainer.fit(windows)
    model.eval()
    end = model.loss(obs, act)[1]["mae_normalized"]
    assert end < 0.5 * start, (start, end)


def test_achgn_star_learns_a_positive_dt(windows):
    model = build("achgn_star", dt_init=0.05)
    assert model.time_step.item() == pytest.approx(0.05, rel=1e-6)
    WorldModelTrainer(model, gradient_steps=60, batch_size=16, learning_rate=1e-2, progress_bar=False).fit(windows)
    assert model.time_step.item() > 0 and model.time_step.item() != pytest.approx(0.05, rel=1e-4)
    with th.no_grad():
        model.raw_dt.fill_(-60.0)
    assert model.time_step.item() > 0  # softplus never reaches 0


def test_analytic_and_autograd_hamiltonian_gradients_train_identically(windows):
    obs = th.as_tensor(windows.observations[:8], dtype=th.float64)
    act = th.as_tensor(windows.actions[:8], dtype=th.float64)
    gradients = []
    for mode in ("analytic", "autograd"):
        model = build("achgn_all", hamiltonian_gradient=mode).double().eval()
        loss, _ = model.loss(obs, act)
        gradients.append((loss, th.autograd.grad(loss, list(model.parameters()))))
    th.testing.assert_close(gradients[0][0], gradients[1][0], rtol=0, atol=1e-10)
    for ours, reference in zip(gradients[0][1], gradients[1][1], strict=True):
        th.testing.assert_close(ours, reference, rtol=0, atol=1e-8)


def test_geco_multiplier_grows_while_violated_and_shrinks_once_satisfied():
    geco = GECO(("c",), alpha=0.5, nu=0.5)
    objective = th.tensor(0.0)
    trace = []
    for value in [1.0] * 10 + [-1.0] * 20:
        geco(objective, {"c": th.tensor(value, requires_grad=True)})
        trace.append(float(geco.multipliers[0]))
    assert all(b > a for a, b in pairwise(trace[:10]))  # violated: grows
    assert trace[-1] < trace[9] and all(b < a for a, b in pairwise(trace[12:]))  # holds: shrinks
    assert set(dict(geco.named_buffers())) == {"multipliers", "moving_averages", "initialized"}
    assert not list(geco.parameters())  # the optimizer never sees (nor decays) the multipliers
    geco_max = GECO(("c",), nu=10.0, lambda_max=100.0)
    for _ in range(5):
        geco_max(objective, {"c": th.tensor(5.0)})
    assert float(geco_max.multipliers[0]) == 100.0


def test_geco_value_is_the_moving_average_and_the_gradient_the_batch():
    geco = GECO(("c",), alpha=0.9, nu=0.0)
    geco(th.tensor(0.0), {"c": th.tensor(2.0)})  # initializes the average at 2
    c = th.tensor(1.0, requires_grad=True)
    loss, metrics = geco(th.tensor(0.0), {"c": 3 * c})  # the average becomes 0.9 * 2 + 0.1 * 3 = 2.1
    assert loss.item() == pytest.approx(2.1 / 2)  # lambda = 1: (0 + 1 * 2.1) / (1 + 1)
    (grad,) = th.autograd.grad(loss, c)
    assert float(grad) == pytest.approx(3 / 2)
    assert metrics["constraint_c"] == 3.0


def test_save_load_round_trip_and_mismatch_errors(tmp_path, windows):
    model = build("achgn_contr")
    WorldModelTrainer(model, gradient_steps=5, batch_size=8, progress_bar=False).fit(windows)
    path = save_world_model(model, tmp_path / "m.pt")
    loaded = load_world_model(path, name="achgn_contr", system="cartpole")
    obs = th.as_tensor(windows.observations[:4], dtype=th.float32)
    act = th.as_tensor(windows.actions[:4], dtype=th.float32)
    th.testing.assert_close(loaded.rollout(obs[:, 0], act), model.eval().rollout(obs[:, 0], act), rtol=0, atol=0)
    th.testing.assert_close(loaded.geco.multipliers, model.geco.multipliers, rtol=0, atol=0)
    th.testing.assert_close(loaded.obs_std, model.obs_std, rtol=0, atol=0)
    with pytest.raises(CheckpointMismatchError, match="holds a 'achgn_contr' world model, not 'dnn'"):
        load_world_model(path, name="dnn")
    with pytest.raises(CheckpointMismatchError, match="trained on 'cartpole', not 'acrobot'"):
        load_world_model(path, system="acrobot")
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    with pytest.raises(CheckpointMismatchError, match="not a sb3_achgn world-model checkpoint"):
        load_world_model(tmp_path / "junk.pt")


@pytest.mark.parametrize("name", list(WORLD_MODELS))
def test_config_records_every_keyword_and_every_model_round_trips(name, tmp_path, windows):
    model = build(name)
    positional = {"self", "obs_dim", "act_dim", "dt", "physics_spec"}
    assert set(model.config["kwargs"]) == set(inspect.signature(type(model).__init__).parameters) - positional - UNSAVED
    assert json.loads(json.dumps(model.config)) == model.config  # lists and dicts only: JSON gives it back equal
    obs = th.as_tensor(windows.observations[:4], dtype=th.float32)
    act = th.as_tensor(windows.actions[:4], dtype=th.float32)
    model.set_normalization(obs.reshape(-1, obs.shape[-1]), act.reshape(-1, act.shape[-1]))
    loaded = load_world_model(save_world_model(model, tmp_path / f"{name}.pt"))
    assert type(loaded) is type(model) and loaded.config == model.config
    th.testing.assert_close(loaded.eval().rollout(obs[:, 0], act), model.eval().rollout(obs[:, 0], act), rtol=0, atol=0)


def test_bad_input_errors(windows):
    with pytest.raises(UnknownWorldModelError, match="Valid names: dnn, dnn_residual, achgn"):
        make_world_model("achgn2", system="cartpole")
    with pytest.raises(UnsupportedSpaceError, match="Discrete action spaces are not supported"):
        make_world_model("achgn", env=gym.make("CartPole-v1"))
    model = build("achgn")
    obs = th.as_tensor(windows.observations[:4], dtype=th.float32)
    act = th.as_tensor(windows.actions[:4], dtype=th.float32)
    obs[1, 3, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        model.loss(obs, act)
    with pytest.raises(ValueError, match=r"observations \(B, T \+ 1, 5\)"):
        model.loss(obs[:, :3], act)
    assert make_world_model("achgn", env=gym.make("Pendulum-v1")).config["dt"] == 0.05


def test_trainer_skips_non_finite_steps_and_restores_the_last_good_state(windows, monkeypatch):
    model = build("dnn")
    trainer = WorldModelTrainer(model, gradient_steps=30, batch_size=8, snapshot_every=10, progress_bar=False)
    real_loss = model.loss
    calls = {"n": 0}

    def flaky_loss(obs, act):
        calls["n"] += 1
        loss, metrics = real_loss(obs, act)
        return (loss * float("nan"), metrics) if calls["n"] in (15, 16) else (loss, metrics)

    monkeypatch.setattr(model, "loss", flaky_loss)
    result = trainer.fit(windows)
    assert result.nonfinite_steps == 2 and result.steps == 30
    assert all(th.isfinite(p).all() for p in model.parameters())

    broken = build("dnn")
    before = {k: v.clone() for k, v in broken.state_dict().items()}
    monkeypatch.setattr(broken, "loss", lambda obs, act: (th.tensor(float("nan"), requires_grad=True), {}))
    trainer = WorldModelTrainer(broken, gradient_steps=50, max_consecutive_failures=5, progress_bar=False)
    trainer.model.set_normalization(th.zeros(2, 5), th.zeros(2, 1))
    with pytest.raises(TrainingDivergedError, match="5 non-finite steps in a row"):
        trainer.fit(windows)
    for key, value in broken.state_dict().items():
        if not key.startswith(("obs_", "act_")):  # fit sets the normalization first; weights are untouched
            th.testing.assert_close(value, before[key], rtol=0, atol=0)


def test_trainer_is_seeded_and_keeps_the_best_validation_model(windows):
    val = generate_trajectories("cartpole", 4, 64, seed=9).test_windows()
    results, states = [], []
    for _ in range(2):
        model = build("achgn", seed=3)
        result = WorldModelTrainer(model, gradient_steps=40, batch_size=8, eval_every=10, progress_bar=False).fit(
            windows, val
        )
        results.append(result)
        states.append(model.state_dict())
    assert results[0].best_val_mae == results[1].best_val_mae
    for key in states[0]:
        th.testing.assert_close(states[0][key], states[1][key], rtol=0, atol=0)
    best = min(results[0].history, key=lambda row: row["val_mae"])
    assert results[0].best_step == best["step"]
    assert evaluate(model, val).mae == pytest.approx(best["val_mae"], rel=1e-6)


def test_evaluate_is_the_mean_absolute_error_of_the_open_loop_prediction():
    data = generate_trajectories("pendulum", 4, 64, seed=1)
    windows = data.test_windows()
    model = build("dnn", system="pendulum")
    model.set_normalization(th.as_tensor(data.observations.reshape(-1, 3)), th.as_tensor(data.actions.reshape(-1, 1)))
    result = evaluate(model, windows)
    with th.no_grad():
        prediction = model.rollout(
            th.tensor(windows.observations[:, 0], dtype=th.float32), th.tensor(windows.actions)
        ).double()
    errors = np.abs(prediction.numpy()[:, 1:] - windows.observations[:, 1:])
    assert result.mae == pytest.approx(errors.mean(), rel=1e-9)
    per_window = errors.mean(axis=(1, 2))
    assert result.ci95 == pytest.approx(1.96 * per_window.std(ddof=1) / np.sqrt(len(per_window)), rel=1e-9)
    assert result.per_step.shape == (32,) and result.n_windows == len(windows) == 8
    np.testing.assert_allclose(result.per_step, errors.mean(axis=(0, 2)), rtol=1e-9)


def test_tensorboard_logging_writes_world_model_scalars(tmp_path, windows):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    val = generate_trajectories("cartpole", 2, 64, seed=4).test_windows()
    trainer = WorldModelTrainer(
        build("achgn"), gradient_steps=6, batch_size=8, eval_every=3, tensorboard_log=str(tmp_path), progress_bar=False
    )
    result = trainer.fit(windows, val)
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"world_model/loss", "world_model/val_mae", "world_model/lambda_reconstruction"} <= tags
    assert [e.step for e in events.Scalars("world_model/loss")] == list(range(1, 7))
    assert events.Scalars("world_model/val_mae")[-1].value == pytest.approx(result.history[-1]["val_mae"], rel=1e-6)


def test_action_embedding_can_start_at_zero():
    model = build("achgn", action_init_scale=0.0)
    inputs = th.randn(7, 5 + 1)
    th.testing.assert_close(model.force(inputs[:, :3], inputs[:, 3:] + 1.0), th.zeros(7, 4), rtol=0, atol=0)
    assert build("achgn").force(inputs[:, :3], inputs[:, 3:] + 1.0).abs().max() > 1e-3


def test_the_contrastive_constraint_is_the_gap_between_encoded_observations_and_the_flow(windows):
    model = build("achgn_contr").eval()  # eval: the encoder's mean, no sampling, GECO's state left alone
    obs = th.as_tensor(windows.observations[:6], dtype=th.float32)
    act = th.as_tensor(windows.actions[:6], dtype=th.float32)
    with th.no_grad():
        _, metrics = model.loss(obs, act)
        states, _ = model._unroll(model.encode(obs[:, :1]), act)  # (B, T + 1, 2n) from the first observation
        # every later observation encoded on its own: (B, T, obs_dim) -> (B * T, 1, obs_dim) -> (B, T, 2n)
        encoded = model.encode(obs[:, 1:].reshape(-1, 1, obs.shape[-1])).reshape(states[:, 1:].shape)
        gap = (encoded - states[:, 1:]).norm(dim=-1).mean()
    assert metrics["constraint_contrastive"] == pytest.approx(float(gap) - model.thresholds["contrastive"], rel=1e-5)

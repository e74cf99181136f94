"""WorldModelEnsemble: vectorised members equal standalone ones, bootstrap, elites, training and checkpoints."""

import numpy as np
import pytest
import torch as th

from sb3_achgn.data import Windows
from sb3_achgn.world_models import (
    WORLD_MODELS,
    CheckpointMismatchError,
    WorldModelEnsemble,
    WorldModelTrainer,
    evaluate,
    load_world_model,
    make_world_model,
    save_world_model,
)


def small_kwargs(name: str) -> dict:
    if name.startswith("dnn"):
        return {"hidden_sizes": (32, 32)}
    if name in ("lnn", "achgn_coords"):
        return {}
    return {"hidden_sizes": (32, 32), "hamiltonian_sizes": (32, 32), "latent_dim": 4}


def ensemble(name: str = "achgn", size: int = 3, elites: int = 2, seed: int = 0, **kwargs) -> WorldModelEnsemble:
    return WorldModelEnsemble(name, size, elites, system="cartpole", seed=seed, **{**small_kwargs(name), **kwargs})


def tensors(windows: Windows, n: int) -> tuple[th.Tensor, th.Tensor]:
    return th.tensor(windows.observations[:n], dtype=th.float32), th.tensor(windows.actions[:n], dtype=th.float32)


def normalize(model, windows: Windows) -> None:
    obs, act = tensors(windows, len(windows))
    model.set_normalization(obs.reshape(-1, obs.shape[-1]), act.reshape(-1, act.shape[-1]))


def test_members_differ_and_seeds_reproduce(windows):
    rng_state = th.random.get_rng_state()
    model = ensemble(size=3)
    assert th.equal(th.random.get_rng_state(), rng_state)  # a seeded ensemble leaves the global generator alone
    weights = model.members.encoder[0].weight
    assert weights.shape[0] == 3 and isinstance(weights, th.nn.Parameter)
    assert not th.allclose(weights[0], weights[1]) and not th.allclose(weights[1], weights[2])
    normalize(model, windows)
    obs, act = tensors(windows, 6)
    with th.no_grad():
        predictions = model.eval().predict_members(obs[:, 0], act)
    assert predictions.shape == (3, 6, 9, 5)
    assert (predictions[0, :, 1:] - predictions[1, :, 1:]).abs().max() > 1e-4
    again = ensemble(size=3)
    for key, value in model.state_dict().items():
        if not key.startswith(("obs_", "act_")):
            th.testing.assert_close(again.state_dict()[key], value, rtol=0, atol=0)


@pytest.mark.parametrize("name", ["achgn", "dnn_residual", "lnn"])
def test_the_vectorised_members_equal_each_member_alone(name, windows):
    model = ensemble(name, size=3)
    normalize(model, windows)
    model.eval()
    obs, act = tensors(windows, 6)
    predictions = model.predict_members(obs[:, :1], act)
    latent = model.encode(obs[:, :1])
    stepped = model.step(latent, act[:, 0])
    # per-member windows (E, B, ...): member e trains on its own rows
    member_obs, member_act = th.stack([obs, obs.flip(0), obs.roll(1, 0)]), th.stack([act, act.flip(0), act.roll(1, 0)])
    loss, _ = model.loss(member_obs, member_act)
    loss.backward()
    total = 0.0
    for index in range(3):
        alone = make_world_model(name, system="cartpole", **small_kwargs(name))
        alone.load_state_dict(model.member_state_dict(index))
        alone.eval()
        th.testing.assert_close(predictions[index], alone.rollout(obs[:, :1], act), rtol=0, atol=1e-6)
        d = latent.shape[1] // 3
        member_latent = alone.encode(obs[:, :1])
        th.testing.assert_close(latent[:, index * d : (index + 1) * d], member_latent, rtol=0, atol=1e-6)
        th.testing.assert_close(
            stepped[:, index * d : (index + 1) * d], alone.step(member_latent, act[:, 0]), atol=1e-6, rtol=0
        )
        th.testing.assert_close(model.decode_members(latent)[index], alone.decode(member_latent), rtol=0, atol=1e-6)
        member_loss, _ = alone.loss(member_obs[index], member_act[index])
        member_loss.backward()
        total += float(member_loss.detach())
        for key, parameter in alone.named_parameters():
            stacked = model.members.get_parameter(key).grad[index]
            th.testing.assert_close(stacked, parameter.grad, rtol=1e-4, atol=1e-6)
        th.testing.assert_close(model.member(index).rollout(obs[:, :1], act), predictions[index], rtol=0, atol=1e-6)
    assert float(loss.detach()) == pytest.approx(total, rel=1e-5)  # the ensemble's loss is the sum of the members'
    th.testing.assert_close(model.rollout(obs[:, :1], act), predictions[model.elite_indices].mean(0), rtol=0, atol=0)


def test_contract_shapes_random_elite_and_disagreement(windows):
    model = ensemble(size=4, elites=3)
    normalize(model, windows)
    model.eval()
    obs, act = tensors(windows, 5)
    with th.no_grad():
        latent = model.encode(obs[:, :1])
        assert latent.shape == (5, 4 * 8)  # latent_dim 4: s = (q, p) of 8 per member, side by side
        assert model.step(latent, act[:, 0]).shape == latent.shape and model.decode(latent).shape == (5, 5)
        rollout = model.rollout(obs[:, 0], act)
        assert rollout.shape == (5, 9, 5)
        th.testing.assert_close(rollout[:, 0], obs[:, 0])  # delta decoding: the branch itself
        offsets = model.member_decoding_offset(obs[:, 0], latent)
        next_latent = model.step(latent, act[:, 0])
        members = model.decode_members(next_latent, offsets)
        th.testing.assert_close(
            members[model.elite_indices].mean(0), model.decode(next_latent) + model.decoding_offset(obs[:, 0], latent)
        )
        picked = model.random_elite(members, th.Generator().manual_seed(0))
        for row in range(5):
            matches = [e for e in range(4) if th.equal(picked[row], members[e, row])]
            assert matches and set(matches) <= set(model.elite_indices.tolist())
        elites = members[model.elite_indices]
        expected = ((elites - elites.mean(0)) / model.obs_std).norm(dim=-1).amax(0)
        th.testing.assert_close(model.disagreement(members), expected)
        assert model.disagreement(members).min() > 0
        one_elite = ensemble(size=4, elites=1)
        assert one_elite.disagreement(members).abs().max() == 0  # one elite agrees with itself


def test_bootstrap_gives_each_member_its_own_windows():
    model = ensemble("dnn", size=5)
    rng = np.random.default_rng(0)
    sets = model.bootstrap(200, rng)
    assert sets.shape == (5, 200)
    assert all(not np.array_equal(sets[i], sets[j]) for i in range(5) for j in range(i))
    unique = [len(np.unique(row)) / 200 for row in sets]
    assert all(0.55 < share < 0.72 for share in unique)  # 1 - 1/e of the windows, some repeated
    batch = model.batch_indices(32, rng)
    assert batch.shape == (5, 32) and all(np.isin(batch[i], sets[i]).all() for i in range(5))
    plain = ensemble("dnn", size=2, bootstrap=False)
    assert (plain.bootstrap(10, rng) == np.arange(10)).all()


def test_elites_are_the_members_with_the_lowest_held_out_error(windows, val):
    model = ensemble("dnn_residual", size=4, elites=2)
    WorldModelTrainer(model, gradient_steps=40, batch_size=16, eval_every=20, progress_bar=False).fit(windows)
    errors = model.select_elites(val)
    alone = [evaluate(model.member(index), val).mae for index in range(4)]
    np.testing.assert_allclose(errors, alone, rtol=1e-5)
    assert sorted(model.elite_indices.tolist()) == sorted(np.argsort(alone)[:2].tolist())
    assert len(set(np.round(alone, 6))) == 4  # the choice is not a tie
    with pytest.raises(ValueError, match="2 distinct elites"):
        model.set_elites([1, 1])


def test_the_trainer_fits_an_ensemble_and_chooses_its_elites(windows, val):
    model = ensemble("dnn_residual", size=3, elites=2)
    obs, act = tensors(windows, len(windows))
    normalize(model, windows)
    model.eval()
    start = model.loss(obs, act)[1]["mae_normalized"]
    result = WorldModelTrainer(model, gradient_steps=150, batch_size=16, eval_every=50, progress_bar=False).fit(
        windows, val
    )
    model.eval()
    assert model.loss(obs, act)[1]["mae_normalized"] < 0.5 * start
    assert result.best_val_mae == pytest.approx(evaluate(model, val).mae, rel=1e-6)
    errors = model.member_errors(val)
    assert sorted(model.elite_indices.tolist()) == sorted(np.argsort(errors)[:2].tolist())


def test_each_member_trains_as_it_would_alone(windows):
    """One train_step of the ensemble on (E, B) batches is each member's own step, clipping included."""
    model = ensemble("dnn_residual", size=3)
    normalize(model, windows)
    obs, act = tensors(windows, 24)
    member_obs, member_act = obs.reshape(3, 8, *obs.shape[1:]), act.reshape(3, 8, *act.shape[1:])
    alone = []
    for index in range(3):
        member = make_world_model("dnn_residual", system="cartpole", **small_kwargs("dnn_residual"))
        member.load_state_dict(model.member_state_dict(index))
        alone.append(member)
    settings = {"max_grad_norm": 0.05, "learning_rate": 1e-2, "progress_bar": False}
    metrics = WorldModelTrainer(model, **settings).train_step(member_obs, member_act)
    norms = []
    for index, member in enumerate(alone):
        norms.append(
            WorldModelTrainer(member, **settings).train_step(member_obs[index], member_act[index])["grad_norm"]
        )
        for key, value in member.state_dict().items():
            th.testing.assert_close(model.member_state_dict(index)[key], value, rtol=1e-5, atol=1e-7)
    assert metrics["grad_norm"] == pytest.approx(max(norms), rel=1e-5) and min(norms) > 0.05  # clipping was active


def test_an_ensemble_checkpoint_predicts_identically(tmp_path, windows, val):
    model = ensemble(size=3, elites=2)
    WorldModelTrainer(model, gradient_steps=5, batch_size=8, progress_bar=False).fit(windows)
    model.set_elites([2, 0])
    path = save_world_model(model, tmp_path / "ensemble.pt")
    loaded = load_world_model(path, name="ensemble", system="cartpole")
    assert isinstance(loaded, WorldModelEnsemble) and loaded.config == model.config
    assert loaded.elite_indices.tolist() == [2, 0]
    for key, value in model.state_dict().items():
        th.testing.assert_close(loaded.state_dict()[key], value, rtol=0, atol=0)
    obs, act = tensors(val, 4)
    model.eval(), loaded.eval()
    with th.no_grad():
        th.testing.assert_close(
            loaded.predict_members(obs[:, 0], act), model.predict_members(obs[:, 0], act), rtol=0, atol=0
        )
    assert evaluate(loaded, val).mae == evaluate(model, val).mae


def test_checkpoints_with_the_old_submodule_names_say_how_to_fix_them(tmp_path):
    for model in (make_world_model("achgn", system="cartpole", **small_kwargs("achgn")), ensemble(size=2, elites=1)):
        path = save_world_model(model, tmp_path / "model.pt")
        payload = th.load(path, weights_only=True)
        payload["state_dict"] = {
            key.replace("hamiltonian_net.", "hamiltonian.").replace("action_net.", "action_embedding."): value
            for key, value in payload["state_dict"].items()
        }
        th.save(payload, path)
        with pytest.raises(CheckpointMismatchError, match=r"renamed 'hamiltonian' to 'hamiltonian_net'.*Retrain"):
            load_world_model(path)
    payload["format_version"] = 99
    th.save(payload, path)
    with pytest.raises(CheckpointMismatchError, match="newer than this sb3_achgn reads"):
        load_world_model(path)


def test_the_accuracy_benchmark_reports_the_elites_mean_against_one_model():
    from sb3_achgn.benchmarks.world_model_speed import bench_ensemble_accuracy, ensemble_accuracy_markdown

    result = bench_ensemble_accuracy(
        ("dnn_residual",), "cartpole", 3, 2, gradient_steps=20, batch=8, n_trajectories=4, n_val_trajectories=2,
        n_test_trajectories=2, length=64, steps=8, hidden_sizes=(32, 32),
    )  # fmt: skip
    row = result["rows"][0]
    mae, members = row["test_mae"], np.array(row["member_test_mae"])
    assert result["settings"]["test_windows"] == 4 and len(members) == 3 and len(set(row["elites"])) == 2
    assert row["difference"] == pytest.approx(mae["ensemble"] - mae["single"], rel=1e-9)
    # |mean of predictions - y| <= mean of |prediction - y|: the elites' mean is no worse than their average
    assert mae["ensemble"] <= members[row["elites"]].mean() + 1e-9
    markdown = ensemble_accuracy_markdown(result)
    assert "Goal: the elites' held-out MAE no worse than a single model's" in markdown
    assert f"{mae['single']:.4f} ± " in markdown
    assert ("dnn_residual: held" in markdown) == (mae["ensemble"] <= mae["single"])


@pytest.mark.parametrize("name", list(WORLD_MODELS))
def test_every_registered_model_refits_and_imagines_inside_a_vectorised_ensemble(name, windows):
    """The ensembles run their members under torch.func.vmap: a model whose H's gradient calls autograd there (the
    mechanical AC-HGN once did) fails at the first refit. Every name must refit and roll out as an ensemble."""
    model = ensemble(name, size=3, elites=2)
    before = [p.detach().clone() for p in model.parameters()]
    result = WorldModelTrainer(model, gradient_steps=4, batch_size=8, eval_every=2, progress_bar=False).refit(windows)
    assert result.steps == 4 and np.isfinite(result.best_val_mae)
    assert all(not th.equal(a, b) for a, b in zip(before, model.parameters(), strict=True) if a.requires_grad)
    obs, act = tensors(windows, 5)
    model.eval()
    with th.no_grad():  # imagination: encode, step and decode with the elites, as the agents do
        latent = model.encode(obs[:, :1])
        next_latent = model.step(latent, act[:, 0])
        decoded = model.decode_members(next_latent, model.member_decoding_offset(obs[:, 0], latent))
        rollout = model.rollout(obs[:, 0], act)
    assert decoded.shape == (3, 5, 5) and th.isfinite(decoded).all() and th.isfinite(rollout).all()

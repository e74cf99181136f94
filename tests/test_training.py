"""The trainer's refit protocol (warm start, held-out early stopping, frozen normalization) and its snapshots."""

import copy

import numpy as np
import pytest
import torch as th

from sb3_achgn.data import Windows
from sb3_achgn.utils.progress import PROGRESS_VARIABLE
from sb3_achgn.world_models import (
    TrainingDivergedError,
    WorldModelEnsemble,
    WorldModelTrainer,
    evaluate,
    make_world_model,
)


def build(name: str = "dnn_residual", seed: int = 0):
    th.manual_seed(seed)
    return make_world_model(name, system="cartpole", hidden_sizes=(32, 32))


def batch(windows: Windows, start: int, size: int = 8) -> tuple[th.Tensor, th.Tensor]:
    rows = slice(start, start + size)
    return th.tensor(windows.observations[rows], dtype=th.float32), th.tensor(windows.actions[rows], dtype=th.float32)


def state(model) -> dict[str, th.Tensor]:
    return {key: value.clone() for key, value in model.state_dict().items()}


def assert_same(first: dict, second: dict) -> None:
    for key, value in first.items():
        th.testing.assert_close(second[key], value, rtol=0, atol=0)


def test_a_non_finite_train_step_restores_the_last_good_state_not_the_initial_one(windows, monkeypatch):
    model = build()
    trainer = WorldModelTrainer(model, snapshot_every=5, learning_rate=1e-2, progress_bar=False)
    obs, act = batch(windows, 0, len(windows))
    model.set_normalization(obs.reshape(-1, 5), act.reshape(-1, 1))
    states = [state(model)]  # states[k]: after k good steps
    for step in range(12):
        assert trainer.train_step(*batch(windows, 8 * step)) is not None
        states.append(state(model))
    real_loss = model.loss
    monkeypatch.setattr(model, "loss", lambda obs, act: (real_loss(obs, act)[0] * float("nan"), {}))
    assert trainer.train_step(*batch(windows, 0)) is None
    # Snapshots are taken before the 1st, 6th and 11th good steps: the last holds the state after 10 steps.
    assert_same(states[10], model.state_dict())
    assert any(not th.equal(states[0][key], value) for key, value in model.state_dict().items())
    adam = trainer.optimizer.state_dict()["state"]
    assert all(int(entry["step"]) == 10 for entry in adam.values())


def test_the_failure_count_resets_on_success(windows, monkeypatch):
    model = build()
    trainer = WorldModelTrainer(model, max_consecutive_failures=3, progress_bar=False)
    real_loss = model.loss
    pattern = iter([False, False, True, False, False, True, False, False, False])

    def loss(obs, act):
        value, metrics = real_loss(obs, act)
        return (value if next(pattern) else value * float("nan")), metrics

    monkeypatch.setattr(model, "loss", loss)
    results = [trainer.train_step(*batch(windows, 0)) for _ in range(6)]  # two failures, a success, twice
    assert [result is None for result in results] == [True, True, False, True, True, False]
    with pytest.raises(TrainingDivergedError, match="3 non-finite steps in a row"):
        for _ in range(3):
            trainer.train_step(*batch(windows, 0))


def test_refit_warm_starts_from_the_last_refit_and_keeps_the_optimizer(windows, monkeypatch):
    trainer = WorldModelTrainer(build(), learning_rate=3e-3, batch_size=16, progress_bar=False)
    first = trainer.refit(windows, max_steps=30, eval_every=10, patience=0)
    assert first.n_train + first.n_holdout == len(windows) and first.n_holdout == round(0.1 * len(windows))
    assert first.best_step > 0 and first.best_val_mae < first.initial_val_mae
    after_first, optimizer_after_first = state(trainer.model), copy.deepcopy(trainer.optimizer.state_dict())
    steps_so_far = {int(entry["step"]) for entry in optimizer_after_first["state"].values()}
    assert steps_so_far == {first.best_step}  # the best state was restored, with its optimizer state
    seen = {}
    real_step = trainer.train_step

    def spy(obs, act):
        if not seen:
            seen["model"] = state(trainer.model)
            seen["optimizer"] = {k: v["exp_avg"].clone() for k, v in trainer.optimizer.state_dict()["state"].items()}
        return real_step(obs, act)

    monkeypatch.setattr(trainer, "train_step", spy)
    trainer.refit(windows, max_steps=5, eval_every=5, patience=0)
    assert_same(after_first, seen["model"])
    for key, exp_avg in seen["optimizer"].items():
        th.testing.assert_close(exp_avg, optimizer_after_first["state"][key]["exp_avg"], rtol=0, atol=0)
        assert exp_avg.abs().max() > 0  # Adam's moments carried over, not a fresh optimizer


def test_refit_stops_early_on_the_held_out_error_and_restores_the_best_state(windows, val):
    model = build()
    trainer = WorldModelTrainer(model, learning_rate=0.5, batch_size=16, progress_bar=False)
    trainer.refit(windows, holdout=val, max_steps=1)  # sets the normalization
    before = state(model)
    result = trainer.refit(windows, holdout=val, max_steps=500, eval_every=2, patience=3)
    assert result.stopped_early and result.steps < 500
    assert result.best_val_mae == min(entry["val_mae"] for entry in result.history)
    assert evaluate(model, val).mae == pytest.approx(result.best_val_mae, rel=1e-9)
    if result.best_step == 0:  # nothing beat the starting weights: they are kept
        assert_same(before, model.state_dict())


def test_refit_sets_the_normalization_once_unless_asked(windows):
    model = build()
    trainer = WorldModelTrainer(model, batch_size=8, progress_bar=False)
    first = trainer.refit(windows, max_steps=2, eval_every=2)
    assert first.normalization_fitted and not th.equal(model.obs_std, th.ones(5))
    mean, std = model.obs_mean.clone(), model.obs_std.clone()
    shifted = Windows(windows.observations + 10.0, windows.actions, windows.rewards)
    assert not trainer.refit(shifted, max_steps=2, eval_every=2).normalization_fitted
    assert th.equal(model.obs_mean, mean) and th.equal(model.obs_std, std)
    assert trainer.refit(shifted, max_steps=2, eval_every=2, refit_normalization=True).normalization_fitted
    th.testing.assert_close(model.obs_mean, mean + 10.0, rtol=0.0, atol=0.2)

    fitted = WorldModelTrainer(build(), gradient_steps=2, progress_bar=False)
    fitted.fit(windows)
    assert not fitted.refit(shifted, max_steps=2, eval_every=2).normalization_fitted  # fit counts as the first
    manual = WorldModelTrainer(build(), fit_normalization=False, progress_bar=False)
    assert not manual.refit(windows, max_steps=2, eval_every=2).normalization_fitted
    assert th.equal(manual.model.obs_std, th.ones(5))  # the caller owns the normalization


def test_refit_holds_out_windows_within_bounds(windows):
    trainer = WorldModelTrainer(build(), batch_size=8, progress_bar=False)
    assert trainer.refit(windows, max_steps=1, holdout_fraction=0.5, max_holdout=7).n_holdout == 7
    tiny = windows.take(slice(3))
    assert trainer.refit(tiny, max_steps=1).n_holdout == 2  # at least two, for a confidence interval
    with pytest.raises(ValueError, match="2 held-out"):
        trainer.refit(windows.take(slice(2)), max_steps=1)


def test_refit_of_an_ensemble_bootstraps_and_chooses_elites_on_the_held_out_windows(windows, val):
    model = WorldModelEnsemble("dnn_residual", 3, 2, system="cartpole", seed=0, hidden_sizes=(32, 32))
    trainer = WorldModelTrainer(model, batch_size=8, progress_bar=False)
    result = trainer.refit(windows, holdout=val, max_steps=20, eval_every=10, patience=0)
    assert model.bootstrap_indices.shape == (3, len(windows))
    errors = model.member_errors(val)
    assert sorted(model.elite_indices.tolist()) == sorted(np.argsort(errors)[:2].tolist())
    assert evaluate(model, val).mae == pytest.approx(result.best_val_mae, rel=1e-9)


@pytest.mark.parametrize(
    ("setting", "variable", "shown"),
    [(None, None, False), (None, "1", True), (None, "0", False), (True, "0", True), (False, "1", False)],
)
def test_the_progress_bar_shows_on_a_terminal_unless_told(windows, monkeypatch, capsys, setting, variable, shown):
    """None follows show_progress(): under pytest stderr is no terminal, so only SB3_ACHGN_PROGRESS=1 shows it."""
    if variable is None:
        monkeypatch.delenv(PROGRESS_VARIABLE, raising=False)
    else:
        monkeypatch.setenv(PROGRESS_VARIABLE, variable)
    trainer = WorldModelTrainer(build(), gradient_steps=3, batch_size=4, progress_bar=setting)
    assert trainer.shows_progress is shown
    trainer.fit(windows)
    assert ("dnn_residual: 100%" in capsys.readouterr().err) is shown  # tqdm's bar, named after the model

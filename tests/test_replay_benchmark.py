"""The replay benchmark on a tiny budget: real env episodes, a fixed seeded dataset, both decodings, its report."""

import csv
import re
import shutil
import statistics

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_achgn.benchmarks import replay
from sb3_achgn.benchmarks.supervised_results import fmt
from sb3_achgn.data import TrajectoryDataset, generate_trajectories
from sb3_achgn.envs import get_physics_spec, make
from sb3_achgn.world_models import load_world_model, predict

MODELS = ["achgn", "achgn_paper", "dnn_residual"]
# Two 200-step episodes of Pendulum-v1, SAC learning after 100 steps; 20 gradient steps per world model.
TINY = ["--env", "Pendulum-v1", "--sac-steps", "400", "--learning-starts", "100", "--gradient-steps", "20"]
TINY += ["--no-progress"]


def read_csv(path):
    with path.open(newline="") as file:
        return list(csv.DictReader(file))


def table_rows(markdown):
    """The cells of every Markdown table row (headers too, not the separators), without tabulate's padding."""
    lines = [line for line in markdown.splitlines() if line.startswith("|") and not re.fullmatch(r"[|:\- ]+", line)]
    return [[cell.strip() for cell in line.strip().strip("|").split("|")] for line in lines]


def dataset_file(output):
    (path,) = output.glob("*.npz")
    return path


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    output = tmp_path_factory.mktemp("replay")
    return replay.main([*TINY, "--output", str(output)]), output


def test_report_files_and_rows(smoke):
    report, output = smoke
    for name in ("results.csv", "per_step.csv", "table.md", "table.json", "error_per_step.png"):
        assert (output / name).stat().st_size > 0, name
    rows = read_csv(output / "results.csv")
    expected = [("Pendulum-v1", model, decoding) for model in MODELS for decoding in ("absolute", "delta")]
    assert [(row["env"], row["model"], row["decoding"]) for row in rows] == expected
    table = (output / "table.md").read_text()
    assert report["command"] in table and "Machine:" in table
    cells = table_rows(table)
    for row in rows:  # the error table's row of each run, its 32-step MAE ± CI as the CSV has it
        decoding = row["decoding"] + (" (default)" if row["decoding"] == row["trained_decoding"] else "")
        mae = f"{fmt(float(row['mae']))} ± {fmt(float(row['ci95']), 2)}"
        assert [row["env"], row["model"], decoding, mae] in [[*cell[:3], cell[-1]] for cell in cells]
    assert replay.CI95 in table and "1.96 standard errors" in replay.CI95
    for row in rows:
        assert int(row["n_windows"]) == 6 and int(row["steps"]) == 20  # one 200-step test episode, 32-step windows
        assert all(np.isfinite(float(row[key])) for key in ("reconstruction_mae", "one_step_mae", "mae"))
    per_step = read_csv(output / "per_step.csv")
    assert len(per_step) == len(rows) * 32
    delta = [float(r["mae"]) for r in per_step if r["model"] == "achgn" and r["decoding"] == "delta"]
    assert statistics.fmean(delta) == pytest.approx(float(rows[1]["mae"]), rel=1e-9)
    assert delta[0] == pytest.approx(float(rows[1]["one_step_mae"]), rel=1e-6)
    by_key = {(row["model"], row["decoding"]): row for row in rows}
    # The MLP's latent state is the observation, so both decodings are the same; AC-HGN's round trip is not exact.
    dnn_mae = [float(by_key["dnn_residual", decoding]["mae"]) for decoding in ("absolute", "delta")]
    assert dnn_mae[0] == pytest.approx(dnn_mae[1], rel=1e-6)
    assert float(by_key["dnn_residual", "delta"]["reconstruction_mae"]) < 1e-6
    assert float(by_key["achgn", "delta"]["reconstruction_mae"]) > 1e-3
    assert by_key["achgn", "absolute"]["one_step_mae"] != by_key["achgn", "delta"]["one_step_mae"]
    assert by_key["achgn", "delta"]["trained_decoding"] == "delta"
    assert by_key["achgn_paper", "delta"]["trained_decoding"] == "absolute"
    for model in MODELS:
        assert (output / "models" / f"Pendulum-v1_{model}.pt").exists()


def test_pendulum_v1_episodes_are_env_trajectories(smoke):
    _, output = smoke
    dataset = TrajectoryDataset.load(dataset_file(output))
    assert dataset.system == "Pendulum-v1" and dataset.dt == 0.05 and dataset.seed == 0
    assert dataset.observations.shape == (2, 201, 3) and dataset.actions.shape == (2, 200, 1)
    # Actions in the env's units, [-2, 2], not SAC's rescaled [-1, 1]
    assert np.abs(dataset.actions).max() > 1.0 and np.abs(dataset.actions).max() <= 2.0
    env = gym.make("Pendulum-v1")
    first, _ = env.reset(seed=0)
    np.testing.assert_array_equal(dataset.observations[0, 0], first)  # SAC's seeded first reset
    for obs, actions, rewards in zip(dataset.observations, dataset.actions, dataset.rewards, strict=True):
        for t, action in enumerate(actions):
            env.unwrapped.state = np.array([np.arctan2(obs[t, 1], obs[t, 0]), obs[t, 2]])
            next_obs, reward, *_ = env.step(action)
            np.testing.assert_allclose(next_obs, obs[t + 1], atol=1e-5)
            assert reward == pytest.approx(rewards[t], abs=1e-4)


def test_package_pendulum_episodes_are_env_trajectories():
    dataset, info = replay.collect_sac_dataset("pendulum", 1000, seed=0, learning_starts=900)
    spec = get_physics_spec("pendulum")
    assert dataset.system == "pendulum" and dataset.dt == spec.dt and info["dropped_steps"] == 0
    assert dataset.observations.shape == (1, 1001, spec.obs_dim) and np.abs(dataset.actions).max() <= 1.0
    env = make("pendulum")
    env.reset(seed=0)
    obs, actions, rewards = dataset.observations[0], dataset.actions[0], dataset.rewards[0]
    for t, action in enumerate(actions):
        env.unwrapped.set_state(*spec.obs_to_generalized(obs[t]))
        next_obs, reward = env.step(action)[:2]
        np.testing.assert_allclose(next_obs, obs[t + 1], atol=1e-9)
        assert reward == pytest.approx(rewards[t], abs=1e-9)
    assert info["episode_returns"] == pytest.approx([rewards.sum()])


def test_same_seed_same_dataset():
    first, _ = replay.collect_sac_dataset("Pendulum-v1", 200, seed=3, learning_starts=100)
    again, _ = replay.collect_sac_dataset("Pendulum-v1", 200, seed=3, learning_starts=100)
    other, _ = replay.collect_sac_dataset("Pendulum-v1", 200, seed=4, learning_starts=100)
    for name in ("observations", "actions", "rewards"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    assert not np.allclose(first.actions, other.actions)


def test_rerun_reuses_the_saved_dataset(smoke, tmp_path, monkeypatch):
    _, output = smoke
    saved = dataset_file(output)
    for path in (saved, saved.with_suffix(".json")):
        shutil.copy2(path, tmp_path / path.name)
    stamp = (tmp_path / saved.name).stat().st_mtime_ns

    def no_sac(*args, **kwargs):
        raise RuntimeError("SAC ran although the dataset was saved")

    monkeypatch.setattr(replay, "SAC", no_sac)
    report = replay.main([*TINY, "--gradient-steps", "2", "--output", str(tmp_path)])
    assert report["datasets"]["Pendulum-v1"]["reused"] is True
    assert (tmp_path / saved.name).stat().st_mtime_ns == stamp
    assert "(reused)" in (tmp_path / "table.md").read_text()
    with pytest.raises(RuntimeError, match="SAC ran"):  # another seed is other data: SAC must run
        replay.main([*TINY, "--seed", "1", "--output", str(tmp_path)])


def test_models_with_keywords_are_built_with_them_under_their_own_label(smoke, tmp_path):
    _, output = smoke
    models = "dnn_residual,dnn_residual[hidden_sizes=[16]]"
    args = ["--dataset", str(dataset_file(output)), "--gradient-steps", "2", "--no-progress", "--models", models]
    replay.main([*args, "--output", str(tmp_path)])
    rows = read_csv(tmp_path / "results.csv")
    assert [row["model"] for row in rows][::2] == ["dnn_residual", "dnn_residual[hidden_sizes=[16]]"]
    assert rows[0]["mae"] != rows[2]["mae"]  # another network, not the same one twice
    plain = load_world_model(tmp_path / "models" / "Pendulum-v1_dnn_residual.pt")
    small = load_world_model(tmp_path / "models" / "Pendulum-v1_dnn_residual-hidden_sizes=-16.pt")
    assert plain.config["kwargs"]["hidden_sizes"] == [64, 64] and small.config["kwargs"]["hidden_sizes"] == [16]


@pytest.mark.parametrize("model_name", MODELS)
def test_delta_is_absolute_plus_offset(smoke, model_name):
    _, output = smoke
    model = load_world_model(output / "models" / f"Pendulum-v1_{model_name}.pt")
    windows = TrajectoryDataset.load(dataset_file(output)).test_windows()
    x0 = th.tensor(windows.observations[:, 0], dtype=th.float32)
    actions = th.tensor(windows.actions, dtype=th.float32)
    with th.no_grad():
        model.decoding = "absolute"
        absolute = model.rollout(x0, actions)
        model.decoding = "delta"
        delta = model.rollout(x0, actions)
        offset = x0 - model.decode(model.encode(x0[:, None]))  # x_0 - d(s_0), (W, obs_dim)
    # (W, obs_dim) -> (W, 1, obs_dim) against every step of (W, T + 1, obs_dim)
    th.testing.assert_close(delta, absolute + offset[:, None], atol=1e-5, rtol=1e-5)
    th.testing.assert_close(delta[:, 0], x0, atol=1e-5, rtol=0)
    if model_name.startswith("achgn"):
        assert offset.abs().mean() > 1e-3  # the round trip is not exact, so the two decodings differ


def test_parse_budgets():
    envs = ["Pendulum-v1", "pendulum"]
    assert replay.parse_budgets("500", envs) == {"Pendulum-v1": 500, "pendulum": 500}
    budgets = replay.parse_budgets("Pendulum-v1=6000,sb3_achgn/Pendulum-v0=10000", envs)
    assert budgets == {"Pendulum-v1": 6000, "pendulum": 10000}
    with pytest.raises(ValueError, match="pendulum"):
        replay.parse_budgets("Pendulum-v1=6000", envs)


@pytest.fixture(scope="module")
def beyond(tmp_path_factory):
    """A pendulum dataset from the env's resets (near rest), two models, and 8 whole-range test trajectories."""
    folder = tmp_path_factory.mktemp("beyond")
    generate_trajectories("pendulum", 4, 100, seed=0, n_threads=1).save(folder / "rest.npz")
    argv = ["--dataset", str(folder / "rest.npz"), "--models", "lnn,dnn_residual", "--gradient-steps", "10"]
    output = folder / "out"
    return replay.main([*argv, "--whole-range-test", "8", "--no-progress", "--output", str(output)]), output


def test_whole_range_rows_are_the_saved_models_on_the_whole_range_trajectories(beyond):
    report, output = beyond
    rows = read_csv(output / "whole_range.csv")
    assert [(row["env"], row["model"]) for row in rows] == [("pendulum", "lnn"), ("pendulum", "dnn_residual")]
    assert (output / "whole_range_error_per_step.png").stat().st_size > 0
    # The same trajectories drawn again, predicted by the saved model: the row's figures
    windows = generate_trajectories("pendulum", 8, 32, seed=0, initial_states="whole_range", n_threads=1).windows(32)
    for row in rows:
        model = load_world_model(output / "models" / f"pendulum_{row['model']}.pt")
        predictions = predict(model, windows)
        assert int(row["n_windows"]) == 8 and row["decoding"] == model.decoding
        expected = np.abs(predictions[:, 1:] - windows.observations[:, 1:]).mean()
        assert float(row["mae"]) == pytest.approx(expected, rel=1e-6)
        one_step = np.abs(predictions[:, 1] - windows.observations[:, 1]).mean()
        assert float(row["one_step_mae"]) == pytest.approx(one_step, rel=1e-6)
    # The table puts each model's replay-test errors (its trained decoding) beside them
    replayed = {row["model"]: row for row in report["rows"] if row["decoding"] == row["trained_decoding"]}
    cells = {cell[1]: cell for cell in table_rows((output / "table.md").read_text()) if len(cell) == 7}
    for row in rows:
        theirs = replayed[row["model"]]
        on_replay, on_whole_range = cells[row["model"]][5:]
        assert on_replay == f"{fmt(theirs['mae'])} ± {fmt(theirs['ci95'], 2)}"
        assert on_whole_range == f"{fmt(float(row['mae']))} ± {fmt(float(row['ci95']), 2)}"


def test_energy_coverage_against_the_true_energies(beyond):
    report, _ = beyond
    coverage = report["energy_coverage"]["pendulum"]
    train, _ = TrajectoryDataset.load(report["settings"]["dataset"][0]).split(0.3, 0)
    angles = np.arctan2(train.observations[..., 1], train.observations[..., 0])
    # The pendulum's closed form (system_energy's docstring): E = q_dot^2 / 2 + 9.8 cos q, -9.8 hanging at rest
    energies = train.observations[..., 2] ** 2 / 2 + 9.8 * np.cos(angles)
    assert coverage["train_energy_min"] == pytest.approx(energies.min(), abs=1e-6)
    assert coverage["train_energy_max"] == pytest.approx(energies.max(), abs=1e-6)
    assert coverage["train_energy_max"] < -9.0  # near rest, so almost every whole-range start lies above
    starts = generate_trajectories("pendulum", 8, 32, seed=0, initial_states="whole_range", n_threads=1)
    q0, v0 = np.arctan2(starts.observations[:, 0, 1], starts.observations[:, 0, 0]), starts.observations[:, 0, 2]
    assert coverage["above"] == pytest.approx(np.mean(v0**2 / 2 + 9.8 * np.cos(q0) > energies.max()))


def test_whole_range_test_is_off_for_envs_that_are_not_systems_and_refuses_negative_counts(smoke, capsys):
    report, _ = smoke
    assert report["whole_range_rows"] == [] and report["energy_coverage"] == {}
    with pytest.raises(SystemExit):
        replay.main([*TINY, "--whole-range-test", "-1"])
    assert "--whole-range-test must be 0 (off) or a number of trajectories, got -1" in capsys.readouterr().err

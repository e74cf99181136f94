"""The speed benchmark's Dyna section on a tiny budget: a buffer filled without simulating, the CLI's report."""

import json
import re
import statistics

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_achgn.benchmarks import speed
from sb3_achgn.benchmarks.dyna_speed import bench_step_cost, fill_replay_buffer, random_episodes
from sb3_achgn.dyna.windows import sample_buffer_windows, valid_window_starts
from sb3_achgn.utils.cli import format_assignments

SIZES = (1_000, 10_000)
WINDOW = 4  # ACHGNDyna's default model_window
DYNA_KWARGS = {
    "model_train_freq": 20, "rollout_freq": 20, "model_gradient_steps": 5, "model_eval_every": 5,
    "imagined_buffer_steps": 20, "batch_size": 32, "policy_kwargs": {"net_arch": [16, 16]},
    "world_model_kwargs": {"hidden_sizes": [16, 16]},  # taken by both achgn and dnn_residual
}  # fmt: skip
TINY = [
    "--only", "dyna", "--repeats", "2", "--dyna-world-models", "achgn,dnn_residual", "--dyna-ensemble-size", "2",
    "--dyna-gradient-steps", "2", "--dyna-branches-per-step", "2", "--dyna-steps", "20",
    "--dyna-learning-starts", "40", "--dyna-kwargs", *format_assignments(DYNA_KWARGS),
    "--dyna-refit-sizes", ",".join(map(str, SIZES)), "--dyna-refit-steps", "5",
]  # fmt: skip


@pytest.fixture(scope="module")
def episodes():
    return random_episodes("Pendulum-v1", n_episodes=3, episode_length=200, seed=0)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    output = tmp_path_factory.mktemp("speed")
    report = speed.main([*TINY, "--output", str(output)])
    return report, output


def make_buffer(size: int) -> ReplayBuffer:
    env = gym.make("Pendulum-v1")
    return ReplayBuffer(size, env.observation_space, env.action_space, device="cpu", n_envs=1)


def test_random_episodes_are_real_consecutive_episodes(episodes):
    assert episodes.observations.shape == episodes.next_observations.shape == (600, 3)
    assert episodes.actions.shape == (600, 1) and np.abs(episodes.actions).max() <= 1.0
    ends = np.flatnonzero(episodes.dones)
    np.testing.assert_array_equal(ends, [199, 399, 599])  # Pendulum-v1 never terminates: a timeout every 200
    np.testing.assert_array_equal(episodes.timeouts, episodes.dones)
    inside = np.setdiff1d(np.arange(599), ends)
    np.testing.assert_array_equal(episodes.next_observations[inside], episodes.observations[inside + 1])


@pytest.mark.parametrize(("buffer_size", "n"), [(1_000, 1_000), (1_000, 700)])
def test_a_filled_buffer_holds_only_valid_windows_spread_over_it(episodes, buffer_size, n):
    buffer = make_buffer(buffer_size)
    fill_replay_buffer(buffer, episodes, n)
    assert buffer.size() == n and buffer.full == (n == buffer_size) and buffer.pos == n % buffer_size
    stored = slice(0, n)
    np.testing.assert_array_equal(np.flatnonzero(buffer.dones[stored, 0]), np.arange(199, n, 200))
    ages, envs = valid_window_starts(buffer, WINDOW)
    # 200 - (WINDOW - 1) starts per whole episode, and those of a cut last one: from the first to the last stored.
    whole, cut = divmod(n, 200)
    assert len(ages) == whole * (200 - WINDOW + 1) + max(0, cut - WINDOW + 1)
    assert ages.min() == 0 and ages.max() == n - WINDOW and np.all(envs == 0)
    windows = sample_buffer_windows(buffer, 256, WINDOW, np.random.default_rng(0))
    # a window is consecutive: each action's next observation is the one the tiled episodes give
    obs, actions = windows.observations, windows.actions
    rows = [np.flatnonzero((episodes.actions[:, 0] == a) & (episodes.observations == o).all(1))[0] for o, a in
            zip(obs[:, 0], actions[:, 0, 0], strict=True)]  # fmt: skip
    np.testing.assert_allclose(obs[:, 1:], np.stack([episodes.next_observations[r : r + WINDOW] for r in rows]))


def test_fill_refuses_what_would_join_episodes_or_overflow(episodes):
    buffer = make_buffer(1_000)
    with pytest.raises(ValueError, match="buffer_size"):
        fill_replay_buffer(buffer, episodes, 1_001)
    cut = episodes._replace(**{field: getattr(episodes, field)[:300] for field in episodes._fields})
    with pytest.raises(ValueError, match="episode end"):
        fill_replay_buffer(buffer, cut, 1_000)


def test_dyna_kwargs_may_not_override_the_benchmarks_own_parameters():
    with pytest.raises(ValueError, match="gradient_steps"):
        bench_step_cost(dyna_kwargs={"gradient_steps": 3})


def test_step_cost_times_both_agents_at_the_same_updates_per_step(smoke):
    report, _ = smoke
    step = report["dyna"]["step_cost"]
    assert step["settings"]["gradient_steps"] == {"sac": 2, "achgn": 2, "dnn_residual": 2}
    assert {"batch_size", "policy_kwargs", "learning_starts", "seed"} <= set(step["settings"]["sac_keywords"])
    assert "real_ratio" not in step["settings"]["sac_keywords"]
    assert all(len(runs) == 2 and min(runs) > 0 for runs in step["runs"].values())
    assert step["sac_ms_per_step"] == statistics.median(step["runs"]["sac"])
    for name in ("achgn", "dnn_residual"):
        assert step["dyna_ms_per_step"][name] == statistics.median(step["runs"][name])
        assert step["ratio_vs_sac"][name] == pytest.approx(step["dyna_ms_per_step"][name] / step["sac_ms_per_step"])
        assert 1 <= step["last_refit_steps"][name] <= 5


def test_refit_cost_has_both_sizes_filled_with_valid_windows(smoke):
    report, _ = smoke
    for result in report["dyna"]["refit_cost"]:
        rows = result["rows"]
        assert [row["transitions"] for row in rows] == list(SIZES)
        for row in rows:
            assert row["valid_starts"] == row["transitions"] // 200 * (200 - WINDOW + 1)
            assert row["first_start"] == 0 and row["last_start"] == row["transitions"] - WINDOW
            assert 0 < row["train_windows"] <= row["valid_starts"] and row["holdout_windows"] >= 2
            runs = row["runs"]
            assert all(len(values) == 2 for values in runs.values())
            assert all(t < r for t, r in zip(runs["training_s"], runs["refit_s"], strict=True))  # a part of it
            for key in ("refit_s", "training_s", "windows_s"):
                assert row[key] == statistics.median(runs[key])
        for key, ratio in result["ratio"].items():
            assert ratio == pytest.approx(rows[1][key] / rows[0][key])


def table_rows(markdown: str) -> list[list[str]]:
    """The cells of every Markdown table row (headers too, not the separators), without tabulate's padding."""
    lines = [line for line in markdown.splitlines() if line.startswith("|") and not re.fullmatch(r"[|:\- ]+", line)]
    return [[cell.strip() for cell in line.strip().strip("|").split("|")] for line in lines]


def test_report_has_the_rows_in_markdown_and_json(smoke):
    report, output = smoke
    markdown = (output / "speed.md").read_text()
    assert json.loads((output / "speed.json").read_text())["dyna"] == json.loads(json.dumps(report["dyna"]))
    rows = table_rows(markdown)
    step = report["dyna"]["step_cost"]
    assert ["SAC", "-", f"{step['sac_ms_per_step']:.2f}", "1.00x"] in rows
    for name in ("achgn", "dnn_residual"):
        ms, ratio = step["dyna_ms_per_step"][name], step["ratio_vs_sac"][name]
        assert ["ACHGNDyna", name, f"{ms:.2f}", f"{ratio:.2f}x"] in rows
        for size in SIZES:
            assert [name, f"{size:,}"] in [row[:2] for row in rows]
        assert [name, "ratio 10,000 / 1,000", "", ""] in [row[:4] for row in rows]

"""The RL benchmark: regret against hand-computed values, the summary against the runs' CSVs, resuming."""

import csv
import json

import numpy as np
import pytest

from sb3_achgn.benchmarks import rl
from sb3_achgn.envs.systems import UnknownEnvironmentError


def test_global_regret_by_hand():
    # R* = 100: episodes lost 1.0 + 0.5 + 0.0.
    assert rl.global_normalized_regret(np.array([0.0, 50.0, 100.0]), 100.0) == pytest.approx(1.5)
    # Negative returns (Pendulum-v1): R* = -200, |R*| keeps the regret positive: (200 + 0) / 200.
    assert rl.global_normalized_regret(np.array([-400.0, -200.0]), -200.0) == pytest.approx(1.0)
    # Better than R* counts as negative regret.
    assert rl.global_normalized_regret(np.array([120.0]), 100.0) == pytest.approx(-0.2)
    with pytest.raises(ValueError, match="undefined"):
        rl.global_normalized_regret(np.array([1.0]), 0.0)


def test_local_regret_by_hand():
    returns = np.array([10.0, 50.0, 90.0, 100.0, 98.0, 80.0, 99.0])
    # Final 100, tolerance 5%: the last return below 95 is episode 5, so the run converges at episode 6.
    assert rl.convergence_episode(returns, 100.0) == 6
    expected = (90 + 50 + 10 + 0 + 2 + 20 + 1) / 100
    assert rl.local_normalized_regret(returns, 100.0) == pytest.approx(expected)
    # A run that is within tolerance from the first episode has converged at episode 0.
    assert rl.convergence_episode(np.array([97.0, 99.0]), 100.0) == 0
    assert rl.local_normalized_regret(np.array([97.0, 99.0]), 100.0) == pytest.approx(0.03)


def test_steps_to_threshold_and_final_return():
    steps, returns = np.array([500, 1000, 1500, 2000]), np.array([-900.0, -300.0, -150.0, -180.0])
    assert rl.steps_to_threshold(steps, returns, -200.0) == 1500
    assert rl.steps_to_threshold(steps, returns, 0.0) is None
    assert rl.final_return(returns, last=2) == pytest.approx(-165.0)


def make_run(algo, seed, evals, episodes, ms=10.0):
    evals, episodes = np.asarray(evals, float), np.asarray(episodes, float)
    return rl.Run(
        "pendulum", algo, seed, np.arange(1, len(evals) + 1) * 100, evals, np.arange(len(episodes)), episodes, ms
    )


def test_summary_uses_the_best_algorithm_as_reference():
    runs = [
        make_run("sac", 0, [0, 400, 600], [0, 100], ms=10.0),
        make_run("sac", 1, [0, 500, 800], [100, 300], ms=12.0),
        make_run("achgn", 0, [800, 900, 1000], [500, 900], ms=22.0),
    ]
    rows = {row["algo"]: row for row in rl.summarize(runs, {"pendulum": 700.0}, last=1)}
    assert rows["achgn"]["best_return"] == rows["sac"]["best_return"] == 1000.0
    assert rows["achgn"]["regret"] == pytest.approx((500 + 100) / 1000)
    # SAC: seed 0 lost (1000 + 900) / 1000, seed 1 (900 + 700) / 1000.
    assert rows["sac"]["regret"] == pytest.approx((1.9 + 1.6) / 2)
    assert rows["sac"]["steps_to_threshold"] == [None, 300]
    assert rows["sac"]["reached"] == 1 and rows["sac"]["median_steps_to_threshold"] is None
    assert rows["achgn"]["steps_to_threshold"] == [100]
    assert rows["achgn"]["ms_per_step_vs_sac"] == pytest.approx(2.0)
    assert rows["sac"]["final_return"] == pytest.approx(700.0)
    assert rows["sac"]["final_return_ci95"] > 0  # two seeds: a Student-t interval


def test_algorithm_specs_and_bad_names():
    assert rl.parse_algo("sac") == ("sac", {})
    assert rl.parse_algo("achgn[rollout_horizon=5, real_ratio=0.25]") == (
        "achgn",
        {"rollout_horizon": 5, "real_ratio": 0.25},
    )
    assert rl._split("sac,achgn[a=1,b=2],dnn") == ["sac", "achgn[a=1,b=2]", "dnn"]
    with pytest.raises(ValueError, match="unknown algorithm 'ppo'"):
        rl.parse_algo("ppo")
    with pytest.raises(ValueError, match="key=value"):
        rl.parse_algo("achgn[horizon]")
    with pytest.raises(UnknownEnvironmentError):
        rl.main(["--preset", "smoke", "--systems", "pendulumm", "--report-only"])


def test_smoke_benchmark_end_to_end_and_resume(tmp_path, capsys):
    argv = ["--preset", "smoke", "--timesteps", "300", "--eval-freq", "150", "--jobs", "2", "--output", str(tmp_path)]
    result = rl.main(argv)
    assert "2 to run" in capsys.readouterr().out
    csvs = sorted((tmp_path / "runs").glob("*/*/seed0.csv"))
    assert [path.parent.name for path in csvs] == ["achgn", "sac"]
    assert (tmp_path / "learning_curves.png").stat().st_size > 10_000
    for path in csvs:
        with path.open() as file:
            rows = list(csv.DictReader(file))
        evals = [row for row in rows if row["kind"] == "eval"]
        assert [int(row["timestep"]) for row in evals] == [150, 300]
        assert sum(row["kind"] == "episode" for row in rows) == 3  # 100-step episodes
        assert json.loads(path.with_suffix(".json").read_text())["ms_per_step"] > 0
    # The summary agrees with the CSVs: recompute the regret from them.
    runs = {run.algo: run for run in rl.read_runs(tmp_path)}
    best = max(rl.final_return(run.eval_returns) for run in runs.values())
    table = {row["algo"]: row for row in csv.DictReader((tmp_path / "summary.csv").open())}
    for algo, run in runs.items():
        assert float(table[algo]["regret"]) == pytest.approx(rl.global_normalized_regret(run.episode_returns, best))
        assert float(table[algo]["best_return"]) == pytest.approx(best)
    assert {row["algo"] for row in result["rows"]} == {"sac", "achgn"}
    assert "python -m sb3_achgn.benchmarks.rl --preset smoke" in (tmp_path / "summary.md").read_text()

    # Started again: nothing to run, the finished runs untouched.
    stamps = [path.stat().st_mtime_ns for path in csvs]
    rl.main(argv)
    assert "2 already finished, 0 to run" in capsys.readouterr().out
    assert [path.stat().st_mtime_ns for path in csvs] == stamps

    # Started again with another budget: refused, naming the difference; nothing rewritten, settings.json included.
    settings = (tmp_path / "settings.json").read_text()
    with pytest.raises(ValueError, match=r"timesteps 300 \(asked: 400\).*another --output"):
        rl.main([*argv[:3], "400", *argv[4:]])
    with pytest.raises(ValueError, match=r"eval_episodes 1 \(asked: 2\)"):
        rl.main([*argv, "--eval-episodes", "2"])
    assert (tmp_path / "settings.json").read_text() == settings
    assert [path.stat().st_mtime_ns for path in csvs] == stamps


def test_same_seed_same_run(tmp_path):
    preset = rl.PRESETS["smoke"]
    preset = rl.replace(preset, timesteps=10_000, system_timesteps={"pendulum": 200}, eval_freq=100)
    first = rl.run_one("pendulum", "sac", 3, preset, tmp_path / "a")
    second = rl.run_one("pendulum", "sac", 3, preset, tmp_path / "b")
    assert first["timesteps"] == second["timesteps"] == 200  # the system's own budget
    a = rl.read_run(rl.run_path(tmp_path / "a", "pendulum", "sac", 3))
    b = rl.read_run(rl.run_path(tmp_path / "b", "pendulum", "sac", 3))
    np.testing.assert_array_equal(a.eval_returns, b.eval_returns)
    np.testing.assert_array_equal(a.episode_returns, b.episode_returns)
    assert a.eval_steps.tolist() == [100, 200]


def test_per_system_budgets():
    def preset(*argv):
        return rl.preset_from_args(rl.build_parser().parse_args(["--preset", "cpu", *argv]))

    cpu = preset()
    assert [cpu.steps_for(s) for s in ("pendulum", "reacher", "cartpole")] == [20_000, 10_000, 10_000]
    assert preset("--timesteps", "500").steps_for("pendulum") == 500  # --timesteps: every system
    both = preset("--system-timesteps", "reacher=300", "--system-timesteps", "cartpole=400")
    assert [both.steps_for(s) for s in ("pendulum", "reacher", "cartpole")] == [20_000, 300, 400]
    with pytest.raises(ValueError, match="SYSTEM=STEPS"):
        preset("--system-timesteps", "reacher=many")
    with pytest.raises(ValueError, match="'acrobot', which is not among the systems"):
        preset("--system-timesteps", "acrobot=300")
    # The preset's own pendulum budget does not get in the way of a run without the pendulum.
    assert preset("--systems", "reacher", "--system-timesteps", "reacher=300").steps_for("reacher") == 300


def test_checkpoints_take_each_seeds_last_evaluation_before_them():
    runs = [make_run("sac", 0, [10, 20, 30, 40], [0]), make_run("sac", 1, [30, 40, 50, 60], [0])]
    (row,) = rl.checkpoint_returns(runs, fractions=(0.2, 0.5, 1.0))
    # Budget 400 steps: at 80 no evaluation yet; at 200 the evaluations of step 200; at 400 the last ones.
    assert sorted(row["returns"]) == [200, 400]
    assert row["returns"][200][0] == pytest.approx(30.0) and row["returns"][400][0] == pytest.approx(50.0)
    assert "| SAC | 30.0 ± " in rl.markdown_checkpoints([row])


def test_seeds_are_a_list_and_an_empty_benchmark_is_refused():
    args = rl.build_parser().parse_args(["--preset", "smoke", "--seeds", "0"])
    assert rl.preset_from_args(args).seeds == (0,)  # one seed, 0: not a count
    args = rl.build_parser().parse_args(["--preset", "smoke", "--seeds", "3, 5"])
    assert rl.preset_from_args(args).seeds == (3, 5)
    with pytest.raises(ValueError, match="nothing to run"):
        rl.preset_from_args(rl.build_parser().parse_args(["--preset", "smoke", "--algos", " "]))


def test_crossq_and_tqc_specs_labels_and_bases():
    assert rl.split_algo("crossq:achgn") == ("crossq", "achgn")
    assert rl.split_algo("achgn") == rl.split_algo("sac:achgn") == ("sac", "achgn")
    assert rl.split_algo("tqc") == ("tqc", None)
    assert rl.parse_algo("tqc:dnn_residual[real_ratio=0.2]") == ("tqc:dnn_residual", {"real_ratio": 0.2})
    assert rl.algo_label("crossq:achgn[real_ratio=0.2]") == "ACHGNDynaCrossQ-achgn[real_ratio=0.2]"
    assert [rl.algo_label(a) for a in ("sac", "achgn", "crossq", "tqc:lnn")] == [
        "SAC", "ACHGNDyna-achgn", "CrossQ", "ACHGNDynaTQC-lnn",
    ]  # fmt: skip
    keywords = frozenset({"real_ratio", "rollout_horizon"})
    assert rl.base_of("crossq:achgn[gradient_steps=4,real_ratio=0.2]", keywords) == "crossq[gradient_steps=4]"
    assert rl.base_of("dnn[rollout_horizon=5]", keywords) == "sac" and rl.base_of("tqc", keywords) is None
    for bad in ("crossq:ppo", "ppo:achgn", "td3"):
        with pytest.raises(ValueError, match="unknown algorithm"):
            rl.parse_algo(bad)
    with pytest.raises(ValueError, match="cannot read the algorithm 'crossq:'"):
        rl.parse_algo("crossq:")


def test_iqm_and_the_model_effect_by_hand():
    runs = [
        make_run("crossq", 0, [0, 1, 2], [0, 0]), make_run("crossq", 1, [600, 3, 100], [0, 0]),
        make_run("crossq:dnn[real_ratio=0.2]", 0, [800, 900, 1000], [500, 900], ms=30.0),
        make_run("crossq:dnn[real_ratio=0.2]", 1, [0, 800, 900], [0, 900], ms=30.0),
        make_run("crossq[gradient_steps=2]", 0, [900, 900, 900], [0, 0]),  # not the Dyna's base: other updates
    ]  # fmt: skip
    rows = rl.summarize(runs, {"pendulum": 700.0}, last=2)
    by_algo = {row["algo"]: row for row in rows}
    # crossq's last two evaluations pooled: [1, 2, 3, 100]; the 25 %-trimmed mean drops 1 and 100
    assert by_algo["crossq"]["final_return_iqm"] == pytest.approx(2.5)
    effects = rl.model_effect(rows)
    assert len(effects) == 1 and effects[0]["base"] == "crossq" and effects[0]["dyna"] == "crossq:dnn[real_ratio=0.2]"
    assert effects[0]["dyna_steps"] == [100, 200] and effects[0]["base_steps"] == [None, None]
    assert effects[0]["steps_ratio"] is None  # the base never reached the threshold
    assert effects[0]["ms_ratio"] == pytest.approx(3.0)
    reached = [make_run("crossq", 0, [0, 800], [0]), make_run("crossq:dnn", 0, [800, 800], [0])]
    (effect,) = rl.model_effect(rl.summarize(reached, {"pendulum": 700.0}, last=1))
    assert effect["steps_ratio"] == pytest.approx(0.5)  # 100 steps with the model against 200 without
    assert "The world model's effect" in rl.markdown_summary(rows, "cmd", rl.machine_info())


@pytest.mark.parametrize(("algo", "dyna"), [("crossq:dnn_residual", True), ("tqc", False)])
def test_crossq_and_tqc_runs_build_their_agent(algo, dyna, tmp_path):
    preset = rl.replace(
        rl.PRESETS["smoke"], system_timesteps={"pendulum": 200}, eval_freq=200,
        dyna_kwargs={**rl.PRESETS["smoke"].dyna_kwargs, "model_train_freq": 50},
    )  # fmt: skip
    summary = rl.run_one("pendulum", algo, 0, preset, tmp_path)
    assert summary["timesteps"] == 200
    assert (summary["world_model_failures"] == 0) is dyna  # only a Dyna agent has a world model
    assert (summary["world_model_replay_mae"] is not None) is dyna

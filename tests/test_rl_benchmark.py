"""The RL benchmark: regret against hand-computed values, the summary against the runs' CSVs, resuming."""

import csv
import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from rliable.metrics import aggregate_iqm

from sb3_achgn.benchmarks import rl, rl_metrics, rl_report
from sb3_achgn.benchmarks.common import machine_info
from sb3_achgn.benchmarks.rl_runs import whole_range_model_error
from sb3_achgn.envs.systems import UnknownEnvironmentError

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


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


def make_run(algo, seed, evals, episodes, ms=10.0, system="pendulum"):
    evals, episodes = np.asarray(evals, float), np.asarray(episodes, float)
    return rl.Run(system, algo, seed, np.arange(1, len(evals) + 1) * 100, evals, np.arange(len(episodes)), episodes, ms)


def test_steps_and_seconds_to_threshold_count_a_miss_at_the_budget():
    def timed(seed, evals, seconds, total):
        return replace(make_run("sac", seed, evals, [0]), eval_seconds=np.array(seconds), train_seconds=total)

    hit = timed(0, [-900, -150, -120], [5.0, 9.0, 14.0], 15.0)
    miss = timed(1, [-900, -700, -400], [4.0, 8.0, 12.0], 13.0)
    assert rl.seconds_to_threshold(hit, -200.0) == 9.0  # the evaluation at step 200
    assert rl.seconds_to_threshold(miss, -200.0) == 13.0  # the whole run's training time
    assert rl.seconds_to_threshold(make_run("sac", 2, [0], [0]), -200.0) is None  # written before runs were timed
    (row,) = rl.time_to_threshold([hit, miss], {"pendulum": -200.0, "cartpole": 100.0})
    assert (row["algo"], row["seeds"], row["reached"]) == ("sac", 2, 1)
    # Steps 200 and 300 (the miss at its last evaluation), seconds 9 and 13: Student-t with 1 degree of freedom.
    assert row["steps"] == pytest.approx((250.0, 12.7062 * 50.0), rel=1e-4)
    assert row["seconds"] == pytest.approx((11.0, 12.7062 * 2.0), rel=1e-4)
    assert rl.time_to_threshold([hit], {}) == []  # no threshold, no row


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
    # Final returns 600 and 800: standard error 141.42 / sqrt(2) = 100; Student-t with 1 degree of freedom: 12.706.
    assert rows["sac"]["final_return_ci95"] == pytest.approx(12.7062 * 100.0, rel=1e-4)
    assert rows["achgn"]["final_return_ci95"] == 0.0  # one seed: no interval


def test_algorithm_specs_and_bad_names():
    assert rl.parse_algo("sac") == ("sac", {})
    assert rl.parse_algo("achgn[rollout_horizon=5, real_ratio=0.25]") == (
        "achgn",
        {"rollout_horizon": 5, "real_ratio": 0.25},
    )
    # The bracket items are the KEY=VALUE items of the other flags: a list value keeps its commas.
    assert rl.parse_algo("sac[policy_kwargs={'net_arch': [64, 64]},tau=0.01]") == (
        "sac",
        {"policy_kwargs": {"net_arch": [64, 64]}, "tau": 0.01},
    )
    assert rl.split_top_level("sac,achgn[a=1,b=2],dnn") == ["sac", "achgn[a=1,b=2]", "dnn"]
    with pytest.raises(ValueError, match="unknown algorithm 'ppo'"):
        rl.parse_algo("ppo")
    with pytest.raises(ValueError, match="'horizon': write KEY=VALUE"):
        rl.parse_algo("achgn[horizon]")
    with pytest.raises(SystemExit) as exit_info:  # argparse's usage error, before any run
        rl.main(["--preset", "smoke", "--systems", "pendulumm", "--report-only"])
    assert exit_info.value.code == 2
    with pytest.raises(UnknownEnvironmentError):
        parse("--systems", "pendulumm")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--threshold", "nosuch=3"], "--threshold names 'nosuch', which is not among the systems pendulum"),
        (["--timesteps", "-5"], "argument --timesteps: -5 is below 1"),
        (["--timesteps", "0"], "argument --timesteps: 0 is below 1"),
        (["--seeds", "a"], "--seeds takes comma-separated integers, e.g. --seeds 0,1,2; got 'a'"),
        (["--jobs", "0"], "argument --jobs: 0 is below 1"),
        (["--eval-freq", "many"], "argument --eval-freq: 'many' is not an integer"),
        (["--output", "FILE/runs"], "--output: FILE/runs cannot be made: FILE is a file"),
    ],
)
def test_bad_arguments_are_usage_errors(argv, message, tmp_path, capsys):
    (tmp_path / "FILE").write_text("")
    argv = [item.replace("FILE", str(tmp_path / "FILE")) for item in argv]
    with pytest.raises(SystemExit) as exit_info:
        rl.main(["--preset", "smoke", "--output", str(tmp_path / "out"), *argv])
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert message.replace("FILE", str(tmp_path / "FILE")) in error and "Traceback" not in error
    assert not (tmp_path / "out").exists()  # nothing ran, nothing was written


def parse(*argv):
    return rl.preset_from_args(rl.build_parser().parse_args(["--preset", "smoke", *argv]))


def test_keyword_flags_take_key_value_items():
    preset = parse(
        "--sac-kwargs", "gradient_steps=10", 'policy_kwargs={"net_arch": [256, 256]}', "--dyna-kwargs",
        "rollout_horizon=5", "real_ratio=0.25",
    )  # fmt: skip
    assert preset.sac_kwargs == {"gradient_steps": 10, "policy_kwargs": {"net_arch": [256, 256]}}
    assert preset.dyna_kwargs == {"rollout_horizon": 5, "real_ratio": 0.25}  # replaces the preset's
    with pytest.raises(ValueError, match="KEY=VALUE items, not JSON"):
        parse("--sac-kwargs", '{"gradient_steps": 1}')
    with pytest.raises(ValueError, match="cannot read the --dyna-kwargs item 'horizon'"):
        parse("--dyna-kwargs", "horizon")
    # --threshold: KEY=VALUE items too, numbers only; the others keep their defaults.
    thresholds = rl.thresholds_from_args(["pendulum=300", "cartpole=-5"])
    assert thresholds["pendulum"] == 300.0 and thresholds["cartpole"] == -5.0
    assert thresholds["reacher"] == rl.THRESHOLDS["reacher"]
    with pytest.raises(ValueError, match="SYSTEM=VALUE"):
        rl.thresholds_from_args(["pendulum=high"])


def test_run_folders_of_the_committed_results_are_found_again():
    # Resuming and --report-only find a run by run_path(system, algo spec, seed): every committed run must be there.
    metas = sorted(RESULTS.glob("rl-*/**/runs/*/*/seed*.json"))
    assert len(metas) > 50
    for path in metas:
        meta = json.loads(path.read_text())
        output = path.parents[3]
        assert rl.run_path(output, meta["system"], meta["algo"], meta["seed"]).with_suffix(".json") == path
    assert rl.slug("dnn_residual[real_ratio=0.5,rollout_freq=25]") == "dnn_residual-real_ratio=0.5-rollout_freq=25"


def test_runs_are_read_in_seed_order_not_file_name_order(tmp_path):
    committed = RESULTS / "rl-pendulum-v1-lnn" / "runs" / "Pendulum-v1" / "sac"
    for seed in (10, 2, 1):  # seed10.json sorts before seed2.json as a file name
        for suffix in (".csv", ".json"):
            target = tmp_path / "runs" / "Pendulum-v1" / "sac" / f"seed{seed}{suffix}"
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(committed / f"seed{seed}{suffix}", target)
    assert [run.seed for run in rl.read_runs(tmp_path)] == [1, 2, 10]


def test_smoke_benchmark_end_to_end_and_resume(tmp_path, capsys):
    argv = ["--preset", "smoke", "--timesteps", "300", "--eval-freq", "150", "--jobs", "2", "--output", str(tmp_path)]
    result = rl.main(argv)
    assert "2 to run" in capsys.readouterr().out
    csvs = sorted((tmp_path / "runs").glob("*/*/seed0.csv"))
    assert [path.parent.name for path in csvs] == ["achgn", "sac"]
    for figure in ("learning_curves.png", "performance_profile.png"):
        assert (tmp_path / figure).stat().st_size > 10_000
    for path in csvs:
        with path.open() as file:
            rows = list(csv.DictReader(file))
        evals = [row for row in rows if row["kind"] == "eval"]
        assert [int(row["timestep"]) for row in evals] == [150, 300]
        assert sum(row["kind"] == "episode" for row in rows) == 3  # 100-step episodes
        meta = json.loads(path.with_suffix(".json").read_text())
        assert meta["timesteps"] == 300 and meta["preset"]["eval_freq"] == 150
        assert meta["preset"]["dyna_kwargs"] == rl.PRESETS["smoke"].dyna_kwargs
    # The summary agrees with the CSVs: recompute the regret and the normalized score from them.
    runs = {run.algo: run for run in rl.read_runs(tmp_path)}
    best = max(rl.final_return(run.eval_returns) for run in runs.values())
    table = {row["algo"]: row for row in csv.DictReader((tmp_path / "summary.csv").open())}
    aggregate = {row["algo"]: row for row in result["aggregate"]}
    for algo, run in runs.items():
        assert float(table[algo]["regret"]) == pytest.approx(rl.global_normalized_regret(run.episode_returns, best))
        assert float(table[algo]["best_return"]) == pytest.approx(best)
        score = 1 - (best - rl.final_return(run.eval_returns)) / abs(best)
        assert aggregate[algo]["iqm"] == pytest.approx(score)  # one run: the IQM is its score
    profile = list(csv.DictReader((tmp_path / "performance_profile.csv").open()))
    assert {row["algo"] for row in profile} == {"sac", "achgn"} and len(profile) == 2 * 101
    assert {row["algo"] for row in result["rows"]} == {"sac", "achgn"}
    summary = (tmp_path / "summary.md").read_text()
    assert "python -m sb3_achgn.benchmarks.rl --preset smoke" in summary
    # Every table names its interval.
    assert summary.count("Student-t interval over seeds") == 4 and summary.count("stratified-bootstrap") == 1
    # The wall-clock to the threshold is the CSV's: the first evaluation at or above it, else the whole run's.
    times = {row["algo"]: row for row in json.loads((tmp_path / "summary.json").read_text())["time_to_threshold"]}
    for algo, run in runs.items():
        threshold = rl.THRESHOLDS["pendulum"]
        assert times[algo]["seconds"][0] == pytest.approx(rl.seconds_to_threshold(run, threshold))
        assert run.eval_seconds[-1] <= run.train_seconds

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
    preset = replace(rl.PRESETS["smoke"], timesteps=10_000, system_timesteps={"pendulum": 200}, eval_freq=100)
    first = rl.run_one("pendulum", "sac", 3, preset, tmp_path / "a")
    second = rl.run_one("pendulum", "sac", 3, preset, tmp_path / "b")
    assert first["timesteps"] == second["timesteps"] == 200  # the system's own budget
    a = rl.read_run(rl.run_path(tmp_path / "a", "pendulum", "sac", 3))
    b = rl.read_run(rl.run_path(tmp_path / "b", "pendulum", "sac", 3))
    np.testing.assert_array_equal(a.eval_returns, b.eval_returns)
    np.testing.assert_array_equal(a.episode_returns, b.episode_returns)
    assert a.eval_steps.tolist() == [100, 200]
    # Read back exactly as written (the CSV's text, not a rounded float).
    with rl.run_path(tmp_path / "a", "pendulum", "sac", 3).with_suffix(".csv").open() as file:
        written = [float(row["return"]) for row in csv.DictReader(file) if row["kind"] == "episode"]
    assert a.episode_returns.tolist() == written


def test_per_system_budgets():
    def preset(*argv):
        return rl.preset_from_args(rl.build_parser().parse_args(["--preset", "cpu", *argv]))

    cpu = preset()
    assert [cpu.steps_for(s) for s in ("pendulum", "reacher", "cartpole")] == [20_000, 10_000, 10_000]
    assert preset("--timesteps", "500").steps_for("pendulum") == 500  # --timesteps: every system
    both = preset("--system-timesteps", "reacher=300", "--system-timesteps", "cartpole=400")
    assert [both.steps_for(s) for s in ("pendulum", "reacher", "cartpole")] == [20_000, 300, 400]
    assert preset("--system-timesteps", "reacher=300", "cartpole=400") == both  # several items after one flag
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
    assert re.search(r"\| SAC +\| 30\.0 ± ", rl.markdown_checkpoints([row]))


def test_seeds_are_a_list_and_an_empty_benchmark_is_refused():
    assert parse("--seeds", "0").seeds == (0,)  # one seed, 0: not a count
    assert parse("--seeds", "3, 5").seeds == (3, 5)
    with pytest.raises(ValueError, match="nothing to run"):
        parse("--algos", " ")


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
    assert "The world model's effect" in rl.markdown_summary(rows, "cmd", machine_info())


def test_normalized_scores_by_hand():
    assert rl.normalized_score(100.0, 200.0) == pytest.approx(0.5)  # R / R* where R* > 0
    # Negative returns: 1 at R*, one less per |R*| lost, so that higher is still better.
    assert rl.normalized_score(-200.0, -200.0) == pytest.approx(1.0)
    assert rl.normalized_score(-300.0, -200.0) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="undefined"):
        rl.normalized_score(1.0, 0.0)
    runs = [
        make_run("sac", 0, [100], [0]), make_run("sac", 1, [300], [0]),  # R* on pendulum: sac's mean, 200
        make_run("achgn", 0, [50], [0]), make_run("achgn", 1, [150], [0]),
        make_run("sac", 0, [-400], [0], system="reacher"), make_run("sac", 1, [-100], [0], system="reacher"),
        make_run("achgn", 1, [-150], [0], system="reacher"),  # seed 0 missing on reacher: R* = -150
        make_run("dnn", 0, [10], [0]),  # not run on reacher
    ]  # fmt: skip
    matrices, systems, notes = rl.score_matrices(runs, last=1)
    assert systems == ["pendulum", "reacher"]
    np.testing.assert_allclose(matrices["sac"], [[0.5, 1 - 250 / 150], [1.5, 1 + 50 / 150]])
    np.testing.assert_allclose(matrices["achgn"], [[0.75, 1.0]])  # only seed 1 ran on both systems
    assert "dnn" not in matrices and any(note.startswith("dnn left out") for note in notes)


def test_stratified_bootstrap_by_hand():
    # Two runs of one task, scores 0 and 1: a resample's mean is 0, 1/2 or 1 (probabilities 1/4, 1/2, 1/4), so the
    # 95 % percentile interval of the mean is [0, 1].
    (row,) = rl_metrics.aggregate_scores({"a": np.array([[0.0], [1.0]])}, reps=4000)
    assert (row["mean"], row["mean_low"], row["mean_high"]) == (0.5, 0.0, 1.0)
    # Stratified: each task resampled from its own runs. All of task 0 scores 0 and all of task 1 scores 1, so every
    # resample has mean 1/2 exactly (pooling the runs would not).
    (row,) = rl_metrics.aggregate_scores({"a": np.array([[0.0, 1.0], [0.0, 1.0], [0.0, 1.0]])}, reps=500)
    assert (row["mean"], row["mean_low"], row["mean_high"]) == (0.5, 0.5, 0.5)
    # The same seed, the same interval; another seed, another one; the caller's NumPy state is left alone.
    noisy = {"a": np.random.default_rng(1).normal(size=(5, 3))}
    np.random.seed(123)  # noqa: NPY002
    expected_next = np.random.random()  # noqa: NPY002
    np.random.seed(123)  # noqa: NPY002
    first = rl_metrics.aggregate_scores(noisy, reps=500)
    assert np.random.random() == expected_next  # noqa: NPY002
    assert first == rl_metrics.aggregate_scores(noisy, reps=500)
    assert first != rl_metrics.aggregate_scores(noisy, reps=500, seed=1)
    assert first[0]["iqm"] == pytest.approx(aggregate_iqm(noisy["a"]))  # rliable's point estimate
    assert first[0]["iqm_low"] < first[0]["iqm"] < first[0]["iqm_high"]


def test_performance_profile_by_hand():
    matrices = {"a": np.array([[0.2, 0.8], [0.4, 1.2]])}
    taus = np.array([0.0, 0.3, 0.5, 1.0, 1.5])
    profile = rl_metrics.performance_profiles(matrices, taus)["a"]
    # Fraction of the four scores above each tau: all, 3 of 4 (0.4, 0.8, 1.2), 2, 1 (1.2), none.
    np.testing.assert_allclose(profile["fraction"], [1.0, 0.75, 0.5, 0.25, 0.0])
    assert np.all(profile["low"] <= profile["fraction"]) and np.all(profile["fraction"] <= profile["high"])
    assert profile["low"][0] == profile["high"][0] == 1.0  # every resample is above 0


def rebuild_committed_report(name, tmp_path):
    """The report of the committed runs of ``docs/results/<name>``, rebuilt in ``tmp_path`` with today's code."""
    committed = RESULTS / name
    shutil.copytree(committed / "runs", tmp_path / "runs")
    settings = json.loads((committed / "settings.json").read_text())
    result = rl.report(tmp_path, dict(rl.THRESHOLDS), settings["command"])
    # The report code reads results written before it: rebuilt, the committed summary.csv comes back byte for byte.
    assert (tmp_path / "summary.csv").read_bytes() == (committed / "summary.csv").read_bytes()
    return result


def test_report_of_committed_results_reproduces_their_summary(tmp_path):
    rebuild_committed_report("rl-pendulum-v1-contrib", tmp_path)


def test_world_model_errors_by_hand(tmp_path):
    def dyna(seed, errors, replay):
        run = make_run("achgn", seed, [0, 0], [0])
        return replace(run, model_error_steps=np.array([100, 200]), model_errors=np.array(errors), replay_mae=replay)

    runs = [
        dyna(0, [0.5, 0.25], {"one_step": 0.1, "mean_1_to_32": 2.0}),
        dyna(1, [0.5, 0.125], {"one_step": 0.1, "mean_1_to_32": float("nan")}),  # ran off: counted as infinite
        dyna(2, [0.5, 1.0], None),
        make_run("sac", 0, [0, 0], [0]),  # no world model: no row
    ]
    (row,) = rl_metrics.model_errors(runs)
    assert row["algo"] == "achgn" and row["seeds"] == [0, 1, 2]
    assert row["whole_range_one_step"] == [0.25, 0.125, 1.0] and row["whole_range_median"] == 0.25
    assert row["replay_1_to_32"][0] == 2.0 and row["replay_1_to_32"][2] is None
    assert row["replay_one_step"] == [0.1, 0.1, None] and row["replay_one_step_median"] == 0.1
    assert row["replay_median"] == float("inf")  # the median of 2 and inf
    assert rl_metrics.model_errors([make_run("sac", 0, [0], [0])]) == []
    # Without a measured world model there is no figure, and no file.
    assert rl_report.plot_model_errors([make_run("sac", 0, [0], [0])], tmp_path / "model_error.png") is None
    assert not (tmp_path / "model_error.png").exists()


def test_report_tables_and_draws_the_world_models_error_from_the_runs(tmp_path):
    result = rebuild_committed_report("rl-pendulum-v1-mech-configuration", tmp_path)
    names = ["learning_curves.png", "performance_profile.png", "model_error.png"]
    assert result["figures"] == [tmp_path / name for name in names]  # what it drew, each written
    assert (tmp_path / "model_error.png").stat().st_size > 10_000
    (row,) = json.loads((tmp_path / "summary.json").read_text())["model_errors"]  # SAC has no model
    assert row["algo"] == "achgn_mech" and row["seeds"] == [10, 11, 12, 13, 14]
    for seed, whole, replay in zip(row["seeds"], row["whole_range_one_step"], row["replay_1_to_32"], strict=True):
        path = rl.run_path(tmp_path, "Pendulum-v1", "achgn_mech", seed)
        meta = json.loads(path.with_suffix(".json").read_text())
        assert replay == meta["world_model_replay_mae"]["mean_1_to_32"]
        assert row["replay_one_step"][row["seeds"].index(seed)] == meta["world_model_replay_mae"]["one_step"]
        with path.with_suffix(".csv").open() as file:
            last = [float(r["return"]) for r in csv.DictReader(file) if r["kind"] == "whole_range_mae"][-1]
        assert whole == last
    assert row["replay_median"] == sorted(row["replay_1_to_32"])[2]
    assert "## The world model's error" in (tmp_path / "summary.md").read_text()


@pytest.mark.parametrize(("algo", "dyna"), [("crossq:dnn_residual", True), ("tqc", False)])
def test_crossq_and_tqc_runs_build_their_agent(algo, dyna, tmp_path):
    preset = replace(
        rl.PRESETS["smoke"], system_timesteps={"pendulum": 200}, eval_freq=200,
        dyna_kwargs={**rl.PRESETS["smoke"].dyna_kwargs, "model_train_freq": 50},
    )  # fmt: skip
    summary = rl.run_one("pendulum", algo, 0, preset, tmp_path)
    assert summary["timesteps"] == 200
    assert (summary["world_model_failures"] == 0) is dyna  # only a Dyna agent has a world model
    assert (summary["world_model_replay_mae"] is not None) is dyna
    # The one-step error from whole-range states against the exact step: a Dyna's only.
    whole_range = summary["world_model_whole_range_mae"]
    assert whole_range is None if not dyna else 0.0 < whole_range < float("inf")
    assert summary["nonfinite_updates"] is None  # only the Dreamer skips non-finite behaviour updates


def test_whole_range_error_is_against_pendulums_own_step():
    from sb3_achgn import ACHGNDyna

    agent = ACHGNDyna("MlpPolicy", "Pendulum-v1", world_model="dnn_residual", ensemble_size=2, n_elites=2, seed=0)
    last = f"net.{len(agent.world_model.member(0).net) - 1}."  # both members' output layers zeroed: s' = s
    with th.no_grad():
        for name, value in agent.world_model.members.named_parameters():
            if name.startswith(last):
                value.zero_()
    error = whole_range_model_error(agent, "Pendulum-v1", seed=3, n=64)
    # The same draws by hand, each stepped by Gymnasium's PendulumEnv from its state, torques in newtons-metres.
    rng = np.random.default_rng(3)
    observations = agent.whole_range_starts(64, rng)
    actions = rng.uniform(-1.0, 1.0, size=(64, 1)).astype(np.float32)
    env = gym.make("Pendulum-v1").unwrapped
    env.reset(seed=0)
    gaps = []
    for obs, action in zip(observations.astype(np.float32), actions, strict=True):
        env.state = np.array([np.arctan2(obs[1], obs[0]), obs[2]], dtype=np.float64)
        next_obs, *_ = env.step(env.max_torque * action)
        gaps.append(np.abs(next_obs - obs))
    assert error == pytest.approx(float(np.mean(gaps)), rel=1e-5)


def test_dreamer_specs_and_runs(tmp_path):
    assert rl.split_algo("dreamer:lnn") == ("dreamer", "lnn")
    assert rl.algo_label("dreamer:achgn[imagination_horizon=8]") == "ACHGNDreamer-achgn[imagination_horizon=8]"
    assert rl.base_of("dreamer:achgn", frozenset()) is None  # no model-free base to compare with
    for bad in ("dreamer", "dreamer:ppo"):
        with pytest.raises(ValueError, match="dreamer:<world model>"):
            rl.parse_algo(bad)
    # SB3 writes into the policy_kwargs it is given (use_sde): the run's JSON must record the preset's own.
    preset = replace(
        rl.PRESETS["smoke"], system_timesteps={"pendulum": 200}, eval_freq=200, learning_starts=100,
        sac_kwargs={"policy_kwargs": {"net_arch": [32, 32]}},
        dreamer_kwargs={"model_train_freq": 50, "model_gradient_steps": 5, "imagination_horizon": 2, "batch_size": 8},
    )  # fmt: skip
    summary = rl.run_one("pendulum", "dreamer:dnn", 0, preset, tmp_path)
    assert summary["preset"]["sac_kwargs"] == {"policy_kwargs": {"net_arch": [32, 32]}}
    assert summary["preset"]["dreamer_kwargs"]["imagination_horizon"] == 2
    assert summary["world_model_failures"] == 0 and summary["world_model_replay_mae"] is not None
    assert summary["nonfinite_updates"] == 0
    path = rl.run_path(tmp_path, "pendulum", "dreamer:dnn", 0)
    rl.check_finished_run(path, preset, "pendulum")  # the same settings resume
    with pytest.raises(ValueError, match="dreamer_kwargs"):
        rl.check_finished_run(path, replace(preset, dreamer_kwargs={}), "pendulum")


def test_pixel_runs_observe_frames_and_score_the_model_on_predicted_frames_only(tmp_path):
    preset = replace(
        rl.PRESETS["pixels-cpu"], frame_size=16, system_timesteps={}, timesteps=160, eval_freq=160, eval_episodes=1,
        learning_starts=60, max_episode_steps=40, sac_kwargs={"batch_size": 8, "buffer_size": 200},
        dyna_kwargs={
            "ensemble_size": 1, "n_elites": 1, "model_train_freq": 60, "model_gradient_steps": 5,
            "model_batch_size": 4, "model_max_windows": 50, "branches_per_step": 2, "imagined_buffer_steps": 20,
            "world_model_kwargs": {"conv_width": 8, "hidden_size": 32, "hamiltonian_sizes": (32, 32)},
        },
    )  # fmt: skip
    summary = rl.run_one("pendulum", "pixel_achgn", 0, preset, tmp_path)
    assert summary["preset"]["frame_size"] == 16 and summary["world_model_failures"] == 0
    error = summary["world_model_replay_mae"]
    # The window's seed frames are given, not predicted: the first predicted frame has an error of its own.
    assert error is not None and 0.0 < error["one_step"] <= 1.0 and 0.0 < error["mean_1_to_32"] <= 1.0
    path = rl.run_path(tmp_path, "pendulum", "pixel_achgn", 0)
    with pytest.raises(ValueError, match="frame_size"):
        rl.check_finished_run(path, replace(preset, frame_size=None), "pendulum")

"""The tuner (``python -m sb3_achgn.tune``): studies end to end on tiny budgets, shared storages, clear errors.

Trials run on the smoke preset shortened to 20 gradient steps (validation at 10 and 20), about a second each;
the study that prunes runs 40 (validation at 10, 20, 30 and 40: the pruner's warm-up is three evaluations).
The PostgreSQL tests start a throwaway server on loopback from Debian's ``postgresql`` package (``make test``
installs it where it can) and are skipped, with the reason printed, where its binaries or a driver are missing.
"""

from __future__ import annotations

import csv
import glob
import os
import pwd
import shutil
import socket
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import optuna
import pytest
import torch as th
import yaml
from optuna.trial import TrialState

from sb3_achgn.benchmarks.supervised import read_world_model_kwargs
from sb3_achgn.dyna import ACHGNDyna
from sb3_achgn.tune import (
    CONSTRAINTS,
    SearchSpace,
    StorageError,
    TuneError,
    main,
    make_pruner,
    open_storage,
    sampler_seed,
    world_model_entry,
)
from sb3_achgn.tune import objectives as objectives_module
from sb3_achgn.tune.presets import FIELD_HELP, PRESETS, preset_fields
from sb3_achgn.tune.tuner import make_preset
from sb3_achgn.world_models import make_world_model

TINY = ["--env", "pendulum", "--preset", "smoke", "--gradient-steps", "20", "--eval-every", "10"]
"""Trials of about a second: the smoke data, 20 gradient steps, validation at steps 10 and 20."""
ENV_ID = "sb3_achgn/Pendulum-v0"


def states(study: optuna.Study) -> dict[TrialState, int]:
    counts: dict[TrialState, int] = {}
    for trial in study.trials:
        counts[trial.state] = counts.get(trial.state, 0) + 1
    return counts


def load(storage: str, name: str) -> optuna.Study:
    return optuna.load_study(study_name=name, storage=open_storage(storage))


# -- the search space --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("on", "name"),
    [((), "achgn"), (("poisson",), "achgn_poiss"), (("action_norm",), "achgn_act"),
     (("contrastive",), "achgn_contr"), (("poisson", "action_norm", "contrastive"), "achgn_all"),
     (("poisson", "contrastive"), "achgn")],
)  # fmt: skip
def test_the_variant_follows_from_the_constraints_switched_on(on: tuple[str, ...], name: str):
    kwargs = {"poisson": False, "k_poisson": 0.02, "action_norm": False, "k_action": 3.0}
    kwargs |= {"contrastive": False, "k_contrastive": 2e-5, "k_reconstruction": 0.05}
    kwargs |= dict.fromkeys(on, True)
    variant, entry = world_model_entry(kwargs)
    assert variant == name
    model = make_world_model(variant, system="pendulum", **entry)
    expected = {"reconstruction": 0.05}
    expected |= {key: kwargs[k] for key, k in [("poisson", "k_poisson"), ("contrastive", "k_contrastive")] if key in on}
    expected |= {"action_norm": 3.0} if "action_norm" in on else {}
    assert model.thresholds == expected
    off = {"poisson": "k_poisson", "action_norm": "k_action", "contrastive": "k_contrastive"}
    assert not any(threshold in entry for switch, threshold in off.items() if switch not in on)  # unused: left out


def test_ranges_are_log_uniform_around_the_papers_values():
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    trial = study.ask()
    SearchSpace(switches=False, k_reconstruction=True, nu=True).suggest(trial)
    ranges = {name: (d.low, d.high, d.log) for name, d in trial.distributions.items() if hasattr(d, "low")}
    assert ranges["k_poisson"] == pytest.approx((0.001, 0.1, True))
    assert ranges["k_action"] == pytest.approx((0.5, 50.0, True))
    assert ranges["k_contrastive"] == pytest.approx((1e-6, 1e-4, True))
    assert ranges["k_reconstruction"] == pytest.approx((0.002, 0.2, True))
    assert ranges["nu"] == pytest.approx((0.01, 1.0, True))
    assert not {"poisson", "action_norm", "contrastive"} & set(trial.distributions)  # always on: no switch


def test_a_threshold_is_sampled_only_when_its_constraint_is_on():
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    seen = set()
    for _ in range(40):
        trial = study.ask()
        kwargs = SearchSpace().suggest(trial)
        for constraint in CONSTRAINTS.values():
            on = trial.params[constraint.switch]
            assert (constraint.threshold in trial.params) == on == (constraint.threshold in kwargs)
            seen.add((constraint.switch, on))
        study.tell(trial, 0.0)
    assert len(seen) == 2 * len(CONSTRAINTS)  # each switch was seen on and off


def test_the_pruner_waits_for_its_warm_up():
    """Warm-up 30: a trial far worse than the median is not pruned at steps 10 and 20, and is at 30."""
    study = optuna.create_study(pruner=make_pruner(n_startup_trials=1, n_warmup_steps=30))
    good = study.ask()
    for step in (10, 20, 30):
        good.report(1.0, step)
    study.tell(good, 1.0)
    bad = study.ask()
    decisions = []
    for step in (10, 20, 30):
        bad.report(100.0, step)
        decisions.append(bad.should_prune())
    assert decisions == [False, False, True]


def test_a_resumed_study_gets_a_new_sampler_seed():
    assert sampler_seed(7, 0) == 7  # a new study: the seed given
    assert len({sampler_seed(7, 0), sampler_seed(7, 2), sampler_seed(7, 3), sampler_seed(8, 2)}) == 4


# -- a study end to end ------------------------------------------------------------------------------------------
def test_a_study_prunes_records_failures_and_writes_the_best(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
):
    calls = []

    def make_failing_model(name, **kwargs):
        """Trial 3's model produces only NaN losses (the trainer gives up); trial 4's cannot be built at all."""
        calls.append(name)
        if len(calls) == 5:
            raise RuntimeError("injected failure")
        model = make_world_model(name, **kwargs)
        if len(calls) == 4:
            model.loss = lambda observations, actions: (th.tensor(float("nan"), requires_grad=True), {})
        return model

    monkeypatch.setattr(objectives_module, "make_world_model", make_failing_model)
    # Trial 3 gives up after 5 NaN steps, before its first validation at step 10 could prune it instead.
    argv = [*TINY, "--gradient-steps", "40", "--max-consecutive-failures", "5", "--n-trials", "8"]
    argv += ["--pruner-startup-trials", "1", "--seed", "3", "--output", str(output := tmp_path / "run")]
    result = main([*argv, "--no-progress"])
    study = load(str(output / "study.log"), "pendulum-mae")
    counts = states(study)
    assert len(study.trials) == 8
    assert counts[TrialState.PRUNED] >= 1 and counts[TrialState.COMPLETE] >= 1, counts
    assert counts[TrialState.FAIL] == 2, counts
    reasons = [trial.user_attrs.get("fail_reason", "") for trial in study.trials if trial.state == TrialState.FAIL]
    assert reasons[0].startswith("TrainingDivergedError") and "non-finite" in reasons[0]
    assert reasons[1] == "RuntimeError: injected failure"
    trained = [trial for trial in study.trials if "same_as" not in trial.user_attrs]
    pruned = [trial for trial in trained if trial.state == TrialState.PRUNED]
    assert pruned and all(set(trial.intermediate_values) in ({10, 20, 30}, {10, 20, 30, 40}) for trial in pruned)
    complete = [trial for trial in trained if trial.state == TrialState.COMPLETE]
    assert all(set(trial.intermediate_values) == {10, 20, 30, 40} for trial in complete)

    # The best trial, printed and written as a zoo entry that ACHGNDyna and the supervised benchmark take as is.
    best = study.best_trial
    assert result.best is not None and result.best.number == best.number
    printed = capsys.readouterr().out
    assert "Best trial" in printed and f"{best.value:.6g}" in printed
    entry = yaml.safe_load((output / "best.yml").read_text())[ENV_ID]
    name, kwargs = entry["world_model"], entry["world_model_kwargs"]
    assert name == best.user_attrs["world_model"]
    model = make_world_model(name, system="pendulum", **kwargs)
    for key in ("k_poisson", "k_action", "k_contrastive"):
        switch = {"k_poisson": "poisson", "k_action": "action_norm", "k_contrastive": "contrastive"}[key]
        if best.params[switch]:
            assert model.thresholds[switch] == pytest.approx(best.params[key], rel=1e-3)
        else:
            assert switch not in model.thresholds and key not in kwargs
    dyna_keywords = ACHGNDyna.keywords()
    assert set(entry) - {"n_timesteps", "policy"} <= dyna_keywords
    assert read_world_model_kwargs(output / "best.yml") == {("pendulum", name): kwargs}
    for plot in ("optimization_history", "param_importances", "intermediate_values"):
        assert (output / f"{plot}.png").stat().st_size > 5000
    with (output / "trials.csv").open() as file:
        rows = list(csv.DictReader(file))
    assert [row["state"] for row in rows] == [trial.state.name for trial in study.trials]

    # The same flags resume the study; other settings are refused.
    main([*argv[:-2], "--n-trials", "1", "--output", str(output), "--no-progress"])
    assert len(load(str(output / "study.log"), "pendulum-mae").trials) == 9
    with pytest.raises(SystemExit):
        main([*argv, "--tune-nu", "--no-progress"])
    assert "was made with other settings (search_space" in capsys.readouterr().err


def test_the_return_objective_reports_each_evaluation(tmp_path: Path):
    argv = ["--env", "pendulum", "--objective", "return", "--preset", "smoke", "--n-timesteps", "200"]
    argv += ["--n-evaluations", "2", "--n-trials", "2", "--always-on", "--output", str(tmp_path), "--no-progress"]
    result = main(argv)
    trials = result.study.trials
    assert [trial.state for trial in trials] == [TrialState.COMPLETE] * 2
    assert all(set(trial.intermediate_values) == {1, 2} for trial in trials)  # rl_zoo3's: the evaluation's number
    assert result.study.direction == optuna.study.StudyDirection.MAXIMIZE
    entry = yaml.safe_load((tmp_path / "best.yml").read_text())[ENV_ID]
    assert entry["world_model"] == result.best.user_attrs["world_model"]


def test_resuming_with_the_same_command_does_not_replay_trials(tmp_path: Path):
    """The same command twice: the second run's trials are new ones, not the first run's again."""
    argv = [*TINY, "--always-on", "--n-trials", "2", "--seed", "0", "--output", str(tmp_path), "--no-progress"]
    main(argv)
    main(argv)
    trials = load(str(tmp_path / "study.log"), "pendulum-mae").trials
    assert len(trials) == 4
    params = [tuple(sorted(trial.params.items())) for trial in trials]
    assert len(set(params)) == 4, params  # continuous thresholds: a repeat would be a replay
    assert trials[0].user_attrs["sampler_seed"] == 0 and trials[2].user_attrs["sampler_seed"] == sampler_seed(0, 2)


def test_a_configuration_is_trained_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """With the Poisson constraint off a trial has no other parameter; its repeats reuse the first one's value."""
    built = []

    def counting(name, **kwargs):
        built.append(name)
        return make_world_model(name, **kwargs)

    monkeypatch.setattr(objectives_module, "make_world_model", counting)
    argv = [*TINY, "--constraints", "poisson", "--n-trials", "6", "--seed", "1", "--output", str(tmp_path)]
    study = main([*argv, "--no-progress"]).study
    params = [tuple(sorted(trial.params.items())) for trial in study.trials]
    assert len(built) == len(set(params)) < len(study.trials)  # each configuration trained once, and repeats came
    by_number = {trial.number: trial for trial in study.trials}
    repeats = [trial for trial in study.trials if "same_as" in trial.user_attrs]
    for trial in repeats:
        twin = by_number[trial.user_attrs["same_as"]]
        assert twin.number < trial.number and twin.params == trial.params == {"poisson": False}
        assert trial.state == twin.state and trial.value == twin.value
    with (tmp_path / "trials.csv").open() as file:
        rows = list(csv.DictReader(file))
    assert {row["number"]: row["same_as"] for row in rows if row["same_as"]} == {
        str(trial.number): str(trial.user_attrs["same_as"]) for trial in repeats
    }


def test_running_trials_of_killed_workers_are_failed_on_resume(tmp_path: Path):
    """A journal has no heartbeat: a running trial whose worker process on this host is gone is failed."""
    storage_path = str(tmp_path / "study.log")
    study = optuna.create_study(storage=open_storage(storage_path), study_name="pendulum-mae")
    dead = subprocess.Popen(["true"])
    dead.wait()
    alive = subprocess.Popen(["sleep", "120"])
    try:
        workers = [f"{socket.gethostname()}:{dead.pid}", f"{socket.gethostname()}:{alive.pid}", "elsewhere:1"]
        for worker in workers:
            study.ask().set_user_attr("worker", worker)
        main([*TINY, "--n-trials", "1", "--output", str(tmp_path), "--no-progress"])
        trials = load(storage_path, "pendulum-mae").trials
        assert [trial.state for trial in trials[:3]] == [TrialState.FAIL, TrialState.RUNNING, TrialState.RUNNING]
        assert trials[0].user_attrs["fail_reason"] == f"stale: its worker {workers[0]} is gone"
        assert trials[3].state in (TrialState.COMPLETE, TrialState.PRUNED)
    finally:
        alive.kill()
        alive.wait()


# -- several processes, one study --------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def postgresql_bin() -> Path | None:
    found = shutil.which("initdb")
    candidates = [found] if found else sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), reverse=True)
    return Path(candidates[0]).resolve().parent if candidates else None


def postgresql_unavailable() -> str | None:
    if postgresql_bin() is None:
        return "PostgreSQL's initdb is not installed (Debian: apt-get install postgresql; make test does it as root)"
    try:
        import psycopg  # noqa: F401  (SQLAlchemy's default driver of postgresql:// URLs from 2.1 on)
    except ImportError:
        return "no PostgreSQL driver: pip install 'psycopg[binary]'"
    if os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            return "running as root and there is no 'postgres' user to run the server as"
    return None


@pytest.fixture(scope="module")
def postgresql_url() -> Iterator[str]:
    """A throwaway PostgreSQL server on 127.0.0.1 (as the postgres user when root, which postgres refuses)."""
    reason = postgresql_unavailable()
    if reason is not None:
        print(f"skipping the PostgreSQL tests: {reason}")
        pytest.skip(reason)
    bin_dir = postgresql_bin()
    root = Path(tempfile.mkdtemp(prefix="sb3-achgn-postgres-"))  # under /tmp: reachable by the postgres user
    as_user = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
    if as_user:
        shutil.chown(root, "postgres")
    port = free_port()
    data = root / "data"
    run = {"check": True, "capture_output": True, "text": True}
    try:
        subprocess.run([*as_user, bin_dir / "initdb", "-D", data, "-A", "trust", "-U", "tuner", "--no-sync"], **run)
        options = f"-c listen_addresses=127.0.0.1 -p {port} -k {root} -c fsync=off"
        subprocess.run(
            [*as_user, bin_dir / "pg_ctl", "-D", data, "-o", options, "-l", root / "log", "-w", "start"], **run
        )
        yield f"postgresql://tuner@127.0.0.1:{port}/postgres"
    finally:
        if (data / "postmaster.pid").exists():
            subprocess.run([*as_user, bin_dir / "pg_ctl", "-D", data, "-m", "immediate", "-w", "stop"], **run)
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(params=["journal", "postgresql"])
def storage(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "journal":
        return str(tmp_path / "shared" / "study.log")
    return request.getfixturevalue("postgresql_url")


def test_two_processes_share_one_study(storage: str, tmp_path: Path):
    """Each worker runs its --n-trials; together they run the sum, each trial once, with their own seeds."""
    name, per_worker = f"shared-{os.getpid()}", 2
    common = [*TINY, "--n-trials", str(per_worker), "--storage", storage, "--study-name", name, "--no-progress"]
    common += ["--always-on"]  # continuous parameters only: equal ones could only come from a trial run twice
    workers = [
        subprocess.Popen(
            [sys.executable, "-m", "sb3_achgn.tune", *common, "--seed", str(seed), "--output", tmp_path / str(seed)],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for seed in (1, 2)
    ]
    outputs = [worker.communicate(timeout=300)[0] for worker in workers]
    assert [worker.returncode for worker in workers] == [0, 0], outputs
    study = load(storage, name)
    trials = study.trials
    assert sorted(trial.number for trial in trials) == list(range(2 * per_worker))
    assert all(trial.state in (TrialState.COMPLETE, TrialState.PRUNED) for trial in trials)
    by_worker: dict[str, int] = {}
    for trial in trials:
        by_worker[trial.user_attrs["worker"]] = by_worker.get(trial.user_attrs["worker"], 0) + 1
    assert sorted(by_worker.values()) == [per_worker, per_worker]
    assert len({tuple(sorted(trial.params.items())) for trial in trials}) == len(trials)  # no trial run twice


@pytest.mark.parametrize("objective", ["mae", "return"])
def test_every_preset_field_is_a_flag_with_help(objective: str, capsys: pytest.CaptureFixture[str]):
    with pytest.raises(SystemExit) as exit_info:
        main(["--objective", objective, "--help"])
    assert exit_info.value.code == 0
    help_text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    for name in preset_fields(PRESETS[objective]["smoke"]):
        flag = "--preset-seed" if name == "seed" else f"--{name.replace('_', '-')}"  # --seed is the sampler's
        assert f"{flag} " in help_text and FIELD_HELP[objective][name] in help_text, name
    assert "--set" not in help_text


# -- clear errors ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--env", "nowhere"], "Unknown system 'nowhere'. Valid systems: pendulum"),
        (["--env", "Nowhere-v9", "--objective", "return"], "Unknown environment 'Nowhere-v9'"),
        (["--storage", "notaurl"], "is neither a journal file nor a database URL"),
        (["--storage", "nosuchdb://host/db"], "unknown database dialect 'nosuchdb'"),
        (["--storage", "sqlite:////no/such/folder/study.db"], "cannot open the database: unable to open"),
        (["--preset", "huge"], "Unknown preset 'huge' for --objective mae; valid: smoke, fast, cpu, paper"),
        (["--gradient-step", "5"], "unrecognized arguments: --gradient-step 5"),
        (["--gradient-steps", "many"], "argument --gradient-steps: invalid int value: 'many'"),
        (["--objective", "return", "--val-windows", "5"], "unrecognized arguments: --val-windows 5"),
        (["--constraints", "poison"], "Unknown constraint(s) poison"),
        (["--preset", "smoke", "--gradient-steps", "0"], "Preset field gradient_steps must be above 0, got 0"),
        (["--preset", "smoke", "--gradient-steps", "-1"], "Preset field gradient_steps must be above 0, got -1"),
        (["--preset", "smoke", "--val-fraction", "1.5"], "Preset field val_fraction must be in (0, 1), got 1.5"),
        (["--objective", "return", "--preset", "smoke", "--gradient-steps", "0"], "gradient_steps must be above 0"),
        (["--n-trials", "0"], "argument --n-trials: 0 is below 1"),
    ],
)
def test_bad_arguments_give_clear_errors(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--output", str(tmp_path), "--no-progress"])
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert message in error and "Traceback" not in error


def test_a_run_whose_every_trial_failed_exits_with_an_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
):
    def fail(self, trial):
        raise RuntimeError("no data today")

    monkeypatch.setattr(objectives_module.MAEObjective, "__call__", fail)
    with pytest.raises(SystemExit, match=r"every trial of this run failed \(2\); the first: RuntimeError: no data"):
        main([*TINY, "--n-trials", "2", "--output", str(tmp_path), "--no-progress"])
    assert states(load(str(tmp_path / "study.log"), "pendulum-mae")) == {TrialState.FAIL: 2}


def test_preset_overrides_from_python_are_checked():
    preset = make_preset("mae", "smoke", {"gradient_steps": 7, "learning_rate": 1, "val_windows": 10})
    assert preset.trainer.gradient_steps == 7 and preset.trainer.learning_rate == 1 and preset.val_windows == 10
    assert preset.trainer.batch_size == PRESETS["mae"]["smoke"].trainer.batch_size  # the others: the preset's
    for overrides, message in [
        ({"gradient_step": 5}, "Unknown preset field 'gradient_step'"),
        ({"gradient_steps": "many"}, "Preset field gradient_steps takes int, got 'many'"),
        ({"gradient_steps": True}, "Preset field gradient_steps takes int, got True"),
        ({"val_windows": None}, "Preset field val_windows takes int, got None"),
    ]:
        with pytest.raises(TuneError, match=message):
            make_preset("mae", "smoke", overrides)


def test_an_unreachable_database_is_named_without_its_password():
    pytest.importorskip("psycopg", reason="no PostgreSQL driver: pip install 'psycopg[binary]'")
    with pytest.raises(StorageError, match=r"'postgresql://u:\*\*\*@127.0.0.1:\d+/db': cannot open the database"):
        open_storage(f"postgresql://u:secret@127.0.0.1:{free_port()}/db")


def test_a_missing_zoo_config_is_an_error_not_an_empty_base(tmp_path):
    from sb3_achgn.tune.zoo import ZOO_CONFIG, ZooConfigError, read_entry

    with pytest.raises(ZooConfigError, match="no such zoo config"):
        read_entry("sb3_achgn/Pendulum-v0", tmp_path / "achgn_dyna.yaml")  # a typo in the suffix
    assert read_entry("sb3_achgn/Pendulum-v0", ZOO_CONFIG)["world_model"]  # the project's file has the pendulum


def test_an_unknown_initial_state_distribution_is_refused_with_the_choices(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--preset", "smoke", "--initial-states", "upright"])
    assert exit_info.value.code == 2
    assert "'upright' is not one of paper, whole_range" in capsys.readouterr().err

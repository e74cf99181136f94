"""The supervised benchmark on a tiny budget: its files, that its tables agree with its CSV, reproducibility, errors."""

import csv
import re
import shutil
import statistics
from dataclasses import fields, replace

import numpy as np
import pytest

from sb3_achgn.benchmarks import protocol, supervised
from sb3_achgn.benchmarks import supervised_results as results
from sb3_achgn.benchmarks.protocol import ModelSpec, parse_model_specs
from sb3_achgn.data import generate_trajectories
from sb3_achgn.envs import SYSTEMS as SEVEN_SYSTEMS
from sb3_achgn.utils.cli import preset_cli
from sb3_achgn.world_models import (
    PAPER_MODELS,
    REGULARIZED_MODELS,
    EvalResult,
    TrainerConfig,
    UnknownWorldModelError,
    evaluate,
    load_world_model,
    make_world_model,
)

SYSTEMS, MODELS = ["pendulum", "cartpole"], ["dnn", "achgn"]
# Smoke preset, smaller still: 8 x 200 training trajectories, 40 test windows from 8 test trajectories, 10 steps.
TINY = ["--preset", "smoke", "--train-trajectories", "8", "--test-trajectories", "8", "--test-windows", "40"]
TINY += ["--gradient-steps", "10", "--eval-every", "5", "--no-progress"]


def run(output, systems=SYSTEMS, models=MODELS, *extra):
    argv = [*TINY, "--systems", ",".join(systems), "--models", ",".join(models), "--output", str(output), *extra]
    return supervised.main(argv)


def read_csv(path):
    with path.open(newline="") as file:
        return list(csv.DictReader(file))


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    output = tmp_path_factory.mktemp("supervised")
    return run(output), output


def test_outputs(smoke):
    report, output = smoke
    for name in ("results.csv", "per_step.csv", "table.md", "table.json", "supervised_mae.png", "error_per_step.png"):
        assert (output / name).stat().st_size > 0, name
    for system in SYSTEMS:
        for model in MODELS:
            assert (output / "models" / f"{system}_{model}.pt").exists()
    rows = read_csv(output / "results.csv")
    assert [(row["system"], row["model"]) for row in rows] == [(s, m) for s in SYSTEMS for m in MODELS]
    assert list(rows[0]) == list(results.RESULT_FIELDS)
    for row in rows:
        assert int(row["steps"]) == 10 and int(row["n_windows"]) == 40  # the flags override the preset
        assert np.isfinite(float(row["mae"])) and float(row["ci95"]) > 0 and float(row["train_seconds"]) > 0
        assert float(row["paper_mae"]) == results.PAPER_TABLE2[row["system"]][row["model"]]
    per_step = read_csv(output / "per_step.csv")
    assert len(per_step) == len(rows) * 32
    pendulum_dnn = [float(r["mae"]) for r in per_step if r["system"] == "pendulum" and r["model"] == "dnn"]
    # The mean over predicted steps is the MAE (every window has all 32 steps).
    assert statistics.fmean(pendulum_dnn) == pytest.approx(float(rows[0]["mae"]), rel=1e-9)
    assert report["settings"]["gradient_steps"] == 10 and report["settings"]["preset"] == "smoke"


def parse_table(markdown):
    """{row name: {model: (mae, ci, paper or None)}} from the MAE table of table.md."""
    lines = [line for line in markdown.splitlines() if line.startswith("| ")]
    header = [cell.strip() for cell in lines[0].strip("|").split("|")]
    assert header[0] == "system"
    table = {}
    for line in lines[1:]:
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        if cells[0] == "model":  # the wall-clock table starts
            break
        matches = [re.fullmatch(r"(\S+) ± (\S+) \((\S+)\)( [†‡])?", cell) for cell in cells[1:]]
        table[cells[0]] = {
            model: (float(m[1]), float(m[2]), None if m[3] == "—" else float(m[3]))
            for model, m in zip(header[1:], matches, strict=True)
        }
    return table


def test_table_agrees_with_csv(smoke):
    _, output = smoke
    table = parse_table((output / "table.md").read_text())
    assert list(table) == [*SYSTEMS, "overall"]
    for row in read_csv(output / "results.csv"):
        mae, ci, paper = table[row["system"]][row["model"]]
        assert mae == pytest.approx(float(row["mae"]), rel=1e-3)
        assert ci == pytest.approx(float(row["ci95"]), rel=0.05)  # two significant digits
        assert paper == pytest.approx(float(row["paper_mae"]), rel=1e-3)


def test_overall_row_is_mean_over_systems(smoke):
    report, output = smoke
    table = parse_table((output / "table.md").read_text())
    rows = read_csv(output / "results.csv")
    for model in MODELS:
        mean = statistics.fmean(float(row["mae"]) for row in rows if row["model"] == model)
        assert report["overall"][model]["mae"] == pytest.approx(mean, rel=1e-12)
        assert table["overall"][model][0] == pytest.approx(mean, rel=1e-3)
        paper = statistics.fmean(results.PAPER_TABLE2[s][model] for s in SYSTEMS)
        assert table["overall"][model][2] == pytest.approx(paper, rel=1e-3)


def test_checkpoint_reproduces_the_reported_mae(smoke):
    """The CSV's number is computed: the saved model on test windows regenerated by the documented recipe."""
    _, output = smoke
    row = next(r for r in read_csv(output / "results.csv") if r["system"] == "cartpole" and r["model"] == "achgn")
    model = load_world_model(output / "models" / "cartpole_achgn.pt", name="achgn", system="cartpole")
    held_out = generate_trajectories("cartpole", 8, 200, seed=0 + protocol.TEST_SEED_OFFSET)
    result = evaluate(model, held_out.test_windows(40, 32, seed=0))
    assert result.n_windows == int(row["n_windows"])
    assert result.mae == pytest.approx(float(row["mae"]), rel=1e-9)


def test_same_seed_same_mae(smoke, tmp_path):
    """A run alone, after no other model, gives the same numbers; another seed gives other numbers."""
    report, _ = smoke
    first = {(row["system"], row["model"]): row["mae"] for row in report["rows"]}
    again = run(tmp_path / "again", ["pendulum"], ["achgn", "dnn"])
    assert {(row["system"], row["model"]): row["mae"] for row in again["rows"]} == {
        key: first[key] for key in [("pendulum", "achgn"), ("pendulum", "dnn")]
    }
    other = run(tmp_path / "other", ["pendulum"], ["dnn"], "--seed", "1")
    assert other["rows"][0]["mae"] != first["pendulum", "dnn"]


def test_resume_skips_finished_runs(smoke, tmp_path, monkeypatch):
    report, output = smoke
    copy = shutil.copytree(output, tmp_path / "copy")

    def no_training(*args, **kwargs):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(supervised, "train_and_evaluate", no_training)
    resumed = run(copy, SYSTEMS, MODELS, "--resume")
    assert resumed["rows"] == report["rows"]
    assert resumed["per_step"] == report["per_step"]  # CSV floats round-trip exactly
    with pytest.raises(SystemExit):  # other settings than the runs in the folder
        run(copy, SYSTEMS, MODELS, "--resume", "--learning-rate", "0.01")


def test_unknown_names_are_refused_with_the_valid_ones(tmp_path, capsys):
    with pytest.raises(SystemExit):
        run(tmp_path, SYSTEMS, ["dnn", "transformer"])
    error = capsys.readouterr().err
    assert "transformer" in error and "achgn_star" in error and "regularized" in error
    with pytest.raises(SystemExit):
        run(tmp_path, ["pendulum", "mountaincar"], MODELS)
    error = capsys.readouterr().err
    assert "mountaincar" in error and "acro3bot" in error
    with pytest.raises(UnknownWorldModelError, match="lnn"):
        supervised.parse_models("nope")


def test_model_groups_and_paper_numbers():
    assert supervised.parse_models("all") == list(PAPER_MODELS)
    assert supervised.parse_models("regularized") == ["achgn", *REGULARIZED_MODELS]
    assert supervised.parse_models("lnn, dnn,lnn") == ["lnn", "dnn"]
    specs = parse_model_specs("lnn,achgn_coords[action_embedding='none',hamiltonian_sizes=[8, 8]],lnn")
    assert specs == [
        ModelSpec("lnn", "lnn", {}),
        ModelSpec(
            "achgn_coords[action_embedding='none',hamiltonian_sizes=[8, 8]]", "achgn_coords",
            {"action_embedding": "none", "hamiltonian_sizes": [8, 8]},
        ),
    ]  # fmt: skip
    assert [spec.name for spec in parse_model_specs("all")] == list(PAPER_MODELS)
    with pytest.raises(UnknownWorldModelError, match="nope"):
        parse_model_specs("nope[a=1]")
    with pytest.raises(ValueError, match="cannot read the model 'lnn\\[a=1'"):
        parse_model_specs("lnn[a=1")
    # The typed-in Table 2 agrees with its own overall row (the mean over the seven systems), to rounding.
    for model in PAPER_MODELS:
        mean = statistics.fmean(results.PAPER_TABLE2[system][model] for system in results.PAPER_TABLE2)
        assert mean == pytest.approx(results.PAPER_OVERALL[model], abs=6e-4)
    # Over fewer systems the paper's overall is the mean of Table 2's rows, by hand: DNN pendulum 0.039, acrobot 0.908.
    assert results.paper_overall("dnn", ["pendulum", "acrobot"]) == pytest.approx((0.039 + 0.908) / 2, abs=1e-15)
    assert results.paper_overall("achgn_star", ["cart3pole"]) == 0.304
    assert results.paper_overall("achgn_all", ["pendulum"]) is None  # Table 3 has overall numbers only
    assert results.paper_overall("achgn_all", list(results.PAPER_TABLE2)) == 0.346
    # The paper's own forms carry its numbers; our defaults' rows too, under the paper's model names.
    assert results.paper_mae("cartpole", "achgn_paper") == results.PAPER_TABLE2["cartpole"]["achgn"] == 0.100
    assert results.paper_overall("achgn_star_paper", ["reacher", "pendulum"]) == pytest.approx((0.070 + 0.010) / 2)
    assert results.paper_mae("cartpole", "dnn_residual") is None


def test_overall_of_known_rows_and_its_interval():
    """The overall row: the mean MAE over systems, its CI the root-sum-square of theirs over their number."""
    rows = [
        {"system": "pendulum", "model": "dnn", "mae": 1.0, "ci95": 0.3},
        {"system": "acrobot", "model": "dnn", "mae": 2.0, "ci95": 0.4},
    ]
    summary = results.overall(rows, ["pendulum", "acrobot"], ["dnn"])["dnn"]
    assert summary["mae"] == 1.5 and summary["ci95"] == pytest.approx(0.25, rel=1e-12)  # sqrt(0.09 + 0.16) / 2
    assert summary["paper_mae"] == pytest.approx((0.039 + 0.908) / 2)


def test_the_table_names_its_interval(smoke):
    _, output = smoke
    markdown = (output / "table.md").read_text()
    assert markdown.splitlines()[0].endswith("(paper Table 2)") and "each env's reset distribution" in markdown
    table_end = markdown.index("| overall ")
    assert markdown.index(results.MAE_CI) > table_end  # under the MAE table
    assert "normal 95 % confidence interval over the test windows" in results.MAE_CI
    assert "root-sum-square" in results.MAE_CI


def test_runs_with_nonfinite_steps_are_marked(tmp_path, monkeypatch):
    """The DNN's loss is NaN every third step, AC-HGN's always: statuses nonfinite and diverged in the CSV, † and ‡
    in the table, counted per model."""

    def sometimes_nan(name, **kwargs):
        model = make_world_model(name, **kwargs)
        loss, calls = model.loss, []

        def flaky(observations, actions):
            calls.append(None)
            value, metrics = loss(observations, actions)
            return (value * float("nan"), metrics) if name == "achgn" or len(calls) % 3 == 0 else (value, metrics)

        model.loss = flaky
        return model

    monkeypatch.setattr(protocol, "make_world_model", sometimes_nan)
    report = run(tmp_path, ["pendulum"], ["dnn", "achgn"], "--max-consecutive-failures", "5")
    rows = {row["model"]: row for row in read_csv(tmp_path / "results.csv")}
    assert int(rows["dnn"]["nonfinite_steps"]) > 0 and rows["dnn"]["status"] == "nonfinite"
    assert rows["achgn"]["status"] == "diverged" and rows["achgn"]["steps"] == ""
    assert [row["status"] for row in report["rows"]] == ["nonfinite", "diverged"]
    markdown = (tmp_path / "table.md").read_text()
    assert re.search(r"\| pendulum \| \S+ ± \S+ \(\S+\) † \| \S+ ± \S+ \(\S+\) ‡ \|", markdown)
    assert "†: " + results.STATUSES["nonfinite"] in markdown and "‡: " + results.STATUSES["diverged"] in markdown
    lines = {line.split("|")[1].strip(): line.strip("|").split("|") for line in markdown.splitlines() if "|" in line}
    for model, nonfinite, diverged in [("dnn", "1", "0"), ("achgn", "0", "1")]:
        cells = {key.strip(): value.strip() for key, value in zip(lines["model"], lines[model], strict=True)}
        assert cells["runs with non-finite steps"] == nonfinite and cells["diverged"] == diverged

    # A results.csv written before the status existed (ok despite non-finite steps) reads as nonfinite on resume.
    text = (tmp_path / "results.csv").read_text()
    (tmp_path / "results.csv").write_text(text.replace(",nonfinite\n", ",ok\n"))
    assert ",ok\n" in (tmp_path / "results.csv").read_text()
    resumed = run(tmp_path, ["pendulum"], ["dnn", "achgn"], "--max-consecutive-failures", "5", "--resume")
    assert [row["status"] for row in resumed["rows"]] == ["nonfinite", "diverged"]


def test_every_protocol_field_is_a_flag_with_help(capsys):
    with pytest.raises(SystemExit) as exit_info:
        supervised.main(["--help"])
    assert exit_info.value.code == 0
    help_text = capsys.readouterr().out
    names = [f.name for f in fields(protocol.SupervisedProtocol) if f.name != "trainer"]
    names += [f.name for f in fields(TrainerConfig)]
    for name in names:  # the trainer's fields too, without a prefix: --gradient-steps, not --protocol.trainer...
        assert re.search(f"--{name.replace('_', '-')}[ ,]", help_text), name
    for flag in ("--preset", "--systems", "--models", "--resume", "--world-model-kwargs", "--jobs", "--no-progress"):
        assert flag in help_text
    assert "Training trajectories per system" in help_text  # a field's docstring is its help
    # A preset is an instance: its values are the defaults, a flag changes one field and leaves the others.
    name, args = preset_cli(
        supervised.SupervisedArgs, supervised.CLI_PRESETS, "cpu", ["--preset", "smoke", "--gradient-steps", "7"],
        "supervised", "",
    )  # fmt: skip
    assert name == "smoke" and args.protocol.trainer.gradient_steps == 7
    assert replace(args.protocol, trainer=protocol.SMOKE.trainer) == protocol.SMOKE
    assert args.protocol.trainer == replace(protocol.SMOKE.trainer, gradient_steps=7)
    assert protocol.PRESETS["paper"].trainer.gradient_steps == 100_000 and protocol.CPU.trainer.patience == 4


def test_energy_diagnostic_of_the_hamiltonian_models(tmp_path):
    """Whole-range data; energy.csv holds each Hamiltonian model's rho and forces, matching the diagnostics."""
    from sb3_achgn.world_models.diagnostics import energy_rank_correlation

    models = ["dnn_residual", "achgn", "achgn_paper"]
    run(tmp_path, ["pendulum"], models, "--initial-states", "whole_range")
    settings = (tmp_path / "settings.json").read_text()
    assert '"initial_states": "whole_range"' in settings
    rows = {row["model"]: row for row in read_csv(tmp_path / "energy.csv")}
    assert set(rows) == {"achgn", "achgn_paper"}  # the DNN has no Hamiltonian
    assert float(rows["achgn"]["zero_action_force"]) == 0.0  # the zero-force embedding, the default
    assert float(rows["achgn_paper"]["zero_action_force"]) > 0.0
    model = load_world_model(tmp_path / "models" / "pendulum_achgn.pt")
    assert float(rows["achgn"]["rho"]) == pytest.approx(energy_rank_correlation(model, "pendulum").rho, abs=1e-12)
    assert (tmp_path / "energy.png").stat().st_size > 0
    markdown = (tmp_path / "table.md").read_text()
    assert "Is the learned H an energy?" in markdown
    # the report says where its trajectories start (it said "each env's reset distribution" for every run)
    assert "on whole-range data" in markdown.splitlines()[0] and "reset distribution" not in markdown


def test_whole_range_data_swing_and_paper_data_rest():
    preset = replace(protocol.SMOKE, train_trajectories=4, length=50, test_trajectories=4, test_length=50)
    paper = protocol.make_data("pendulum", preset)
    whole = protocol.make_data("pendulum", replace(preset, initial_states="whole_range"))
    # cos q of the first observation: about -1 at rest below the pivot; spread over [-1, 1] on the whole range
    assert np.all(paper.test.observations[:, 0, 0] < -0.99)
    assert whole.test.observations[:, 0, 0].min() < 0 < whole.test.observations[:, 0, 0].max()
    with pytest.raises(ValueError, match="distribution must be one of"):
        protocol.make_data("pendulum", replace(protocol.SMOKE, initial_states="everywhere"))


def test_resume_accepts_settings_written_before_the_trainer_fields_were_flags():
    settings = {"preset": "smoke", **protocol.SMOKE.settings()}
    older = {key: value for key, value in settings.items() if key not in ("weight_decay", "max_grad_norm")}
    assert supervised.same_settings(older, settings)  # the runs had the trainer's defaults
    assert not supervised.same_settings(older, {**settings, "max_grad_norm": 1.0})
    assert not supervised.same_settings({**older, "gradient_steps": 41}, settings)


def test_an_unknown_initial_state_distribution_is_refused_with_the_choices(capsys):
    with pytest.raises(SystemExit) as exit_info:
        supervised.main(["--preset", "smoke", "--initial-states", "upright"])
    assert exit_info.value.code != 0
    message = " ".join(capsys.readouterr().err.split())
    assert "upright" in message and "paper" in message and "whole_range" in message


def test_a_report_whose_every_test_mae_is_infinite_is_still_written(tmp_path, monkeypatch):
    """Rollouts that blew up on every test window: the tables say inf, and the log-scaled bar chart (which has no
    positive value to draw) is still drawn, marking the missing bars, rather than crashing the report."""

    def blown_up(model, windows, *args, **kwargs):
        return EvalResult(mae=float("inf"), ci95=float("inf"), per_step=np.full(32, np.inf), n_windows=len(windows))

    monkeypatch.setattr(protocol, "evaluate", blown_up)
    report = run(tmp_path, ["pendulum"], ["dnn_residual"])  # no paper number either: nothing positive to draw
    assert [row["mae"] for row in report["rows"]] == [float("inf")]
    assert "inf ± inf" in (tmp_path / "table.md").read_text()
    assert (tmp_path / "supervised_mae.png").stat().st_size > 0 and (tmp_path / "error_per_step.png").stat().st_size > 0


def test_a_gymnasium_task_with_a_layout_runs_beside_a_system(tmp_path):
    assert supervised.parse_systems_and_tasks("tasks") == [
        "InvertedPendulum-v5",
        "InvertedDoublePendulum-v5",
        "Reacher-v5",
    ]
    # "all" is the seven systems (the command line's default), in their order, names beside ids kept in place
    assert supervised.parse_systems_and_tasks("all") == list(SEVEN_SYSTEMS)
    assert supervised.parse_systems_and_tasks("Reacher-v5,cartpole,sb3_achgn/Pendulum-v0") == [
        "Reacher-v5", "cartpole", "pendulum",
    ]  # fmt: skip
    with pytest.raises(ValueError, match="Unknown system 'Swimmer-v5'"):
        supervised.parse_systems_and_tasks("Reacher-v5,Swimmer-v5")  # no layout: the systems' error, with their names
    report = run(tmp_path, ["Reacher-v5", "pendulum"], ["lnn"], "--initial-states", "whole_range", "--length", "40")
    assert report["systems"] == ["Reacher-v5", "pendulum"]
    rows = {row["system"]: row for row in report["rows"]}
    assert np.isfinite(rows["Reacher-v5"]["mae"]) and rows["Reacher-v5"]["paper_mae"] is None
    assert (tmp_path / "models" / "Reacher-v5_lnn.pt").exists()

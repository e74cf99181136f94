"""The pixel benchmark: its static baseline against a computation here, determinism for a seed, several seeds, its
outputs, and clear errors; and the speed benchmark's pixel section."""

from __future__ import annotations

import statistics

import numpy as np
import pandas as pd
import pytest

from sb3_achgn.benchmarks import pixel_reprobe, pixels
from sb3_achgn.benchmarks.pixel_speed import bench_pixels, pixel_markdown
from sb3_achgn.world_models import load_world_model
from sb3_achgn.world_models.pixels import frames_to_observations

ARGS = [
    "--systems", "pendulum", "--models", "pixel_achgn,pixel_dnn", "--frame-size", "16", "--n-train", "10",
    "--n-test", "3", "--length", "40", "--gradient-steps", "6", "--eval-every", "3", "--batch-size", "4",
    "--no-progress",
]  # fmt: skip


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    first, second = tmp_path_factory.mktemp("first"), tmp_path_factory.mktemp("second")
    pixels.main([*ARGS, "--output", str(first)])
    pixels.main([*ARGS, "--output", str(second)])
    return first, second


def test_outputs_and_the_static_row(runs) -> None:
    output, _ = runs
    for name in ("results.csv", "per_step.csv", "pixels.md", "pixels.json", "frames_pendulum.png"):
        assert (output / name).stat().st_size > 0
    table = pd.read_csv(output / "results.csv")
    assert list(table["model"]) == [pixels.STATIC, "pixel_achgn", "pixel_dnn"]
    # The static row, recomputed here from the same test trajectories: hold the last of 3 seed frames for 32 steps
    protocol = pixels.PixelProtocol(frame_size=16, n_train=10, n_test=3, length=40)
    test = pixels.make_pixel_data("pendulum", protocol, 3, protocol.seed + pixels.TEST_SEED_OFFSET)
    frames = frames_to_observations(test.windows(34, 34).frames)
    expected = ((frames[:, 3:] - frames[:, 2:3]) ** 2).mean(axis=(1, 2)).mean()
    assert table.loc[0, "pixel_mse"] == pytest.approx(expected, rel=1e-5)
    # H exists for the Hamiltonian model only
    assert np.isfinite(table.loc[1, "energy_rho"]) and np.isnan(table.loc[2, "energy_rho"])
    assert len(pd.read_csv(output / "per_step.csv")) == 3 * pixels.PREDICTED_STEPS


def test_reprobing_a_runs_saved_models_reproduces_its_probe(runs, tmp_path) -> None:
    """The probe refitted on the saved models and the rebuilt frames matches the run's columns to 1e-6; a missing
    model is listed and skipped, and a folder that holds no run is refused."""
    run, _ = runs
    report = pixel_reprobe.main([str(run), "--output", str(tmp_path / "out")])
    table = pd.DataFrame(report["rows"]).set_index("model")
    stored = pd.read_csv(run / "results.csv").set_index("model")
    assert list(table.index) == ["pixel_achgn", "pixel_dnn"] and table["matches_run"].all()
    (means,) = [row for row in report["means"] if row["model"] == "pixel_dnn"]
    assert means["seeds"] == "0" and means["probe_r2_positions"] == pytest.approx(
        table.loc["pixel_dnn", "probe_r2_positions"]
    )
    for column in pixels.PROBE_COLUMNS:
        np.testing.assert_allclose(table[column], stored.loc[table.index, column], atol=1e-6)
    copy = tmp_path / "copy"
    (copy / "models").mkdir(parents=True)
    (copy / "pixels.json").write_bytes((run / "pixels.json").read_bytes())
    saved = pixels.model_file(run, "pendulum", "pixel_dnn")
    (copy / "models" / saved.name).write_bytes(saved.read_bytes())
    report = pixel_reprobe.main([str(copy), "--output", str(tmp_path / "copy_out")])
    assert [row["model"] for row in report["rows"]] == ["pixel_dnn"]
    assert report["missing"] == [str(pixels.model_file(copy, "pendulum", "pixel_achgn"))]
    with pytest.raises(SystemExit, match="holds no pixel benchmark run"):
        pixel_reprobe.main([str(tmp_path / "copy_out" / "nothing")])


def test_the_same_seed_gives_the_same_numbers(runs) -> None:
    first, second = (pd.read_csv(path / "results.csv") for path in runs)
    scores = ["pixel_mse", "ci95", "probe_r2_positions", "probe_r2_velocities", "energy_rho", "best_step"]
    pd.testing.assert_frame_equal(first[scores], second[scores])


def test_unknown_models_are_refused_with_the_valid_names() -> None:
    with pytest.raises(SystemExit, match="valid: pixel_achgn, pixel_achgn_mech, pixel_hgn, pixel_dnn"):
        pixels.main(["--models", "pixel_lnn"])


def test_a_model_can_take_its_own_encoder_beside_the_protocols(tmp_path) -> None:
    args = [*ARGS, "--models", "pixel_achgn,pixel_dnn:stacked", "--encoder", "per_frame", "--output", str(tmp_path)]
    pixels.main(args)
    assert list(pd.read_csv(tmp_path / "results.csv")["model"]) == [pixels.STATIC, "pixel_achgn", "pixel_dnn:stacked"]
    saved = {
        name: load_world_model(tmp_path / "models" / f"pendulum_{name}.pt").config["kwargs"]["encoder"]
        for name in ("pixel_achgn", "pixel_dnn-stacked")
    }
    assert saved == {"pixel_achgn": "per_frame", "pixel_dnn-stacked": "stacked"}
    with pytest.raises(SystemExit, match="write name:encoder with one of stacked, per_frame"):
        pixels.main(["--models", "pixel_dnn:stack"])


def test_several_seeds_run_one_by_one_and_are_summarized(runs, tmp_path) -> None:
    pixels.main([*ARGS, "--seeds", "0,1", "--output", str(tmp_path)])
    single, _ = runs
    scores = ["pixel_mse", "ci95", "probe_r2_positions", "energy_rho", "best_step"]
    # seed 0 of the several-seed run is the single run with --seed 0 (the default)
    pd.testing.assert_frame_equal(
        pd.read_csv(tmp_path / "seed0" / "results.csv")[scores], pd.read_csv(single / "results.csv")[scores]
    )
    seed1 = pd.read_csv(tmp_path / "seed1" / "results.csv")
    summary = pd.read_csv(tmp_path / "seeds.csv").set_index("model")
    both = np.array([pd.read_csv(single / "results.csv")["pixel_mse"], seed1["pixel_mse"]])  # (seeds, models)
    assert summary["pixel_mse"].to_numpy() == pytest.approx(both.mean(0))
    assert (summary["n_seeds"] == 2).all() and (tmp_path / "seeds.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="--seeds needs distinct seeds"):
        pixels.main([*ARGS, "--seeds", "1,1"])


def test_the_speed_section_times_each_encoder_beside_the_state_model() -> None:
    result = bench_pixels("pendulum", ["pixel_achgn", "pixel_dnn:per_frame"], [16], 2, 4, 1, 3)
    rows = {(row["model"], row["encoder"], row["frame_size"]): row for row in result["rows"]}
    assert set(rows) == {("achgn", None, None), ("pixel_achgn", "stacked", 16), ("pixel_dnn", "per_frame", 16)}
    reference = rows["achgn", None, None]["ms_per_step"]
    for row in rows.values():
        assert row["ms_per_step"] == pytest.approx(statistics.median(row["runs_ms"]))
        assert row["ratio"] == pytest.approx(row["ms_per_step"] / reference)
    cells = [[cell.strip() for cell in line.strip("|").split("|")] for line in pixel_markdown(result).splitlines()]
    assert [cells_row[:3] for cells_row in cells if "per_frame" in cells_row] == [["pixel_dnn", "per_frame", "16 x 16"]]
    with pytest.raises(ValueError, match="encoder must be one of stacked, per_frame"):
        bench_pixels("pendulum", ["pixel_dnn:frames"], [16], 2, 4, 1, 1)

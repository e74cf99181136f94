"""The pixel benchmark's summary over seeds: means, t-intervals and paired ratios against a computation here, and
clear errors for runs that cannot be combined."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from sb3_achgn.benchmarks import pixel_seeds
from sb3_achgn.benchmarks.common import machine_info
from sb3_achgn.benchmarks.pixel_probes import true_state_probe

PROTOCOL = {
    "frame_size": 32, "n_encoder_frames": 3, "gradient_steps": 100, "window_steps": 12, "window_stride": 4,
    "encoder": "stacked", "n_train": 12, "n_test": 4, "length": 30, "cart_range": 0.5,
}  # fmt: skip
MSE = {  # seed -> model -> pixel MSE of a run of the pendulum
    0: {"last_frame": 0.010, "pixel_achgn": 0.0040, "pixel_dnn": 0.0050},
    1: {"last_frame": 0.011, "pixel_achgn": 0.0045, "pixel_dnn": 0.0044},
    2: {"last_frame": 0.012, "pixel_achgn": 0.0030, "pixel_dnn": 0.0040},
}


def per_step_errors(mse: float, model: str) -> np.ndarray:
    """32 per-step errors with the mean ``mse``: the AC-HGN's grow faster than the others' (mean 1 either way)."""
    growth = np.linspace(0.5, 1.5, 32) if "achgn" in model else np.linspace(0.8, 1.2, 32)
    return mse * growth


def write_run(folder, seed: int, mse: dict[str, float], rho: float = 0.5, **protocol) -> None:
    rows = [
        dict(system="pendulum", model=model, pixel_mse=value, ci95=0.0, energy_rho=rho if "achgn" in model else None)
        for model, value in mse.items()
    ]
    folder.mkdir(parents=True)
    report = {"protocol": {**PROTOCOL, **protocol, "seed": seed}, "rows": rows}
    (folder / pixel_seeds.REPORT).write_text(json.dumps(report))
    steps = [
        dict(system="pendulum", model=model, step=step + 1, pixel_mse=error)
        for model, value in mse.items()
        for step, error in enumerate(per_step_errors(value, model))
    ]
    pd.DataFrame(steps).to_csv(folder / pixel_seeds.PER_STEP, index=False)


@pytest.fixture
def folders(tmp_path):
    paths = [tmp_path / f"seed{seed}" for seed in MSE]
    for path, (seed, mse) in zip(paths, MSE.items(), strict=True):
        write_run(path, seed, mse, rho=-0.5 if seed == 1 else 0.5)
    return paths


def test_means_intervals_and_paired_ratios_match_a_computation_here(folders, tmp_path) -> None:
    report = pixel_seeds.main([*map(str, folders), "--output", str(tmp_path / "out")])
    summary = pd.DataFrame(report["summary"]).set_index("model")
    achgn = np.array([MSE[seed]["pixel_achgn"] for seed in MSE])
    half_width = stats.t.ppf(0.975, 2) * achgn.std(ddof=1) / np.sqrt(3)
    assert summary.loc["pixel_achgn", "pixel_mse"] == pytest.approx(achgn.mean())
    assert summary.loc["pixel_achgn", "ci95"] == pytest.approx(half_width)
    assert summary.loc["pixel_achgn", "per_seed"] == "0.00400 / 0.00450 / 0.00300"
    assert summary.loc["pixel_achgn", "abs_energy_rho"] == pytest.approx(0.5)  # |rho|: one seed's H has sign -1
    assert np.isnan(summary.loc["pixel_dnn", "abs_energy_rho"])
    # the first model is the reference by default; the static row is not compared
    assert report["reference"] == "pixel_achgn"
    (pair,) = report["paired"]
    ratios = achgn / np.array([MSE[seed]["pixel_dnn"] for seed in MSE])
    assert pair["model"] == "pixel_dnn" and pair["ratio"] == pytest.approx(ratios.mean())
    assert pair["reference_lower"] == "2 of 3"
    # a window of 12 steps after 3 seed frames unrolls 10: the ratios over steps 1-10 and 11-32, per seed, averaged
    assert pixel_seeds.trained_horizon(PROTOCOL) == 10
    achgn_steps = np.array([per_step_errors(MSE[seed]["pixel_achgn"], "achgn") for seed in MSE])
    dnn_steps = np.array([per_step_errors(MSE[seed]["pixel_dnn"], "dnn") for seed in MSE])
    within = achgn_steps[:, :10].mean(1) / dnn_steps[:, :10].mean(1)
    beyond = achgn_steps[:, 10:].mean(1) / dnn_steps[:, 10:].mean(1)
    assert pair["ratio_within"] == pytest.approx(within.mean()) and pair["ratio_beyond"] == pytest.approx(beyond.mean())
    assert pair["within_lower"] == f"{int((within < 1).sum())} of 3"
    assert "| steps 1-10 " in (tmp_path / "out" / "seeds.md").read_text()
    for name in ("seeds.csv", "paired.csv", "ceiling.csv", "seeds.md", "seeds.json", "seeds.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    # the probe's ceiling: the true-state probe on each seed's states, averaged over the three seeds
    (ceiling,) = report["ceiling"]
    per_seed = pd.DataFrame([true_state_probe("pendulum", {**PROTOCOL, "seed": seed}) for seed in MSE])
    assert ceiling["seeds"] == "0 1 2"
    for column, value in per_seed.mean().items():
        assert ceiling[column] == pytest.approx(value)
    assert ceiling["probe_r2_positions"] > 0.999 and ceiling["probe_r2_velocities"] < 0.9


def test_pairs_use_the_seeds_both_models_ran(folders, tmp_path) -> None:
    write_run(tmp_path / "seed3", 3, {"last_frame": 0.01, "pixel_achgn": 0.001})  # no DNN in this run
    _, table, _ = pixel_seeds.read_runs([*folders, tmp_path / "seed3"])
    summary = pixel_seeds.seed_summary(table).set_index("model")
    assert summary.loc["pixel_achgn", "n_seeds"] == 4 and summary.loc["pixel_dnn", "n_seeds"] == 3
    (pair,) = pixel_seeds.paired(table, "pixel_dnn").to_dict("records")
    assert pair["seeds"] == "0 1 2" and pair["reference_lower"] == "1 of 3"
    # one seed gives no interval, and the report shows the value alone
    _, single, _ = pixel_seeds.read_runs(folders[:1])
    summary, pairs = pixel_seeds.seed_summary(single), pixel_seeds.paired(single, "pixel_achgn")
    assert summary["ci95"].isna().all() and pairs["ratio_ci95"].isna().all()
    ceiling = pixel_seeds.probe_ceiling(single, PROTOCOL)
    text = pixel_seeds.markdown(summary, pairs, ceiling, "pixel_achgn", PROTOCOL, "command", machine_info())
    assert "| 0.00400 " in text and "±" not in text


def test_runs_that_cannot_be_combined_are_refused(folders, tmp_path) -> None:
    write_run(tmp_path / "other", 5, MSE[0], gradient_steps=200)
    with pytest.raises(SystemExit, match="ran different protocols \\(gradient_steps differ\\)"):
        pixel_seeds.main([str(folders[0]), str(tmp_path / "other")])
    with pytest.raises(SystemExit, match="two runs of pendulum with seed 0"):
        pixel_seeds.main([str(folders[0]), str(folders[0])])
    with pytest.raises(SystemExit, match="holds no pixel benchmark run"):
        pixel_seeds.main([str(tmp_path)])
    with pytest.raises(SystemExit, match="reference model 'pixel_lnn' is in none of the runs"):
        pixel_seeds.main([*map(str, folders), "--reference", "pixel_lnn", "--output", str(tmp_path / "out")])


def test_a_run_that_adds_a_model_to_a_seed_is_pooled_with_it(folders, tmp_path) -> None:
    """A later run of seeds 0 and 1 with another model on the same frames (the same held-frame MSE): its model is
    paired with the earlier runs' models of those seeds; the held-frame row counts once."""
    added = {0: 0.0030, 1: 0.0033}
    for seed, value in added.items():
        write_run(tmp_path / f"mech{seed}", seed, {"last_frame": MSE[seed]["last_frame"], "pixel_achgn_mech": value})
    runs = [*folders, tmp_path / "mech0", tmp_path / "mech1"]
    _, table, per_step = pixel_seeds.read_runs(runs)
    assert (table["model"] == "last_frame").sum() == 3
    assert not per_step.duplicated(["system", "model", "seed", "step"]).any()
    (pair,) = pixel_seeds.paired(table[table["model"] != "pixel_achgn"], "pixel_achgn_mech").to_dict("records")
    ratios = np.array([added[seed] / MSE[seed]["pixel_dnn"] for seed in added])
    assert pair["model"] == "pixel_dnn" and pair["seeds"] == "0 1"
    assert pair["ratio"] == pytest.approx(ratios.mean()) and pair["reference_lower"] == "2 of 2"
    write_run(tmp_path / "other_frames", 2, {"last_frame": 0.0125, "pixel_achgn_mech": 0.003})
    with pytest.raises(SystemExit, match="runs of pendulum with seed 2 drew different frames"):
        pixel_seeds.main([*map(str, folders), str(tmp_path / "other_frames")])
    with pytest.raises(SystemExit, match="both hold pixel_achgn_mech"):
        pixel_seeds.main([*map(str, runs), str(tmp_path / "mech0")])

"""``python -m sb3_achgn.benchmarks.pixel_seeds``: runs of the pixel benchmark with several seeds, side by side.

One seed of the pixel benchmark (:mod:`sb3_achgn.benchmarks.pixels`) trains every model once, on one draw of the
data: its confidence intervals are over test windows and say nothing of how much the error moves when the data and
the initial weights are drawn again. This reads the output folders of runs that differ in ``--seed`` only (made
one by one, on several machines, or by ``pixels --seeds``; runs that add models to a seed are pooled with it) and
reports, per system and model:

- the pixel MSE of each seed, their mean and its 95% Student-t interval over seeds;
- beside a reference model (``--reference``, the first model by default), the per-seed ratio of the reference's MSE
  to each other model's, on the seeds both ran: its mean with a t-interval, and in how many seeds the reference was
  lower; and the same ratio over the predicted steps a training window unrolls (``window_steps - k + 1``) and over
  the steps beyond them, from each run's ``per_step.csv``;
- the **probe's ceiling**: the same linear probe fitted to the true positions and their rates instead of a latent,
  on each seed's states (:func:`~sb3_achgn.benchmarks.pixel_probes.true_state_probe`), the mean over seeds. A
  latent that embeds an angle on a circle shows its velocity only bilinearly, so on the pendulum the velocity's
  ceiling is near 0; the velocities implied by the probed positions and rates reach 1.

Each seed draws its own training and test trajectories, so the comparison within a seed is paired (same frames)
and the one across seeds is not. Outputs in ``--output``: ``seeds.csv``, ``paired.csv``, ``ceiling.csv``, ``seeds.md`` /
``seeds.json`` and ``seeds.png`` (every seed's MSE per model and system, and their mean).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_achgn.benchmarks.common import command_line, machine_info, machine_line, publish
from sb3_achgn.benchmarks.pixel_probes import PROBE_COLUMNS, true_state_probe
from sb3_achgn.benchmarks.rl_metrics import mean_ci
from sb3_achgn.utils.figures import subplots
from sb3_achgn.utils.paths import default_output
from sb3_achgn.utils.tables import markdown_table

PROG = "python -m sb3_achgn.benchmarks.pixel_seeds"
RUN_REPORT = "pixels"
"""The name of a pixel benchmark run's report (``pixels.json`` / ``pixels.md``), which the benchmark writes."""
REPORT = f"{RUN_REPORT}.json"
"""The file of a pixel benchmark run that this reads (its protocol and rows)."""
PER_STEP = "per_step.csv"
"""A run's pixel MSE per predicted step (columns :data:`PER_STEP_COLUMNS`), which the benchmark writes."""
PER_STEP_COLUMNS = ("system", "model", "step", "pixel_mse")
STATIC = "last_frame"
"""The pixel benchmark's row that predicts the last seed frame throughout (no model to compare)."""
PROBES = (*PROBE_COLUMNS, "abs_energy_rho")
"""The probes' columns of the summary, means over seeds; ``abs_energy_rho`` is the mean of |rho| (H is defined up to
its sign, which differs from seed to seed, so a mean of the signed rho would cancel)."""


def read_runs(folders: list[Path]) -> tuple[dict[str, Any], pd.DataFrame, pd.DataFrame]:
    """The common protocol (without its seed), every row and every per-step error (``per_step.csv``, where a folder
    has one), each with a ``seed`` column, of the runs in ``folders``.

    Runs with the same system and seed are pooled where they trained other models on the same frames
    (:func:`_merge_seeds`): a model added to a seed later is paired with the others of that seed.

    :raises ValueError: a folder holds no pixel benchmark run, the runs' protocols differ in more than the seed, or
        two runs of a system and seed hold the same model or drew different frames.
    """
    if not folders:
        raise ValueError("no runs to combine: pass the output folders of pixel benchmark runs")
    protocols, tables, steps = [], [], []
    for folder in folders:
        path = Path(folder) / REPORT
        if not path.is_file():
            raise ValueError(f"{folder} holds no pixel benchmark run (no {REPORT}); pass its --output folder")
        report = json.loads(path.read_text())
        protocol = dict(report["protocol"])
        table = pd.DataFrame(report["rows"])
        table.insert(1, "seed", int(protocol.pop("seed")))
        protocols.append(protocol)
        tables.append(table)
        if (Path(folder) / PER_STEP).is_file():
            steps.append(pd.read_csv(Path(folder) / PER_STEP).assign(seed=table["seed"].iloc[0]))
    for folder, protocol in zip(folders[1:], protocols[1:], strict=True):
        keys = protocols[0].keys() | protocol.keys()
        differ = sorted(key for key in keys if protocols[0].get(key) != protocol.get(key))
        if differ:
            raise ValueError(
                f"{folders[0]} and {folder} ran different protocols ({', '.join(differ)} differ); "
                "combine runs that differ in --seed only"
            )
    table = _merge_seeds(pd.concat(tables, ignore_index=True))
    per_step = pd.concat(steps, ignore_index=True) if steps else pd.DataFrame(columns=[*PER_STEP_COLUMNS, "seed"])
    return protocols[0], table, per_step.drop_duplicates(["system", "model", "seed", "step"], ignore_index=True)


def _merge_seeds(table: pd.DataFrame) -> pd.DataFrame:
    """One table from runs of which several may share a system and seed: such runs trained other models on the same
    frames (their held-frame rows, :data:`STATIC`, agree to the digit), and their rows are pooled.

    :raises ValueError: two runs of a system and seed hold the same model, or drew different frames.
    """
    models = table[table["model"] != STATIC]
    repeated = models.duplicated(["system", "seed", "model"])
    if repeated.any():
        twice = models[repeated].iloc[0]
        raise ValueError(
            f"two runs of {twice['system']} with seed {twice['seed']} both hold {twice['model']}: pass each run once"
        )
    static = table[table["model"] == STATIC]
    for (system, seed), group in static.groupby(["system", "seed"]):
        if group["pixel_mse"].nunique() > 1:
            raise ValueError(
                f"runs of {system} with seed {seed} drew different frames (held-frame MSE "
                f"{' and '.join(f'{v:.6f}' for v in group['pixel_mse'])}): combine runs of one code version"
            )
    return table.drop(static.index[static.duplicated(["system", "seed"])]).reset_index(drop=True)


def trained_horizon(protocol: dict[str, Any]) -> int:
    """The predicted steps a training window unrolls past its seed frames: ``window_steps - (k - 1)``."""
    return int(protocol["window_steps"]) - int(protocol["n_encoder_frames"]) + 1


def seed_summary(table: pd.DataFrame) -> pd.DataFrame:
    """One row per system and model (in the order of ``table``): the seeds, each seed's MSE, their mean and
    t-interval (NaN from one seed), and the probes' means over seeds (:data:`PROBES`)."""
    rows = []
    for (system, model), group in table.groupby(["system", "model"], sort=False):
        group = group.sort_values("seed")
        values = group["pixel_mse"].to_numpy()
        mse, ci = mean_ci(values) if len(values) > 1 else (float(values[0]), np.nan)
        row = dict(
            system=system,
            model=model,
            n_seeds=len(group),
            seeds=" ".join(str(seed) for seed in group["seed"]),
            per_seed=" / ".join(f"{value:.5f}" for value in group["pixel_mse"]),
            pixel_mse=mse,
            ci95=ci,
        )
        group = group.assign(abs_energy_rho=group["energy_rho"].abs()) if "energy_rho" in group else group
        for column in PROBES:
            row[column] = float(group[column].mean()) if column in group and group[column].notna().any() else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def probe_ceiling(table: pd.DataFrame, protocol: dict[str, Any]) -> pd.DataFrame:
    """One row per system of ``table``: its seeds and the probe's R^2 from the true state
    (:func:`~sb3_achgn.benchmarks.pixel_probes.true_state_probe`) on each seed's states, the mean over the seeds."""
    rows = []
    for system, runs in table.groupby("system", sort=False):
        seeds = sorted(runs["seed"].unique())
        scores = pd.DataFrame([true_state_probe(system, {**protocol, "seed": seed}) for seed in seeds])
        rows.append(dict(system=system, seeds=" ".join(map(str, seeds)), **scores.mean().to_dict()))
    return pd.DataFrame(rows)


def paired(
    table: pd.DataFrame, reference: str, per_step: pd.DataFrame | None = None, horizon: int | None = None
) -> pd.DataFrame:
    """Per system and model other than ``reference`` (and the static row): on the seeds both ran, the ratio of the
    reference's MSE to the model's per seed, its mean and t-interval (NaN from one seed), and the seeds where the
    reference is lower. Given the per-step errors and the ``horizon`` the models were trained to predict, also the
    mean over seeds of that ratio within the first ``horizon`` predicted steps and beyond them (``ratio_within``,
    ``ratio_beyond``; NaN where a seed's per-step errors are missing), and the seeds where the reference is lower
    within the horizon (``within_lower``)."""
    if reference not in set(table["model"]):
        models = ", ".join(table["model"].unique())
        raise ValueError(f"reference model {reference!r} is in none of the runs; they have {models}")
    rows = []
    for system, runs in table.groupby("system", sort=False):
        mse = runs.pivot_table(index="seed", columns="model", values="pixel_mse", sort=False)
        if reference not in mse:
            continue
        for model in mse.columns:
            if model in (reference, STATIC):
                continue
            both = mse[[reference, model]].dropna()
            if both.empty:
                continue
            ratios = (both[reference] / both[model]).to_numpy()
            mean, ci = mean_ci(ratios) if len(ratios) > 1 else (float(ratios[0]), np.nan)
            rows.append(
                dict(
                    system=system,
                    model=model,
                    seeds=" ".join(str(seed) for seed in both.index),
                    per_seed_ratio=" / ".join(f"{ratio:.3f}" for ratio in ratios),
                    ratio=mean,
                    ratio_ci95=ci,
                    reference_lower=f"{int((ratios < 1.0).sum())} of {len(ratios)}",
                    **_horizon_ratios(per_step, system, reference, model, list(both.index), horizon),
                )
            )
    return pd.DataFrame(rows)


def _horizon_ratios(
    per_step: pd.DataFrame | None, system: str, reference: str, model: str, seeds: list[int], horizon: int | None
) -> dict[str, Any]:
    """Mean over ``seeds`` of the reference's mean per-step MSE over steps 1..horizon (and horizon + 1 on) divided
    by the model's, and in how many seeds the first is below 1; NaN where the per-step errors of a seed are missing."""
    if per_step is None or horizon is None:
        return {}
    within, beyond = [], []
    for seed in seeds:
        runs = per_step[(per_step["system"] == system) & (per_step["seed"] == seed)]
        means = {}
        for name in (reference, model):
            errors = runs[runs["model"] == name]
            if errors.empty:
                return {"ratio_within": np.nan, "ratio_beyond": np.nan, "within_lower": ""}
            early = errors["step"] <= horizon
            means[name] = errors.loc[early, "pixel_mse"].mean(), errors.loc[~early, "pixel_mse"].mean()
        within.append(means[reference][0] / means[model][0])
        beyond.append(means[reference][1] / means[model][1])
    lower = f"{sum(ratio < 1.0 for ratio in within)} of {len(within)}"
    return {"ratio_within": float(np.mean(within)), "ratio_beyond": float(np.mean(beyond)), "within_lower": lower}


def seeds_figure(table: pd.DataFrame, path: Path) -> None:
    """Each seed's 32-step pixel MSE per model (dots) and their mean (a bar across), one panel per system; the held
    frame's mean error is in the panel's title, since on the models' scale it would flatten their differences."""
    systems = list(table["system"].unique())
    models = table.loc[table["model"] != STATIC, "model"].unique()
    figure, axes = subplots(1, len(systems), figsize=(1.5 + 1.1 * len(models) * len(systems), 3.4), squeeze=False)
    for axis, system in zip(axes[0], systems, strict=True):
        runs = table[table["system"] == system]
        shown = [model for model in runs["model"].unique() if model != STATIC]
        for position, model in enumerate(shown):
            values = runs.loc[runs["model"] == model, "pixel_mse"].to_numpy()
            axis.hlines(values.mean(), position - 0.3, position + 0.3, color="0.3")
            axis.scatter(np.full(len(values), position), values, color=f"C{position}", zorder=3, s=16)
        axis.set_xticks(range(len(shown)), shown, rotation=30, ha="right", fontsize=8)
        static = runs.loc[runs["model"] == STATIC, "pixel_mse"]
        held = f" (last frame held: {static.mean():.4f})" if len(static) else ""
        axis.set_title(f"{system}{held}", fontsize=9), axis.set_ylabel("pixel MSE, 32 steps")
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def _with_interval(values: pd.Series, intervals: pd.Series, digits: int) -> pd.Series:
    """``mean ± half-width`` per row; the mean alone where one seed gives no interval."""
    return pd.Series(
        [
            f"{value:.{digits}f}" + ("" if pd.isna(interval) else f" ± {interval:.{digits}f}")
            for value, interval in zip(values, intervals, strict=True)
        ],
        index=values.index,
    )


def markdown(
    summary: pd.DataFrame,
    pairs: pd.DataFrame,
    ceiling: pd.DataFrame,
    reference: str,
    protocol: dict[str, Any],
    command: str,
    machine: dict,
) -> str:
    shown = summary.copy()
    shown["pixel MSE, mean over seeds"] = _with_interval(shown.pop("pixel_mse"), shown.pop("ci95"), 5)
    for column in PROBES:
        shown[column] = shown[column].map(lambda value: "" if pd.isna(value) else f"{value:.3f}")
    columns = ["system", "model", "seeds", "per_seed", "pixel MSE, mean over seeds", *PROBES]
    text = (
        "# Pixel world models over seeds\n\n"
        f"`{command}`\n\n"
        f"Protocol of every run: {protocol['frame_size']} x {protocol['frame_size']} frames, "
        f"{protocol['n_encoder_frames']} seed frames, {protocol['gradient_steps']} gradient steps, windows of "
        f"{protocol['window_steps']} steps, {protocol['encoder']} encoder. Each seed draws its own data and weights. "
        "Interval: 95% Student-t over seeds.\n\n" + markdown_table(shown[columns]) + "\n\n"
    )
    if not pairs.empty:
        pairs = pairs.copy()
        pairs[f"{reference} / model"] = _with_interval(pairs.pop("ratio"), pairs.pop("ratio_ci95"), 3)
        columns = ["system", "model", "seeds", "per_seed_ratio", f"{reference} / model", "reference_lower"]
        horizon = trained_horizon(protocol)
        split = ""
        if "ratio_within" in pairs:
            within, beyond = f"steps 1-{horizon}", f"steps after {horizon}"
            for column, name in (("ratio_within", within), ("ratio_beyond", beyond)):
                pairs[name] = pairs.pop(column).map(lambda value: "" if pd.isna(value) else f"{value:.3f}")
            pairs[f"lower in {within}"] = pairs.pop("within_lower")
            columns += [within, beyond, f"lower in {within}"]
            split = (
                f" The last three columns: the mean over seeds of the same ratio over the first {horizon} predicted "
                "steps (those a training window unrolls) and over the steps beyond them, and the seeds where "
                f"{reference} is lower over the first {horizon}."
            )
        text += (
            f"Paired by seed: the ratio of {reference}'s pixel MSE to each model's (below 1: {reference} is lower). "
            f"Interval: 95% Student-t over seeds.{split}\n\n" + markdown_table(pairs[columns]) + "\n\n"
        )
    ceiling = ceiling.copy()
    for column in PROBE_COLUMNS:
        ceiling[column] = ceiling[column].map(lambda value: f"{value:.3f}")
    text += (
        "The probe's ceiling: the same ridge regression fitted to the true positions and their rates over the last "
        "seed step instead of a latent, on each seed's states, the mean over seeds. Positions and rates reach 1 by "
        "construction; the velocities reach what a linear map of positions and rates can, which for an angle "
        "(its cos and sin among the positions) is a bilinear function of them; the velocities they imply "
        "(velocities_from_rates) reach 1 up to the one-step difference of the rates.\n\n"
        + markdown_table(ceiling[["system", "seeds", *PROBE_COLUMNS]])
        + "\n\n"
    )
    return text + machine_line(machine) + "\n"


def combine(folders: list[Path], output: Path, reference: str | None = None, command: str = PROG) -> dict[str, Any]:
    """Read the runs in ``folders`` (:func:`read_runs`), write the summary into ``output`` and return the report.

    :param reference: the model the others are compared with per seed (None: the first model of the runs).
    """
    protocol, table, per_step = read_runs(folders)
    horizon = trained_horizon(protocol)
    models = [model for model in table["model"].unique() if model != STATIC]
    reference = reference or (models[0] if models else STATIC)
    summary, pairs = seed_summary(table), paired(table, reference, per_step, horizon)
    ceiling = probe_ceiling(table, protocol)
    output.mkdir(parents=True, exist_ok=True)
    summary.to_csv(output / "seeds.csv", index=False)
    pairs.to_csv(output / "paired.csv", index=False)
    ceiling.to_csv(output / "ceiling.csv", index=False)
    seeds_figure(table, output / "seeds.png")
    machine = machine_info()
    report = {
        "command": command,
        "runs": [str(folder) for folder in folders],
        "protocol": protocol,
        "reference": reference,
        "summary": summary.to_dict("records"),
        "paired": pairs.to_dict("records"),
        "ceiling": ceiling.to_dict("records"),
        "machine": machine,
    }
    publish(output, "seeds", report, markdown(summary, pairs, ceiling, reference, protocol, command, machine))
    return report


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="output folders of pixel benchmark runs (one per seed)")
    parser.add_argument("--reference", default=None, help="model compared with the others (default: the first)")
    parser.add_argument("--output", type=Path, default=None, help="folder (default: runs/pixel-seeds-<time>)")
    return parser


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = _parser().parse_args(argv)
    try:
        return combine(
            args.runs,
            args.output or default_output("pixel-seeds"),
            args.reference,
            command_line("sb3_achgn.benchmarks.pixel_seeds", argv),
        )
    except ValueError as error:
        raise SystemExit(f"{PROG}: {error}") from None


if __name__ == "__main__":
    main()

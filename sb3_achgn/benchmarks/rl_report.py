"""The RL benchmark's report: ``summary.md`` / ``summary.json`` / ``summary.csv``, ``learning_curves.png``,
``performance_profile.png`` / ``.csv`` and ``model_error.png`` (a Dyna's world-model error), from the finished runs
of an output folder (docs/benchmarks.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_achgn.benchmarks.common import machine_info, machine_line, write_report
from sb3_achgn.benchmarks.rl_metrics import (
    BOOTSTRAP_INTERVAL,
    LAST_EVALUATIONS,
    SEED_INTERVAL,
    aggregate_scores,
    checkpoint_returns,
    mean_ci,
    model_effect,
    model_errors,
    performance_profiles,
    profile_taus,
    score_matrices,
    summarize,
    time_to_threshold,
)
from sb3_achgn.benchmarks.rl_presets import algo_label
from sb3_achgn.benchmarks.rl_runs import Run, read_runs, write_csv
from sb3_achgn.utils.tables import markdown_table

SCORE_DEFINITION = (
    f"Normalized score: 1 - (R* - R)/|R*| per run, R its final return (mean of its last {LAST_EVALUATIONS} "
    "evaluations), R* the system's best final return among the compared algorithms (the regret's reference): "
    "R/R* where R* > 0, and 1 at R* on every system."
)


def _number(value: float | None, digits: int = 1) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def _ratio(value: float | None) -> str:
    return "—" if value is None else f"{value:.2f}x"


def _steps(steps: list[int | None]) -> str:
    return ", ".join("—" if s is None else str(s) for s in steps)


def _ci(mean: float, half: float, digits: int) -> str:
    return f"{mean:.{digits}f} ± {half:.{digits}f}"


def markdown_model_effect(effects: list[dict[str, Any]]) -> str:
    if not effects:
        return ""
    frame = pd.DataFrame([{
        "system": e["system"], "base": algo_label(e["base"]), "with the world model": algo_label(e["dyna"]),
        "steps to threshold (base → Dyna)": f"{_steps(e['base_steps'])} → {_steps(e['dyna_steps'])}",
        "steps ratio": _ratio(e["steps_ratio"]),
        "regret (base → Dyna)": f"{_ci(*e['base_regret'], 2)} → {_ci(*e['dyna_regret'], 2)}",
        "final IQM (base → Dyna)": f"{e['base_iqm']:.1f} → {e['dyna_iqm']:.1f}",
        "wall-clock ratio": _ratio(e["ms_ratio"]),
    } for e in effects])  # fmt: skip
    return (
        "## The world model's effect (each Dyna agent beside its base agent, same agent keywords)\n\n"
        "Steps ratio: median steps to threshold with the model over without (below 1: the model helps; — where a "
        "seed did not reach it). Wall-clock ratio: ms per step with over without.\n\n"
        f"{markdown_table(frame)}\nRegret: mean ± {SEED_INTERVAL}.\n\n"
    )


def markdown_aggregate(aggregate: list[dict[str, Any]], systems: list[str], notes: list[str]) -> str:
    if not aggregate:
        return ""
    frame = pd.DataFrame([{
        "algorithm": algo_label(row["algo"]), "systems": row["systems"], "runs": row["runs"],
        "IQM normalized score [95% CI]": f"{row['iqm']:.3f} [{row['iqm_low']:.3f}, {row['iqm_high']:.3f}]",
        "mean normalized score [95% CI]": f"{row['mean']:.3f} [{row['mean_low']:.3f}, {row['mean_high']:.3f}]",
    } for row in aggregate])  # fmt: skip
    return (
        f"## Over systems ({', '.join(systems)}): interquartile mean of normalized scores\n\n"
        f"{SCORE_DEFINITION} IQM: the 25 %-trimmed mean of every run's score, pooled over systems (Agarwal et al. "
        "2021). `performance_profile.png` draws the fraction of runs above each score.\n\n"
        f"{markdown_table(frame)}\nCI: {BOOTSTRAP_INTERVAL}." + "".join(f" {note}." for note in notes) + "\n\n"
    )


def markdown_summary(
    rows: list[dict[str, Any]], command: str, machine: dict[str, Any], aggregate_section: str = ""
) -> str:
    kind = rows[0]["regret_kind"] if rows else "global"
    frame = pd.DataFrame([{
        "system": row["system"], "algorithm": algo_label(row["algo"]), "seeds": row["seeds"],
        "final return": _ci(row["final_return"], row["final_return_ci95"], 1),
        "final IQM": f"{row['final_return_iqm']:.1f}", "regret": _ci(row["regret"], row["regret_ci95"], 2),
        "threshold": _number(row["threshold"], 0), "steps to threshold": _steps(row["steps_to_threshold"]),
        "ms/step": f"{row['ms_per_step']:.1f}", "vs SAC": _ratio(row["ms_per_step_vs_sac"]),
    } for row in rows])  # fmt: skip
    return (
        f"# RL benchmark: model-free agents against their Dyna\n\nCommand: `{command}`\n\n{machine_line(machine)}\n\n"
        + markdown_model_effect(model_effect(rows))
        + aggregate_section
        + "## Every algorithm\n\n"
        f"Regret: {kind} normalized regret (episodes of return lost; lower is better). Steps to threshold: the "
        "first evaluation at or above it, per seed (— not reached in the budget). Final IQM: the interquartile mean "
        f"of the last {LAST_EVALUATIONS} evaluations of every seed, pooled. ms/step: training wall-clock per "
        "environment step (evaluations excluded), and its ratio to SAC's.\n\n"
        f"{markdown_table(frame)}\nFinal return and regret: mean ± {SEED_INTERVAL}.\n"
    )


def markdown_time_to_threshold(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return ""
    frame = pd.DataFrame([{
        "system": row["system"], "algorithm": algo_label(row["algo"]), "threshold": _number(row["threshold"], 0),
        "reached": f"{row['reached']} of {row['seeds']}", "steps to threshold": _ci(*row["steps"], 0),
        "training seconds to threshold": "—" if row["seconds"] is None else _ci(*row["seconds"], 1),
    } for row in rows])  # fmt: skip
    return (
        "\n## Steps and wall-clock to the threshold\n\n"
        "A seed that does not reach the threshold counts at the budget (its last evaluation's step, its whole "
        "training time). Seconds: training wall-clock (evaluations excluded) until the first evaluation at or above "
        "the threshold, what a user waits for; comparable between algorithms run side by side on one machine.\n\n"
        f"{markdown_table(frame)}\nMean ± {SEED_INTERVAL}.\n"
    )


def markdown_checkpoints(rows: list[dict[str, Any]]) -> str:
    parts = ["", "Evaluation return at fixed checkpoints:", ""]
    for system in dict.fromkeys(row["system"] for row in rows):
        group = [row for row in rows if row["system"] == system]
        steps = sorted({step for row in group for step in row["returns"]})
        frame = pd.DataFrame(
            [[algo_label(row["algo"])] + ["—" if s not in row["returns"] else _ci(*row["returns"][s], 1) for s in steps]
             for row in group],
            columns=[system, *(f"{step} steps" for step in steps)],
        )  # fmt: skip
        parts += [markdown_table(frame)]
    parts += [f"Mean ± {SEED_INTERVAL}.", ""]
    return "\n".join(parts)


def save_figure(figure: Any, path: Path) -> Path:
    """Lay out ``figure`` and write it to ``path`` (its folder made), legends below the axes kept in the picture."""
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100, bbox_inches="tight")
    return path


def _errors(values: list[float | None], median: float | None) -> str:
    seeds = ", ".join("—" if v is None else f"{v:.3g}" for v in values)
    return seeds if median is None else f"{seeds} (median {median:.3g})"


def markdown_model_errors(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return ""
    frame = pd.DataFrame([{
        "system": row["system"], "algorithm": algo_label(row["algo"]), "seeds": ", ".join(map(str, row["seeds"])),
        "one-step whole-range MAE": _errors(row["whole_range_one_step"], row["whole_range_median"]),
        "one-step replay MAE": _errors(row["replay_one_step"], row["replay_one_step_median"]),
        "32-step replay MAE": _errors(row["replay_1_to_32"], row["replay_median"]),
    } for row in rows])  # fmt: skip
    return (
        "\n## The world model's error\n\n"
        "One-step whole-range MAE: the world model's error in observation units from states drawn over the task's "
        "whole range under uniform random actions, against the exact step, at the last evaluation "
        "(`model_error.png` draws it at every evaluation). Replay MAE: the final model's open-loop error one step "
        "and over 1..32 steps on windows of the agent's own replay buffer (observation units; a pixel model's in "
        "pixel values). Each seed's, then the median over seeds, a non-finite error counted as infinite (— not "
        "measured: frames, a task without an exact step, or episodes shorter than the window).\n\n"
        f"{markdown_table(frame)}"
    )


def plot_model_errors(runs: list[Run], path: Path) -> Path | None:
    """The Dyna's one-step whole-range world-model error against environment steps: the median over seeds and the
    seeds' range, log scale, one panel per system; None (no figure) where no run measured it."""
    from sb3_achgn.utils.figures import subplots

    measured = [run for run in runs if run.model_errors is not None]
    if not measured:
        return None
    systems = sorted({run.system for run in measured})
    figure, axes = subplots(1, len(systems), figsize=(5 * len(systems), 3.8), squeeze=False)
    for axis, system in zip(axes[0], systems, strict=True):
        for algo in sorted({run.algo for run in measured if run.system == system}):
            group = [run for run in measured if run.system == system and run.algo == algo]
            length = min(len(run.model_errors) for run in group)
            errors = np.stack([run.model_errors[:length] for run in group])  # (seeds, evaluations)
            errors = np.where(np.isfinite(errors), errors, np.nan)  # a run-off rollout drawn as a gap
            steps = group[0].model_error_steps[:length]
            axis.plot(steps, np.nanmedian(errors, axis=0), "o-", ms=3, label=f"{algo_label(algo)} ({len(group)} seeds)")
            axis.fill_between(steps, np.nanmin(errors, axis=0), np.nanmax(errors, axis=0), alpha=0.2)
        axis.set_yscale("log")
        axis.set_title(f"{system}: world model off the visited states (median, range over seeds)", fontsize=9)
        axis.set_xlabel("environment steps")
        axis.set_ylabel("one-step whole-range MAE")
        axis.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2))
    return save_figure(figure, path)


def write_summary_csv(rows: list[dict[str, Any]], path: Path) -> None:
    """One line per (system, algorithm); the seeds' steps to threshold space-separated (``None``: not reached)."""
    frame = pd.DataFrame(rows)
    frame["steps_to_threshold"] = [" ".join(str(s) for s in steps) for steps in frame["steps_to_threshold"]]
    write_csv(frame, path)


def plot_learning_curves(runs: list[Run], thresholds: dict[str, float], path: Path) -> Path:
    """Evaluation return against environment steps, mean and 95% Student-t band over seeds, one panel per system."""
    from sb3_achgn.utils.figures import subplots

    systems = sorted({run.system for run in runs})
    figure, axes = subplots(1, len(systems), figsize=(5 * len(systems), 3.8), squeeze=False)
    for axis, system in zip(axes[0], systems, strict=True):
        algos = sorted({run.algo for run in runs if run.system == system})
        for algo in algos:
            group = [run for run in runs if run.system == system and run.algo == algo]
            length = min(len(run.eval_steps) for run in group)
            steps = group[0].eval_steps[:length]
            returns = np.stack([run.eval_returns[:length] for run in group])  # (seeds, evaluations)
            stats = np.array([mean_ci(column) for column in returns.T]).reshape(-1, 2)
            axis.plot(steps, stats[:, 0], "o-", ms=3, label=f"{algo_label(algo)} ({len(group)} seeds)")
            axis.fill_between(steps, stats[:, 0] - stats[:, 1], stats[:, 0] + stats[:, 1], alpha=0.2)
        if system in thresholds:
            axis.axhline(thresholds[system], color="gray", ls="--", lw=1, label="threshold")
        axis.set_title(f"{system} (mean, 95% Student-t band)", fontsize=10)
        axis.set_xlabel("environment steps")
        axis.set_ylabel("evaluation return")
        axis.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2))  # below: long labels cover no curve
    return save_figure(figure, path)


def profile_frame(taus: np.ndarray, profiles: dict[str, dict[str, np.ndarray]]) -> pd.DataFrame:
    """The performance profiles in long form: ``algo, tau, fraction, low, high``."""
    return pd.concat(
        [pd.DataFrame({"algo": algo, "tau": taus, **profile}) for algo, profile in profiles.items()], ignore_index=True
    )


def plot_performance_profile(frame: pd.DataFrame, systems: list[str], path: Path) -> Path:
    """rliable's performance profile: the fraction of runs scoring above tau, with its bootstrap band."""
    from sb3_achgn.utils.figures import subplots

    figure, axis = subplots(figsize=(6, 4))
    for algo, group in frame.groupby("algo", sort=True):
        (line,) = axis.plot(group["tau"], group["fraction"], label=algo_label(str(algo)))
        axis.fill_between(group["tau"], group["low"], group["high"], color=line.get_color(), alpha=0.12, lw=0)
    axis.axvline(1.0, color="gray", ls="--", lw=1)
    axis.set_xlabel("normalized score τ (1: the system's best final return)")
    axis.set_ylabel("fraction of runs with score > τ")
    axis.set_title(f"Performance profile over {', '.join(systems)} (95% stratified bootstrap)", fontsize=9)
    axis.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.18))
    return save_figure(figure, path)


def report(output: Path, thresholds: dict[str, float], command: str, regret: str = "global") -> dict[str, Any]:
    """Read every finished run under ``output`` and write the summary table, CSV and the figures."""
    runs = read_runs(output)
    if not runs:
        raise FileNotFoundError(f"no finished runs under {output / 'runs'}: run the benchmark first")
    rows = summarize(runs, thresholds, regret=regret)
    machine = machine_info()
    checkpoints = checkpoint_returns(runs)
    matrices, systems, notes = score_matrices(runs)
    aggregate = aggregate_scores(matrices)
    times = time_to_threshold(runs, thresholds)
    errors = model_errors(runs)
    markdown = markdown_summary(rows, command, machine, markdown_aggregate(aggregate, systems, notes))
    markdown += markdown_checkpoints(checkpoints) + markdown_time_to_threshold(times) + markdown_model_errors(errors)
    payload = {
        "command": command, "machine": machine, "model_effect": model_effect(rows), "rows": rows,
        "aggregate": {"systems": systems, "interval": BOOTSTRAP_INTERVAL, "notes": notes, "rows": aggregate},
        "checkpoints": checkpoints, "time_to_threshold": times, "model_errors": errors,
    }  # fmt: skip
    write_report(output, "summary", payload, markdown)
    write_summary_csv(rows, output / "summary.csv")
    figures = [plot_learning_curves(runs, thresholds, output / "learning_curves.png")]
    if matrices:
        taus = profile_taus(matrices)
        profile = profile_frame(taus, performance_profiles(matrices, taus))
        write_csv(profile, output / "performance_profile.csv")
        figures.append(plot_performance_profile(profile, systems, output / "performance_profile.png"))
    figures.append(plot_model_errors(runs, output / "model_error.png"))
    drawn = [figure for figure in figures if figure is not None]
    return {"rows": rows, "aggregate": aggregate, "markdown": markdown, "figures": drawn}

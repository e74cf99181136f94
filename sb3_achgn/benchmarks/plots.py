"""Figures of the benchmarks: the supervised MAE bar chart (like the paper's Figure 2), the error per step, and the
learned Hamiltonian against the true energy."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib import colormaps

from sb3_achgn.utils.figures import subplots

if TYPE_CHECKING:
    from sb3_achgn.world_models.diagnostics import EnergyRankCorrelation


def _positive(values: list[float | None]) -> np.ndarray:
    """Values a log axis can draw; None, inf and non-positive values become NaN (no bar)."""
    array = np.array([np.nan if v is None else v for v in values], dtype=float)
    return np.where(np.isfinite(array) & (array > 0), array, np.nan)


def supervised_bar_chart(
    rows: list[dict[str, Any]],
    overall: dict[str, dict[str, Any]],
    systems: list[str],
    models: list[str],
    labels: dict[str, str],
    path: Path,
) -> Path:
    """Grouped bars of test MAE per system and overall, one colour per model, 95% CI error bars, paper as ticks."""
    by_key = {(row["system"], row["model"]): row for row in rows}
    groups = [*systems, "overall"]
    width = 0.8 / len(models)
    figure, axis = subplots(figsize=(max(6.0, 1.1 * len(groups) * max(1, len(models)) / 3), 4.2))
    colours = colormaps.get_cmap("tab10")
    drawn = False
    for i, model in enumerate(models):
        entries = [by_key[system, model] for system in systems] + [overall[model]]
        x = np.arange(len(groups)) + (i - (len(models) - 1) / 2) * width
        mae = _positive([entry["mae"] for entry in entries])
        # A non-finite MAE (a rollout that blew up) has no bar: say so where the bar would stand.
        for position, entry in zip(x, entries, strict=True):
            if entry["mae"] is not None and not np.isfinite(entry["mae"]):
                axis.text(position, 0.02, "inf", transform=axis.get_xaxis_transform(), ha="center", fontsize=7)
        if np.isnan(mae).all():
            continue  # nothing of this model's to draw on a log axis
        drawn = True
        ci = np.nan_to_num(_positive([entry["ci95"] for entry in entries]))
        # A log axis cannot draw a bar below zero: clip the lower error bar just above it.
        lower = np.minimum(ci, 0.999 * np.nan_to_num(mae))
        axis.bar(x, mae, width, yerr=[lower, ci], capsize=2, color=colours(i % 10), label=labels[model])
        paper = _positive([entry["paper_mae"] for entry in entries])
        axis.scatter(x, paper, marker="_", s=120, color="black", zorder=3, label="paper" if i == 0 else None)
    if drawn:  # a log axis with no positive value to draw raises ("Data cannot be log-scaled")
        axis.set_yscale("log")
    axis.set_xticks(np.arange(len(groups)), groups)
    axis.set_ylabel("test MAE (32-step open loop)")
    axis.set_title("Supervised world models: ours (bars, 95% CI) and the paper's Table 2 (black ticks)")
    if axis.get_legend_handles_labels()[0]:
        axis.legend(fontsize=8, ncols=min(len(models) + 1, 4))
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    return path


def error_per_step_plot(
    per_step: dict[tuple[str, str], np.ndarray],
    systems: list[str],
    models: list[str],
    labels: dict[str, str],
    path: Path,
) -> Path:
    """One panel per system: MAE at each predicted step of the test windows, one line per model."""
    columns = min(4, len(systems))
    rows = math.ceil(len(systems) / columns)
    figure, axes = subplots(rows, columns, figsize=(3.6 * columns, 2.9 * rows), squeeze=False)
    colours = colormaps.get_cmap("tab10")
    for axis, system in zip(axes.flat, systems, strict=False):
        for i, model in enumerate(models):
            errors = _positive(list(per_step[system, model]))
            axis.plot(np.arange(1, len(errors) + 1), errors, color=colours(i % 10), label=labels[model])
        axis.set_yscale("log")
        axis.set_title(system)
        axis.set_xlabel("predicted step")
        axis.set_ylabel("MAE")
    for axis in axes.flat[len(systems) :]:
        axis.set_axis_off()
    axes.flat[0].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    return path


def energy_correlation_plot(
    results: Sequence[EnergyRankCorrelation], path: Path, labels: Sequence[str] | None = None
) -> Path:
    """One panel per result: each trajectory's mean learned H (error bars: its std along the trajectory) against its
    true energy, titled with the model (or its entry of ``labels``), the system and Spearman's rho
    (:func:`sb3_achgn.world_models.diagnostics.energy_rank_correlation`)."""
    if not results:
        raise ValueError("no results to plot")
    if labels is not None and len(labels) != len(results):
        raise ValueError(f"{len(labels)} labels for {len(results)} results")
    labels = [result.model for result in results] if labels is None else list(labels)
    columns = min(4, len(results))
    rows = math.ceil(len(results) / columns)
    figure, axes = subplots(rows, columns, figsize=(3.6 * columns, 3.1 * rows), squeeze=False)
    for axis, result, label in zip(axes.flat, results, labels, strict=False):
        order = np.argsort(result.true_energy)
        axis.errorbar(
            result.true_energy[order],
            result.mean_hamiltonian[order],
            yerr=result.std_hamiltonian[order],
            fmt="o-",
            markersize=3,
            linewidth=0.8,
            capsize=2,
        )
        axis.set_title(f"{label} on {result.system}\nSpearman $\\rho$ = {result.rho:+.2f}", fontsize=9)
        axis.set_xlabel("true energy E (J)")
        axis.set_ylabel("learned H (mean, std)")
    for axis in axes.flat[len(results) :]:
        axis.set_axis_off()
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    return path
